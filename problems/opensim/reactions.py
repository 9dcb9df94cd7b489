"""Joint reaction loads of an OpenSim model as an affine map of the actuators' forces (child-process side).

OpenSim's JointReaction analysis, at a state (q, u) and with every actuator's force overridden to a
given value, realizes the accelerations (forward dynamics: u' from the applied forces, constraint forces
included) and reads each joint's reaction on its child, ``Joint::calcReactionOnChildExpressedInGround``:
the moment and force at the joint's child frame's origin.  With ``express_in_frame = child`` it
re-expresses both in the child's base frame (the body) and gives the point as the child frame's origin in
that body.  At fixed (q, u) every step is linear in the forces, so the reactions are ``C @ F + d``: ``d``
with every actuator overridden to zero (gravity, velocity terms, external loads, passive forces),
column j of ``C`` the change when actuator j alone carries 1 (N along a muscle's path, or the actuator's
own unit).  The actuators are the frames' columns in their order: the muscles (and other path actuators)
that apply force, then the Coordinate/Point/Torque actuators.

:func:`reaction_terms` builds the map (runs under :mod:`problems.opensim.tool`, never beside casadi; the
parent side, which runs it and caches the map, is :mod:`problems.opensim.loads`);
:func:`joint_reaction_analysis` runs OpenSim's own AnalyzeTool + JointReaction on a states file and a
forces file: the independent implementation the map is checked against.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: A reaction's components in OpenSim's order: force then moment (the point is kept apart).
COMPONENTS = ("fx", "fy", "fz", "mx", "my", "mz")
#: Bump when the map's content changes, so that cached maps are rebuilt.
REACTIONS_VERSION = 3  # 2: the residuals' coordinates, COM and external force for the residual thresholds
MAP_KEYS = ("C", "d", "point", "t", "joints", "bodies", "actuators", "force_per_unit_control", "mass_kg",
            "actuator_coordinate", "root_coordinates", "com_m", "up", "external_force_N")


def _joints(model, names: list[str] | None, model_path: Path) -> list:
    from problems.opensim.io import InputError

    js = model.getJointSet()
    every = [js.get(i) for i in range(js.getSize())]
    if not names:
        return every
    by_name = {j.getName(): j for j in every}
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise InputError(f"{model_path}: no joint named {', '.join(unknown)} (the model's joints: "
                         f"{', '.join(by_name)})")
    return [by_name[n] for n in names]


def _rotation(transform) -> np.ndarray:
    rot = transform.R()
    return np.array([[rot.get(i, j) for j in range(3)] for i in range(3)])


def _vec(v) -> np.ndarray:
    return np.array([v.get(i) for i in range(3)])


def reaction_terms(model_path: Path, t: np.ndarray, q: np.ndarray, qd: np.ndarray,
                   joints: list[str] | None = None, external_loads: Path | None = None,
                   actuators_file: Path | None = None, dofs: list[str] | None = None) -> dict:
    """The map of the named joints' reactions (default: every joint) at each state (t, q, qd over the
    model's free coordinates, in the model's order or that of ``dofs``; the dependent ones from their
    constraints; a locked one at its default): ``C`` (T, J, 6, k),
    ``d`` (T, J, 6) in :data:`COMPONENTS` order, on the child, in the child's body frame, at the child
    frame's origin; ``point`` (T, J, 3) that origin in the body; the joints', bodies' and actuators' names."""
    import time

    import opensim as osim

    from problems.opensim.builder import _check_model, _force_per_unit_control, _paths
    from problems.opensim.couplers import couplers, set_state
    from problems.opensim.io import InputError
    from problems.opensim.model_files import ACTUATOR_KINDS, load_model

    osim.Logger.setLevelString("error")
    model_path = Path(model_path)
    model, state = load_model(model_path, external_loads, actuators_file)
    _check_model(model, state, model_path)
    chain = couplers(model, state, model_path)
    cs = model.getCoordinateSet()
    coords = [cs.get(i) for i in range(cs.getSize())]
    pos = {c.getName(): k for k, c in enumerate(coords)}
    free_idx = [pos[c.getName()] for c in coords if not c.isConstrained(state)]
    q, qd, t = np.atleast_2d(q), np.atleast_2d(qd), np.atleast_1d(np.asarray(t, dtype=float))
    if dofs is not None:  # the states' columns by name (e.g. a model Moco welded: the same free coordinates)
        free_names = [coords[k].getName() for k in free_idx]
        if sorted(dofs) != sorted(free_names):
            raise InputError(f"{model_path}: states over coordinates {', '.join(sorted(set(dofs) ^ set(free_names)))} "
                             "that are not (or not all) the model's free ones")
        order = [list(dofs).index(n) for n in free_names]
        q, qd = q[:, order], qd[:, order]
    if q.shape != qd.shape or q.shape != (t.size, len(free_idx)):
        raise ValueError(f"states of shape q {q.shape}, qd {qd.shape} for {t.size} times and "
                         f"{len(free_idx)} free coordinates")
    chosen = _joints(model, joints, model_path)
    acts = [model.getActuators().get(i) for i in range(model.getActuators().getSize())]
    columns = [osim.ScalarActuator.safeDownCast(p) for p in _paths(model)]
    columns += [osim.ScalarActuator.safeDownCast(a) for a in acts
                if a.get_appliesForce() and a.getConcreteClassName() in ACTUATOR_KINDS]
    ground = model.getGround()
    bodies = [j.getChildFrame().findBaseFrame() for j in chosen]
    k = len(columns)
    C = np.empty((t.size, len(chosen), 6, k))
    d = np.empty((t.size, len(chosen), 6))
    point = np.empty((t.size, len(chosen), 3))
    for act in columns:
        act.overrideActuation(state, True)
        act.setOverrideActuation(state, 0.0)
    # what the residual thresholds need: each column's coordinate (a CoordinateActuator's), the coordinates of
    # the joints to ground (a floating base: the residuals' own), the COM and the external force per state
    acts_coordinate = [osim.CoordinateActuator.safeDownCast(a) for a in columns]
    actuator_coordinate = [a.get_coordinate() if a is not None else "" for a in acts_coordinate]
    js = model.getJointSet()
    root = []
    for i in range(js.getSize()):
        joint = js.get(i)
        if joint.getParentFrame().findBaseFrame().getAbsolutePathString() == ground.getAbsolutePathString():
            root += [joint.get_coordinates(k).getName() for k in range(joint.numCoordinates())]
    external = [osim.ExternalForce.safeDownCast(c) for c in model.getComponentsList()]
    # those applied to ground act on nothing of the model (GC5's right-foot plates): left out
    external = [e for e in external if e is not None and e.get_applied_to_body() != "ground"]
    g = model.getGravity()
    gravity = np.array([g.get(i) for i in range(3)])
    up = -gravity / np.linalg.norm(gravity) if np.linalg.norm(gravity) > 0 else np.array([0.0, 1.0, 0.0])
    com = np.empty((t.size, 3))
    ext = np.zeros((t.size, 3))
    start = time.perf_counter()
    for r in range(t.size):
        set_state(state, coords, chain, pos, free_idx, t[r], q[r], qd[r])
        model.realizeVelocity(state)
        com[r] = _vec(model.calcMassCenterPosition(state))
        for e in external:
            force = _vec(e.getForceAtTime(float(t[r])))
            where = e.get_force_expressed_in_body()
            if where and where != "ground":
                force = _rotation(model.getBodySet().get(where).getTransformInGround(state)) @ force
            ext[r] += force
        # ground -> body rotations (position stage: the same for every column)
        to_body = [_rotation(b.getTransformInGround(state)).T for b in bodies]
        for i, (j, b) in enumerate(zip(chosen, bodies)):
            origin = j.getChildFrame().getTransformInGround(state).p()
            point[r, i] = _vec(ground.findStationLocationInAnotherFrame(state, origin, b))

        def reactions() -> np.ndarray:
            model.realizeAcceleration(state)
            out = np.empty((len(chosen), 6))
            for i, j in enumerate(chosen):
                sv = j.calcReactionOnChildExpressedInGround(state)
                out[i, :3] = to_body[i] @ _vec(sv.get(1))
                out[i, 3:] = to_body[i] @ _vec(sv.get(0))
            return out

        d[r] = reactions()
        for c, act in enumerate(columns):
            act.setOverrideActuation(state, 1.0)
            C[r, :, :, c] = reactions() - d[r]
            act.setOverrideActuation(state, 0.0)
    per_frame_s = (time.perf_counter() - start) / max(t.size, 1)
    per_unit = [_force_per_unit_control(p) for p in _paths(model)]
    per_unit += [a.getOptimalForce() for a in columns[len(per_unit):]]
    return {"C": C, "d": d, "point": point, "t": t, "force_per_unit_control": np.array(per_unit, dtype=float),
            "mass_kg": np.array(model.getTotalMass(state)),
            "actuator_coordinate": np.array(actuator_coordinate, dtype=str),
            "root_coordinates": np.array(root, dtype=str),
            "com_m": com, "up": up, "external_force_N": ext,
            "joints": np.array([j.getName() for j in chosen], dtype=str),
            "bodies": np.array([b.getName() for b in bodies], dtype=str),
            "actuators": np.array([a.getName() for a in columns], dtype=str),
            "s_per_frame": np.array(per_frame_s)}


def write_states(path: Path, model_path: Path, t: np.ndarray, q: np.ndarray, qd: np.ndarray,
                 dofs: list[str] | None = None) -> Path:
    """A states file of the model (every coordinate's value and speed under its state path, the dependent
    coordinates from their constraints) at exactly these times: what an AnalyzeTool reads without splining."""
    import opensim as osim

    from problems.opensim.couplers import couplers, full_state
    from problems.opensim.model_files import load_model
    from problems.opensim.motion import make_storage

    model, state = load_model(Path(model_path))
    chain = couplers(model, state, Path(model_path))
    cs = model.getCoordinateSet()
    coords = [cs.get(i) for i in range(cs.getSize())]
    pos = {c.getName(): k for k, c in enumerate(coords)}
    free_idx = [pos[c.getName()] for c in coords if not c.isConstrained(state)]
    if dofs is not None:
        free_idx = [pos[n] for n in dofs]
    rows = []
    for r in range(len(t)):
        rows.append(np.concatenate(full_state(coords, chain, pos, free_idx, q[r], qd[r])))
    labels = [c.getAbsolutePathString() + "/value" for c in coords] + \
             [c.getAbsolutePathString() + "/speed" for c in coords]
    store = make_storage(np.asarray(t, dtype=float), np.array(rows), labels)
    store.setInDegrees(False)
    store.setName("states")
    store.printToFile(str(path), "w")
    del osim
    return Path(path)


def joint_reaction_analysis(model_path: Path, states_path: Path, forces_path: Path, out_dir: Path,
                            t0: float, t1: float, joints: list[str] | None = None,
                            external_loads: Path | None = None, actuators_file: Path | None = None,
                            name: str = "model") -> Path:
    """OpenSim's own AnalyzeTool with a JointReaction analysis (on child, in child) fed a states file and a
    forces file (StaticOptimization_force.sto layout); returns its ``_JointReaction_ReactionLoads.sto``."""
    import opensim as osim

    from problems.opensim.model_files import load_model

    osim.Logger.setLevelString("error")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    model, _ = load_model(Path(model_path), external_loads, actuators_file)
    jr = osim.JointReaction()
    jr.setName("JointReaction")
    jr.setForcesFileName(str(forces_path))
    names = osim.ArrayStr()
    for n in (joints or ["ALL"]):
        names.append(n)
    jr.setJointNames(names)
    on, frame = osim.ArrayStr(), osim.ArrayStr()
    on.append("child")
    frame.append("child")
    jr.setOnBody(on)
    jr.setInFrame(frame)
    jr.setStartTime(float(t0))
    jr.setEndTime(float(t1))
    model.addAnalysis(jr)
    tool = osim.AnalyzeTool(model)
    tool.setName(name)
    tool.setModel(model)
    tool.setStatesFileName(str(states_path))
    tool.setLoadModelAndInput(True)  # read the states file in run()
    tool.setInitialTime(float(t0))
    tool.setFinalTime(float(t1))
    tool.setResultsDir(str(out_dir))
    tool.run()
    return out_dir / f"{name}_JointReaction_ReactionLoads.sto"

"""Frame problems of any OpenSim model and motion, built by OpenSim itself (child-process side).

Runs inside :mod:`problems.opensim.tool` (never beside casadi).  The kinematics follow the
recipe of OpenSim's AnalyzeTool and Static Optimization, so that our frames and SO's describe
the same motion: the coordinates ``Storage``; when a cut-off is given, ``pad(size / 2)`` then
``lowpassIIR(F)`` (no filter otherwise, OpenSim's default); degrees to radians; speeds as the
first derivative of a quintic ``GCVSplineSet`` of the coordinates at the sample times; target
accelerations as the first derivative of a quintic ``GCVSplineSet`` of those speeds (SO's
``_statesSplineSet.constructStorage(1)``).  Per frame, at (q, q'): the mass matrix, the bias
(inverse dynamics at zero acceleration with every actuator off: gravity, velocity terms and
the model's other forces, with the sign of an applied force), each muscle's moment arm about
each free coordinate (OpenSim's own, wrapping included), lengths and lengthening speeds.
Coordinates that are locked (or otherwise constrained) are left out of the problem, as SO
leaves them out of its acceleration constraints.

Kinematic constraints: a ``CoordinateCouplerConstraint`` (q_dep = s f(q_ind)) is taken as OpenSim's
tools take it when they assemble each frame: the dependent coordinate always from its constraint
(a motion column for it is not used; one line says when it disagrees), its speed and acceleration
q' = G q'_ind and q'' = G q''_ind + G' q'_ind with G = dq/dq_ind (chains of couplers in order).
The dynamics are posed on the independent coordinates, the constraint forces eliminated by G^T:
M_ind = G^T M G, bias_ind = G^T (bias - M G' q'_ind), a muscle's moment arms G^T J^T f (the
mobility forces of a unit tension, projected: what OpenSim's ``computeMomentArm`` returns about an
independent coordinate, for all of them at once).  Other enforced constraints are refused by name.

Input mistakes raise :class:`problems.opensim.io.InputError`; the tool prints its message on one line.  The
model files are opened by :mod:`problems.opensim.model_files`, the motion's kinematics come from
:mod:`problems.opensim.motion`, the couplers' from :mod:`problems.opensim.couplers`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from problems.opensim.couplers import couple, couplers, set_state
from problems.opensim.io import InputError
from problems.opensim.model_files import ACTUATOR_KINDS, MIN_FORCE_N, load_model
from problems.opensim.motion import is_rotational, motion_kinematics, speed_index


def _check_model(model, state, model_path: Path) -> None:
    couplers(model, state, model_path)
    for i in range(model.getActuators().getSize()):
        act = model.getActuators().get(i)
        if not act.get_appliesForce():
            continue
        kind = act.getConcreteClassName()
        if _path_actuator(act) is None and kind not in ACTUATOR_KINDS:
            raise InputError(f"{model_path}: actuator '{act.getName()}' is a {kind}; the frame builder takes "
                             f"muscles (and other path actuators) and {', '.join(ACTUATOR_KINDS)}")
    if not _paths(model):
        raise InputError(f"{model_path}: the model has no muscles")
    for path in _paths(model):
        force = _force_per_unit_control(path)
        if not (np.isfinite(force) and force >= MIN_FORCE_N):
            what = "max_isometric_force" if _is_muscle(path) else "optimal_force"
            raise InputError(f"{model_path}: muscle '{path.getName()}' has {what} {force!r} N; it must be a "
                             f"finite force >= {MIN_FORCE_N:g} N (its column of A is its force per unit control)")
    for i in range(model.getActuators().getSize()):
        act = model.getActuators().get(i)
        if act.getConcreteClassName() in ACTUATOR_KINDS and act.get_appliesForce():
            force = _scalar(act).getOptimalForce()
            if not (np.isfinite(force) and force > 0):
                raise InputError(f"{model_path}: actuator '{act.getName()}' has optimal_force {force!r}; it must "
                                 "be a finite force > 0")


def _is_muscle(path) -> bool:
    import opensim as osim

    return osim.Muscle.safeDownCast(path) is not None


def _scalar(act):
    import opensim as osim

    return osim.ScalarActuator.safeDownCast(act)


def _path_actuator(act):
    """The actuator as a PathActuator (every Muscle is one), or None."""
    import opensim as osim

    return osim.PathActuator.safeDownCast(act)


def _force_per_unit_control(path) -> float:
    """SO with physiology off: F = control * this (a muscle's F_max, else the optimal force)."""
    import opensim as osim

    muscle = osim.Muscle.safeDownCast(path)
    return muscle.getMaxIsometricForce() if muscle is not None else path.getOptimalForce()


def _paths(model) -> list:
    """The model's muscles and other path actuators that apply force: the columns of A."""
    acts = [model.getActuators().get(i) for i in range(model.getActuators().getSize())]
    return [p for p in (_path_actuator(a) for a in acts if a.get_appliesForce()) if p is not None]


def _tendon_force_capacity(model, state, as_muscle, paths, compliant=()) -> tuple[list[float], list[float]]:
    """Each muscle's tendon force at activation 1 less that at activation 0, at the current state
    (what a unit of activation adds, by the muscle model's own equations; a path actuator that is no
    muscle: its optimal force), and its tendon force at activation 0 (what it exerts whatever its
    activation: fibre damping, passive force).  A muscle of ``compliant`` (DeGrooteFregly2016 keeping its
    tendon compliance) is put in fibre-tendon equilibrium at each activation first, the tendon's length
    steady (as OpenSim's ``computeInitialFiberEquilibrium``: the whole lengthening speed in the fibre)."""
    at = {}
    for a in (1.0, 0.0):
        for mu in as_muscle:
            if mu is not None:
                mu.setActivation(state, a)
        if compliant:  # its tendon force is a state: the equilibrium's, the tendon's length steady
            from problems.opensim.dgf import equilibrium_tendon_force

            model.realizeVelocity(state)
            for mu in compliant:
                mu.setNormalizedTendonForce(state, equilibrium_tendon_force(
                    mu, mu.getLength(state), mu.getLengtheningSpeed(state), a))
        model.realizeDynamics(state)
        at[a] = [mu.getTendonForce(state) if mu is not None else 0.0 for mu in as_muscle]
    gain = [at[1.0][j] - at[0.0][j] if mu is not None else p.getOptimalForce()
            for j, (mu, p) in enumerate(zip(as_muscle, paths))]
    return gain, at[0.0]


def _unit(act, model) -> str:
    """The unit of an actuator's force: N m for torques (and rotational coordinates), N else."""
    import opensim as osim

    kind = act.getConcreteClassName()
    if kind == "PointActuator":
        return "N"
    if kind == "CoordinateActuator":
        c = model.getCoordinateSet().get(osim.CoordinateActuator.safeDownCast(act).get_coordinate())
        return "N" if str(c.getMotionType()) == "2" else "Nm"  # 2: translational
    return "Nm"


def build(model_path: Path, motion_path: Path | None = None, lowpass_hz: float | None = None,
          start_s: float | None = None, end_s: float | None = None, states: dict | None = None,
          external_loads: Path | None = None, actuators_file: Path | None = None,
          frame_step: int | None = None, capacity: str = "inextensible", times: np.ndarray | None = None) -> dict:
    """The frame terms of ``model_path`` along the motion (or at given ``states``: t, q, qd,
    qdd (T, n) over the model's free coordinates, no filter or spline), as arrays for .npz.
    External loads are applied in the bias at each frame's time; the non-path actuators (the
    model's own and those of ``actuators_file``) give their generalized force per unit control.
    ``frame_step`` k: frames where SO's step_interval k puts them (the splines still of every sample).
    ``capacity``: a muscle's force at full activation as SO computes it (``inextensible``: its active
    fibre force along a rigid tendon), or as the muscle model itself gives it (``tendon_force``: its
    tendon force at activation 1 less that at 0, e.g. for the DeGrooteFregly2016 muscles Moco uses).
    ``times``: frames at these times of the motion (inside the window) instead of at its samples, on the
    recipe's own curves (a collocation mesh that is not the samples)."""
    import time

    import opensim as osim

    osim.Logger.setLevelString("error")
    model_path = Path(model_path)
    model, state = load_model(model_path, external_loads, actuators_file)
    _check_model(model, state, model_path)
    chain = couplers(model, state, model_path)
    coords_set = model.getCoordinateSet()
    coords = [coords_set.get(i) for i in range(coords_set.getSize())]
    all_names = [c.getName() for c in coords]
    pos = {n: k for k, n in enumerate(all_names)}
    free = [c.getName() for c in coords if not c.isConstrained(state)]
    free_idx = [pos[n] for n in free]
    notes: list[str] = []
    if states is None:
        if motion_path is None:
            raise InputError("a motion file is needed")
        t_raw, t_all, q_all, qd_all, qdd_all, qdd_q, notes = motion_kinematics(model, Path(motion_path), model_path,
                                                                         lowpass_hz, free, all_names, chain, times)
        lo = t_raw[0] if start_s is None else start_s
        hi = t_raw[-1] if end_s is None else end_s
        if lo < t_raw[0] - 1e-9 or hi > t_raw[-1] + 1e-9 or hi <= lo:
            raise InputError(f"{motion_path}: window [{lo:g}, {hi:g}] s is not inside the motion "
                             f"[{t_raw[0]:g}, {t_raw[-1]:g}] s")
        if times is not None:
            outside = t_all[(t_all < lo - 1e-6) | (t_all > hi + 1e-6)]
            if outside.size:
                raise InputError(f"{motion_path}: time {outside[0]:g} s is outside the window [{lo:g}, {hi:g}] s")
            frame_step = None
        # The padding lies outside the motion; a filter on unevenly spaced times resamples it
        # (as OpenSim does), and the frames are then at the resampled times.
        keep = np.flatnonzero((t_all >= lo - 1e-6) & (t_all <= hi + 1e-6))  # times as files print them
        if frame_step and frame_step > 1 and keep.size:
            # SO's step_interval k: the window's first and last sample, and every sample whose index in
            # the storage SO steps through (the filter's padding included, as here) is a multiple of k
            pick = keep % frame_step == 0
            pick[0] = pick[-1] = True
            keep = keep[pick]
        t_s, q_all, qd_all, qdd_all, qdd_q = t_all[keep], q_all[keep], qd_all[keep], qdd_all[keep], qdd_q[keep]
    else:
        t_s = np.asarray(states["t"], dtype=float)
        q_all = np.array([[c.getDefaultValue() for c in coords]] * t_s.size)
        qd_all, qdd_all = np.zeros_like(q_all), np.zeros_like(q_all)
        for arr, key in ((q_all, "q"), (qd_all, "qd"), (qdd_all, "qdd")):
            arr[:, free_idx] = np.asarray(states[key], dtype=float)
        for r in range(t_s.size):
            couple(chain, pos, free_idx, q_all[r], qd_all[r], (qdd_all[r],))
        qdd_q = qdd_all
    muscles = _paths(model)
    actuators = [model.getActuators().get(i) for i in range(model.getActuators().getSize())]
    others = [osim.ScalarActuator.safeDownCast(a) for a in actuators
              if a.get_appliesForce() and a.getConcreteClassName() in ACTUATOR_KINDS]
    u_index = speed_index(model, state, coords)
    for act in actuators:  # the bias: every force but the actuators'
        act.setAppliesForce(state, False)
    solver = osim.InverseDynamicsSolver(model)
    matter = model.getMatterSubsystem()
    nu = state.getNU()
    n_bodies = model.getBodySet().getSize() + 1  # and ground
    zero = osim.Vector(nu, 0.0)
    no_force = osim.SpatialVec(osim.Vec3(0.0), osim.Vec3(0.0))

    def applied() -> np.ndarray:
        """Generalized forces applied at the current state, over every mobility (inverse
        dynamics at zero acceleration)."""
        model.realizeDynamics(state)
        tau = solver.solve(state, zero)
        return -np.array([tau.get(i) for i in range(nu)])

    def unit_tension(path) -> np.ndarray:
        """The mobility forces of a tension of 1 N along the path (J^T of its body forces)."""
        body = osim.VectorOfSpatialVec(n_bodies, no_force)
        mobility = osim.Vector(nu, 0.0)
        path.getPath().addInEquivalentForces(state, 1.0, body, mobility)
        gen = osim.Vector(nu, 0.0)
        matter.multiplyBySystemJacobianTranspose(state, body, gen)
        return np.array([gen.get(i) + mobility.get(i) for i in range(nu)])

    out = {k: [] for k in ("M", "bias", "R", "L", "Ldot", "actuator_gen_force", "active_force_N", "coupling",
                           "tendon_force_at_zero_N")}
    dep_idx = [pos[c.dependent] for c in chain]
    as_muscle = [osim.Muscle.safeDownCast(p) for p in muscles]
    dgf = [osim.DeGrooteFregly2016Muscle.safeDownCast(p) for p in muscles]
    compliant = [mu for mu in dgf if mu is not None and not mu.get_ignore_tendon_compliance()]
    start = time.perf_counter()
    for t, q, qd in zip(t_s, q_all, qd_all):
        G, h = couple(chain, pos, free_idx, q.copy(), qd.copy())  # q, qd are consistent already
        Gu = np.zeros((nu, len(free_idx)))
        Gu[u_index] = G  # coordinates to mobilities
        hu = np.zeros(nu)
        hu[u_index] = h
        out["coupling"].append(G[dep_idx])  # d q_dependent / d q_free
        state.setTime(float(t))  # external loads are functions of time
        for c, v, w in zip(coords, q, qd):
            c.setValue(state, float(v), False)
            c.setSpeedValue(state, float(w))
        bias = applied()
        per_control = []
        for act in others:  # each actuator alone at control 1 (force = its optimal force)
            act.setAppliesForce(state, True)
            act.overrideActuation(state, True)
            act.setOverrideActuation(state, act.getOptimalForce())
            per_control.append(Gu.T @ (applied() - bias))
            act.overrideActuation(state, False)
            act.setAppliesForce(state, False)
        out["actuator_gen_force"].append(np.array(per_control).reshape(len(others), len(free_idx)).T)
        model.realizeDynamics(state)
        mat = osim.Matrix()
        matter.calcM(state, mat)
        M = np.array([[mat.get(i, j) for j in range(nu)] for i in range(nu)])
        out["M"].append(Gu.T @ M @ Gu)
        out["bias"].append(Gu.T @ (bias - M @ hu))  # constraint forces gone: G^T of them is zero
        out["R"].append(Gu.T @ np.array([unit_tension(p) for p in muscles]).T)
        out["L"].append([mu.getLength(state) for mu in muscles])
        out["Ldot"].append([mu.getLengtheningSpeed(state) for mu in muscles])
        # SO with physiology on: F = a * this (active fibre force along the path at full
        # activation, rigid tendon); a path actuator that is no muscle: its optimal force
        if capacity == "tendon_force":
            gain, at_zero = _tendon_force_capacity(model, state, as_muscle, muscles, compliant)
            out["active_force_N"].append(gain)
            out["tendon_force_at_zero_N"].append(at_zero)
        else:
            out["active_force_N"].append([mu.calcInextensibleTendonActiveFiberForce(state, 1.0) if mu is not None
                                          else p.getOptimalForce() for mu, p in zip(as_muscle, muscles)])
    per_frame_s = (time.perf_counter() - start) / max(len(t_s), 1)
    result = {k: np.array(v, dtype=float) for k, v in out.items()}
    result["actuator_gen_force"] = result["actuator_gen_force"].reshape(len(t_s), len(free_idx), len(others))
    result["coupling"] = result["coupling"].reshape(len(t_s), len(chain), len(free_idx))
    if capacity != "tendon_force":
        result.pop("tendon_force_at_zero_N")
    if all(mu is not None for mu in dgf):  # the muscles' own curves, for collocation with tendon compliance
        from problems.opensim.dgf import read_parameters

        params = read_parameters(muscles)
        if params is not None:
            result.update({f"dgf_{key}": value for key, value in params.items()})
    result.update(
        t=t_s, q=q_all[:, free_idx], qd=qd_all[:, free_idx], qdd=qdd_all[:, free_idx],
        # the second derivative of the coordinates' own spline: what OpenSim's InverseDynamicsTool uses
        qdd_of_q_spline=qdd_q[:, free_idx],
        dofs=np.array(free), muscles=np.array([mu.getName() for mu in muscles]),
        range_min=np.array([coords[k].getRangeMin() for k in free_idx], dtype=float),
        range_max=np.array([coords[k].getRangeMax() for k in free_idx], dtype=float),
        rotational=np.array([is_rotational(coords[k]) for k in free_idx], dtype=bool),
        max_isometric_force_N=np.array([_force_per_unit_control(mu) for mu in muscles]),
        min_control=np.array([mu.getMinControl() for mu in muscles]),
        max_control=np.array([mu.getMaxControl() for mu in muscles]),
        actuator_names=np.array([a.getName() for a in others], dtype=str),
        actuator_units=np.array([_unit(a, model) for a in others], dtype=str),
        actuator_optimal_force=np.array([a.getOptimalForce() for a in others], dtype=float),
        actuator_min_control=np.array([a.getMinControl() for a in others], dtype=float),
        actuator_max_control=np.array([a.getMaxControl() for a in others], dtype=float),
        dependent=np.array([c.dependent for c in chain], dtype=str),
        notes=np.array(notes, dtype=str),
        build_s_per_frame=np.array(per_frame_s))
    return result


def forward_accelerations(model_path: Path, t: np.ndarray, q: np.ndarray, qd: np.ndarray, names: list[str],
                          forces: np.ndarray, external_loads: Path | None = None,
                          actuators_file: Path | None = None) -> np.ndarray:
    """OpenSim's own forward dynamics (Simbody, constraint forces included) at each state
    (t, q, qd over the free coordinates; the dependent ones from their constraints) with the named
    actuators' forces (or torques) overridden to ``forces`` (F, k) and every other actuator off:
    the free coordinates' accelerations (F, f).  An independent check that a frame's dynamics are
    OpenSim's: an answer that meets our frame's equations gives back the frame's q''."""
    import opensim as osim

    osim.Logger.setLevelString("error")
    model, state = load_model(Path(model_path), external_loads, actuators_file)
    chain = couplers(model, state, Path(model_path))
    cs = model.getCoordinateSet()
    coords = [cs.get(i) for i in range(cs.getSize())]
    all_names = [c.getName() for c in coords]
    pos = {n: k for k, n in enumerate(all_names)}
    free_idx = [pos[c.getName()] for c in coords if not c.isConstrained(state)]
    acts = {a.getName(): osim.ScalarActuator.safeDownCast(a)
            for a in (model.getActuators().get(i) for i in range(model.getActuators().getSize()))}
    unknown = [n for n in names if n not in acts]
    if unknown:
        raise InputError(f"{model_path}: no actuator named {', '.join(unknown)}")
    for name, act in acts.items():
        if name not in names:
            act.setAppliesForce(state, False)
    out = np.empty((len(t), len(free_idx)))
    for r in range(len(t)):
        set_state(state, coords, chain, pos, free_idx, t[r], q[r], qd[r])
        for name, force in zip(names, forces[r]):
            acts[name].overrideActuation(state, True)
            acts[name].setOverrideActuation(state, float(force))
        model.realizeAcceleration(state)
        out[r] = [coords[k].getAccelerationValue(state) for k in free_idx]
    return out

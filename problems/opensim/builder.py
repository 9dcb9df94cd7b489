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

Input mistakes raise :class:`InputError`; the tool prints its message on one line.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


class InputError(ValueError):
    """A problem with the user's files, named in one line."""


def _load_model(model_path: Path, external_loads: Path | None = None, actuators_file: Path | None = None):
    """The model with the external loads and the actuators of a ForceSet file added, built."""
    import opensim as osim

    if not model_path.is_file():
        raise InputError(f"{model_path}: no such model file")
    try:
        model = osim.Model(str(model_path))
    except Exception as exc:  # OpenSim's own parse error
        raise InputError(f"{model_path}: OpenSim cannot read this model ({_first_line(exc)})") from None
    if actuators_file is not None:
        _add_actuators(model, Path(actuators_file))
    if external_loads is not None:
        try:
            model.addModelComponent(osim.ExternalLoads(str(external_loads), True))
        except Exception as exc:
            raise InputError(f"{external_loads}: OpenSim cannot read these external loads ({_first_line(exc)})"
                             ) from None
    try:
        state = model.initSystem()
    except Exception as exc:  # e.g. a load applied to a body the model lacks
        where = external_loads if external_loads is not None else model_path
        raise InputError(f"{where}: OpenSim cannot build the model with it ({_first_line(exc)})") from None
    return model, state


def _first_line(exc: Exception) -> str:
    text = str(exc).strip()
    return (text.splitlines()[0] if text else type(exc).__name__)[:300]


ACTUATOR_KINDS = ("CoordinateActuator", "PointActuator", "TorqueActuator")
#: The least force per unit control a muscle may have (N): below it its column of A is noise.
MIN_FORCE_N = 1e-3


def _add_actuators(model, path: Path) -> None:
    """The actuators of an OpenSim ForceSet file (a pipeline's reserves), added to the model."""
    import opensim as osim

    try:
        forces = osim.ForceSet(str(path))
    except Exception as exc:
        raise InputError(f"{path}: OpenSim cannot read this ForceSet ({_first_line(exc)})") from None
    if forces.getSize() == 0:
        raise InputError(f"{path}: OpenSim reads no actuator in this ForceSet file (an empty or unreadable "
                         "<objects> list); an actuator file holds " + ", ".join(ACTUATOR_KINDS))
    coords = model.getCoordinateSet()
    for i in range(forces.getSize()):
        force = forces.get(i)
        kind = force.getConcreteClassName()
        if kind not in ACTUATOR_KINDS:
            raise InputError(f"{path}: '{force.getName()}' is a {kind}; an actuator file holds "
                             f"{', '.join(ACTUATOR_KINDS)}")
        if kind == "CoordinateActuator":
            coordinate = osim.CoordinateActuator.safeDownCast(force).get_coordinate()
            if not coords.contains(coordinate):
                raise InputError(f"{path}: actuator '{force.getName()}' acts on coordinate '{coordinate}', "
                                 "which the model does not have")
        model.addForce(force.clone())


@dataclass(frozen=True)
class Coupler:
    """A ``CoordinateCouplerConstraint``: ``dependent = scale * function(independent...)``."""

    name: str
    dependent: str
    independent: tuple[str, ...]
    function: object  # the constraint's OpenSim Function
    scale: float

    def terms(self, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """Value, gradient (k,) and Hessian (k, k) of ``scale * function`` at ``x`` (k,)."""
        import opensim as osim

        k = x.size
        vec = osim.Vector(k, 0.0)
        for j, v in enumerate(x):
            vec.set(j, float(v))
        f = self.function
        grad = np.array([f.calcDerivative(osim.StdVectorInt([j]), vec) for j in range(k)])
        hess = np.array([[f.calcDerivative(osim.StdVectorInt([i, j]), vec) for j in range(k)] for i in range(k)])
        return self.scale * f.calcValue(vec), self.scale * grad, self.scale * hess


def couplers(model, state, model_path: Path) -> list[Coupler]:
    """The model's enforced coupler constraints, each after those that define its independent
    coordinates; any other enforced constraint is refused by name, with the reason."""
    import opensim as osim

    found = []
    constraints = model.getConstraintSet()
    for i in range(constraints.getSize()):
        c = constraints.get(i)
        if not c.isEnforced(state):
            continue
        cc = osim.CoordinateCouplerConstraint.safeDownCast(c)
        if cc is None:
            raise InputError(
                f"{model_path}: constraint '{c.getName()}' ({c.getConcreteClassName()}) is not handled by the frame "
                "builder: it takes CoordinateCouplerConstraints (a coordinate as a function of others) and locked "
                "coordinates; a constraint between bodies has no independent coordinates to pose the problem on")
        names = cc.getIndependentCoordinateNames()
        scale = osim.PropertyHelper.getValueDouble(cc.getPropertyByName("scale_factor"))
        found.append(Coupler(cc.getName(), cc.getDependentCoordinateName(),
                             tuple(names.get(j) for j in range(names.getSize())), cc.getFunction(), scale))
    by_dependent: dict[str, Coupler] = {}
    for c in found:
        if c.dependent in by_dependent:
            raise InputError(f"{model_path}: constraints '{by_dependent[c.dependent].name}' and '{c.name}' both "
                             f"define coordinate '{c.dependent}'")
        by_dependent[c.dependent] = c
    ordered: list[Coupler] = []

    def visit(c: Coupler, path: tuple[str, ...]) -> None:
        if any(o.name == c.name for o in ordered):
            return
        if c.dependent in path:
            raise InputError(f"{model_path}: coupler constraints form a cycle through {' -> '.join(path)}")
        for name in c.independent:
            if name in by_dependent:
                visit(by_dependent[name], path + (c.dependent,))
        ordered.append(c)

    for c in found:
        visit(c, ())
    return ordered


def couple(chain: list[Coupler], index: dict[str, int], free_idx: list[int], q: np.ndarray, qd: np.ndarray,
           qdds: tuple[np.ndarray, ...] = ()) -> tuple[np.ndarray, np.ndarray]:
    """The dependent coordinates of one sample from their constraints, in place: q, qd and each
    acceleration vector of ``qdds`` (all over every coordinate).  Returns G = dq/dq_free (n, f) and
    h = G' q'_free (n,): a consistent q'' is G q''_free + h."""
    G = np.zeros((q.size, len(free_idx)))
    G[free_idx, np.arange(len(free_idx))] = 1.0
    h = np.zeros(q.size)
    for c in chain:
        ks = [index[n] for n in c.independent]
        d = index[c.dependent]
        value, grad, hess = c.terms(q[ks])
        q[d] = value
        qd[d] = grad @ qd[ks]
        G[d] = grad @ G[ks]
        quad = qd[ks] @ hess @ qd[ks]
        h[d] = grad @ h[ks] + quad
        for qdd in qdds:
            qdd[d] = grad @ qdd[ks] + quad
    return G, h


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


def _columns(store, model, motion_path: Path, model_path: Path) -> dict[str, int]:
    """Motion column index (in the storage's data, time excluded) of every coordinate it has."""
    labels = store.getColumnLabels()
    names = [labels.get(i) for i in range(1, labels.getSize())]
    coords = model.getCoordinateSet()
    by_path = {}
    for i in range(coords.getSize()):
        c = coords.get(i)
        by_path[c.getName()] = c.getName()
        by_path[c.getAbsolutePathString() + "/value"] = c.getName()
    extra = [n for n in names if n not in by_path]
    if extra:
        raise InputError(f"{motion_path}: column(s) {', '.join(extra)} name no coordinate of {model_path}")
    return {by_path[n]: j for j, n in enumerate(names)}


def _storage_rows(store) -> tuple[np.ndarray, np.ndarray]:
    """(times (T,), data (T, columns)) of a Storage."""
    size = store.getSize()
    t = np.array([store.getStateVector(i).getTime() for i in range(size)])
    rows = []
    for i in range(size):
        data = store.getStateVector(i).getData()
        rows.append([data.get(j) for j in range(data.getSize())])
    return t, np.array(rows, dtype=float)


def _kinematics(model, motion_path: Path, model_path: Path, lowpass_hz: float | None, free: list[str],
                all_names: list[str], chain: list[Coupler], at: np.ndarray | None = None):
    """Sample times, q of every coordinate, and q', q'' of every coordinate (OpenSim's recipe; the
    dependent coordinates from their constraints), and the notes on what the file lacks or holds
    that its constraints override.  ``at``: the kinematics at these times instead of the samples' (q from
    the spline of the samples' q, q' its derivative, q'' the derivative of the spline of the samples' q':
    the recipe's own curves between its samples)."""
    import opensim as osim

    if not motion_path.is_file():
        raise InputError(f"{motion_path}: no such motion file")
    try:
        store = osim.Storage(str(motion_path))
    except Exception as exc:
        raise InputError(f"{motion_path}: OpenSim cannot read it ({str(exc).strip()[:200]})") from None
    if store.getSize() < 6:
        raise InputError(f"{motion_path}: {store.getSize()} rows; a quintic spline needs at least 6")
    index = _columns(store, model, motion_path, model_path)
    t_raw, raw = _storage_rows(store)
    bad = np.argwhere(~np.isfinite(raw))
    if bad.size:
        labels = store.getColumnLabels()
        raise InputError(f"{motion_path}: value not finite at time {t_raw[bad[0][0]]:g} s, column "
                         f"'{labels.get(int(bad[0][1]) + 1)}'")
    if np.any(np.diff(t_raw) <= 0):
        raise InputError(f"{motion_path}: times do not increase (row {int(np.argmax(np.diff(t_raw) <= 0)) + 1})")
    if lowpass_hz is not None:
        store.pad(store.getSize() // 2)
        store.lowpassIIR(float(lowpass_hz))
    if store.isInDegrees():
        model.getSimbodyEngine().convertDegreesToRadians(store)
    t_all, data = _storage_rows(store)
    coords = model.getCoordinateSet()
    dependent = {c.dependent for c in chain}
    notes = []
    absent = [n for n in free if n not in index]
    if absent:
        values = ", ".join(f"{coords.get(n).getDefaultValue():g}" for n in absent)
        notes.append(f"{motion_path}: no column for free coordinate(s) {', '.join(absent)} of {model_path}: each "
                     f"held at the model's default value ({values}), as OpenSim's tools do")
    q_all = np.empty((t_all.size, len(all_names)))
    for k, name in enumerate(all_names):
        if name in index and name not in dependent:
            q_all[:, k] = data[:, index[name]]
        else:  # a coordinate the motion leaves out: its default value; a dependent one: below
            q_all[:, k] = coords.get(name).getDefaultValue()
    own = [n for n in all_names if n not in dependent]  # the columns the splines are of
    own_idx = [all_names.index(n) for n in own]
    q_store = _make_storage(t_all, q_all[:, own_idx], own)
    qd_own, qdd_q_own = _spline_derivative(q_store, own, orders=(1, 2))
    (qdd_own,) = _spline_derivative(_make_storage(t_all, qd_own, own), own)
    qd, qdd, qdd_of_q = (np.zeros_like(q_all) for _ in range(3))
    qd[:, own_idx], qdd[:, own_idx], qdd_of_q[:, own_idx] = qd_own, qdd_own, qdd_q_own
    if chain:
        pos = {n: k for k, n in enumerate(all_names)}
        free_idx = [pos[n] for n in free]
        for r in range(t_all.size):
            couple(chain, pos, free_idx, q_all[r], qd[r], (qdd[r], qdd_of_q[r]))
        inside = (t_all >= t_raw[0] - 1e-9) & (t_all <= t_raw[-1] + 1e-9)  # not the padding
        for c in chain:
            if c.dependent not in index:
                continue
            k = pos[c.dependent]
            column, value = data[inside, index[c.dependent]], q_all[inside, k]
            off = np.abs(column - value)
            if off.max() <= 1e-6:
                continue
            worst_t = t_all[inside][int(np.argmax(off))]
            in_degrees = np.abs(column - np.degrees(value))
            if in_degrees.max() <= 1e-3 * max(1.0, float(np.abs(column).max())):
                # a Coupled coordinate's column of a degrees file: OpenSim 4.6 converts only Rotational ones
                notes.append(f"{motion_path}: column '{c.dependent}' (a coupled coordinate) holds degrees, which "
                             f"OpenSim 4.6 reads unconverted (its own tools would get its values and speeds 57x too "
                             f"large); in one unit it agrees with constraint '{c.name}' to {in_degrees.max():.3g} deg. "
                             "The suite takes it from the constraint, and OpenSim's tools get a consistent copy "
                             "(motion_consistent.sto, in radians, in each case's OpenSim files)")
            else:
                notes.append(f"{motion_path}: column '{c.dependent}' disagrees with constraint '{c.name}' by up to "
                             f"{off.max():.4g} rad at {worst_t:g} s; the coordinate is taken from the constraint, as "
                             "OpenSim's tools do when they assemble each frame (they get a consistent copy, "
                             "motion_consistent.sto)")
    if at is not None:  # the same curves at other times
        at = np.asarray(at, dtype=float)
        q_at = np.repeat(q_all[:1], at.size, axis=0)  # coordinates the splines are not of: as at the samples
        qd_at, qdd_at, qdd_of_q_at = (np.zeros_like(q_at) for _ in range(3))
        q_at[:, own_idx], qd_at[:, own_idx], qdd_of_q_at[:, own_idx] = _spline_derivative(q_store, own, (0, 1, 2), at)
        (qdd_at[:, own_idx],) = _spline_derivative(_make_storage(t_all, qd_own, own), own, at=at)
        if chain:
            for r in range(at.size):
                couple(chain, pos, free_idx, q_at[r], qd_at[r], (qdd_at[r], qdd_of_q_at[r]))
        return t_raw, at, q_at, qd_at, qdd_at, qdd_of_q_at, notes
    return t_raw, t_all, q_all, qd, qdd, qdd_of_q, notes


def _make_storage(t: np.ndarray, values: np.ndarray, names: list[str]):
    import opensim as osim

    store = osim.Storage()
    labels = osim.ArrayStr()
    labels.append("time")
    for n in names:
        labels.append(n)
    store.setColumnLabels(labels)
    for time, row in zip(t, values):
        vec = osim.Vector(len(names), 0.0)
        for j, v in enumerate(row):
            vec.set(j, float(v))
        store.append(float(time), vec)
    return store


def _spline_derivative(store, names: list[str], orders=(1,), at: np.ndarray | None = None) -> list[np.ndarray]:
    """Derivatives (order 0: the value) of a quintic GCV spline of every column, at the storage's times or at
    ``at``."""
    import opensim as osim

    splines = osim.GCVSplineSet(5, store)
    t = _storage_rows(store)[0] if at is None else at
    index = [splines.getIndex(n) for n in names]
    return [np.array([[splines.evaluate(i, k, float(time)) for i in index] for time in t]) for k in orders]


def _speed_index(model, state, coords) -> list[int]:
    """The mobility (u) index of each coordinate: set its speed alone to 1 and look."""
    out = []
    for c in coords:
        for other in coords:
            other.setSpeedValue(state, 0.0)
        c.setSpeedValue(state, 1.0)
        u = state.getU()
        hits = [i for i in range(u.size()) if u.get(i) == 1.0]
        if len(hits) != 1:
            raise InputError(f"coordinate '{c.getName()}' has no single generalized speed (quaternion joint?)")
        out.append(hits[0])
    for c in coords:
        c.setSpeedValue(state, 0.0)
    return out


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
    model, state = _load_model(model_path, external_loads, actuators_file)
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
        t_raw, t_all, q_all, qd_all, qdd_all, qdd_q, notes = _kinematics(model, Path(motion_path), model_path,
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
    u_index = _speed_index(model, state, coords)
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
        rotational=np.array([_is_rotational(coords[k]) for k in free_idx], dtype=bool),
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


def _is_rotational(coordinate) -> bool:
    """Whether a coordinate is an angle (what a file's inDegrees converts)."""
    import opensim as osim

    return coordinate.getMotionType() == osim.Coordinate.Rotational


def consistent_motion(model_path: Path, motion_path: Path, out_path: Path, complete: bool = False) -> Path:
    """A copy of the motion whose dependent coordinates follow the model's coupler constraints,
    in radians, for OpenSim's own tools (SO, ID), which spline the file's columns as they are:
    on it they solve the problem the user meant.  The motion itself where the model has no
    coupler (nothing written), unless ``complete``: then always a copy, with a column for every
    coordinate (those the file lacks at the model's default, as the frame builder holds them; Moco's
    kinematics need every coordinate)."""
    import opensim as osim

    osim.Logger.setLevelString("error")
    model, state = _load_model(Path(model_path))
    chain = couplers(model, state, Path(model_path))
    if not chain and not complete:
        return Path(motion_path)
    store = osim.Storage(str(motion_path))
    index = _columns(store, model, Path(motion_path), Path(model_path))
    if store.isInDegrees():
        model.getSimbodyEngine().convertDegreesToRadians(store)
    t, data = _storage_rows(store)
    coords = model.getCoordinateSet()
    names = [coords.get(i).getName() for i in range(coords.getSize())]
    pos = {n: k for k, n in enumerate(names)}
    q = np.array([[coords.get(n).getDefaultValue() for n in names]] * t.size)
    for name, j in index.items():
        q[:, pos[name]] = data[:, j]
    free_idx = [pos[n] for n in names if not coords.get(n).isConstrained(state)]
    for r in range(t.size):
        couple(chain, pos, free_idx, q[r], np.zeros(len(names)))
    kept = [n for n in names if complete or n in index or n in {c.dependent for c in chain}]
    out = _make_storage(t, q[:, [pos[n] for n in kept]], kept)
    out.setInDegrees(False)
    out.setName(f"{Path(motion_path).stem}, dependent coordinates from their constraints")
    out.printToFile(str(out_path), "w")
    return Path(out_path)


def full_state(coords, chain, pos, free_idx, q_free, qd_free) -> tuple[np.ndarray, np.ndarray]:
    """Every coordinate's value and speed from the free ones' (the others at their defaults, the dependent ones
    from their constraints)."""
    q_all = np.array([c.getDefaultValue() for c in coords])
    qd_all = np.zeros(len(coords))
    q_all[free_idx], qd_all[free_idx] = q_free, qd_free
    couple(chain, pos, free_idx, q_all, qd_all)
    return q_all, qd_all


def set_state(state, coords, chain, pos, free_idx, t, q_free, qd_free) -> None:
    """An OpenSim state at time t with the free coordinates' values and speeds (:func:`full_state`)."""
    q_all, qd_all = full_state(coords, chain, pos, free_idx, q_free, qd_free)
    state.setTime(float(t))
    for c, v, w in zip(coords, q_all, qd_all):
        c.setValue(state, float(v), False)
        c.setSpeedValue(state, float(w))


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
    model, state = _load_model(Path(model_path), external_loads, actuators_file)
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

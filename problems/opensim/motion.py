"""A motion file's kinematics as OpenSim's AnalyzeTool and Static Optimization take them (child-process side):
its columns matched to the model's coordinates, the optional low-pass, degrees to radians, speeds and
accelerations from quintic GCV splines; a copy of the motion consistent with the model's couplers."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from problems.opensim.couplers import Coupler, couple, couplers
from problems.opensim.io import InputError
from problems.opensim.model_files import load_model


def motion_columns(store, model, motion_path: Path, model_path: Path) -> dict[str, int]:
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


def storage_rows(store) -> tuple[np.ndarray, np.ndarray]:
    """(times (T,), data (T, columns)) of a Storage."""
    size = store.getSize()
    t = np.array([store.getStateVector(i).getTime() for i in range(size)])
    rows = []
    for i in range(size):
        data = store.getStateVector(i).getData()
        rows.append([data.get(j) for j in range(data.getSize())])
    return t, np.array(rows, dtype=float)


def motion_kinematics(model, motion_path: Path, model_path: Path, lowpass_hz: float | None, free: list[str],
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
    index = motion_columns(store, model, motion_path, model_path)
    t_raw, raw = storage_rows(store)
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
    t_all, data = storage_rows(store)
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
    q_store = make_storage(t_all, q_all[:, own_idx], own)
    qd_own, qdd_q_own = spline_derivative(q_store, own, orders=(1, 2))
    (qdd_own,) = spline_derivative(make_storage(t_all, qd_own, own), own)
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
        q_at[:, own_idx], qd_at[:, own_idx], qdd_of_q_at[:, own_idx] = spline_derivative(q_store, own, (0, 1, 2), at)
        (qdd_at[:, own_idx],) = spline_derivative(make_storage(t_all, qd_own, own), own, at=at)
        if chain:
            for r in range(at.size):
                couple(chain, pos, free_idx, q_at[r], qd_at[r], (qdd_at[r], qdd_of_q_at[r]))
        return t_raw, at, q_at, qd_at, qdd_at, qdd_of_q_at, notes
    return t_raw, t_all, q_all, qd, qdd, qdd_of_q, notes


def make_storage(t: np.ndarray, values: np.ndarray, names: list[str]):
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


def spline_derivative(store, names: list[str], orders=(1,), at: np.ndarray | None = None) -> list[np.ndarray]:
    """Derivatives (order 0: the value) of a quintic GCV spline of every column, at the storage's times or at
    ``at``."""
    import opensim as osim

    splines = osim.GCVSplineSet(5, store)
    t = storage_rows(store)[0] if at is None else at
    index = [splines.getIndex(n) for n in names]
    return [np.array([[splines.evaluate(i, k, float(time)) for i in index] for time in t]) for k in orders]


def speed_index(model, state, coords) -> list[int]:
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


def is_rotational(coordinate) -> bool:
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
    model, state = load_model(Path(model_path))
    chain = couplers(model, state, Path(model_path))
    if not chain and not complete:
        return Path(motion_path)
    store = osim.Storage(str(motion_path))
    index = motion_columns(store, model, Path(motion_path), Path(model_path))
    if store.isInDegrees():
        model.getSimbodyEngine().convertDegreesToRadians(store)
    t, data = storage_rows(store)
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
    out = make_storage(t, q[:, [pos[n] for n in kept]], kept)
    out.setInDegrees(False)
    out.setName(f"{Path(motion_path).stem}, dependent coordinates from their constraints")
    out.printToFile(str(out_path), "w")
    return Path(out_path)

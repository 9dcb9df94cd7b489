"""Runs kept for rescoring: every array of a :class:`~solvers.method.Run` in its case file,
except those its problem rebuilds exactly.

A run's frame problems (A is F x n x m: 0.6 MB per case, compressed, on the salute) are the
problem's desired frames (open loop) or the problem's model at the run's own states (tracking,
trajectory, OpenSim rows): :func:`plan` finds, where the run was made (the problem at hand),
which arrays are bit-equal to such a rebuild, and only the others are stored.  :func:`restore`
rebuilds them from the problem and checks them against a per-frame checksum stored with the
run, so that a rescore after the model or the motion changed refuses the case instead of
scoring other frames than the method faced.

In a case file the run is: its per-frame arrays as columns (``stress_<muscle>_Ncm2`` for the
muscles' stresses, which the store keeps anyway; ``run:<field>`` for (F,) and
``run:<field>:<j>`` for (F, ...) arrays, flattened), and everything else as JSON in the file's
metadata (``bench.store.RUN_KEY``).
"""

from __future__ import annotations

import json
from dataclasses import MISSING, fields, replace

import numpy as np

from solvers.base import Status
from solvers.method import Run

#: Arrays a problem can rebuild, by source: the desired frames, the model at the run's states,
#: the desired frames at the run's times, and activation from stress (sigma / ub).
FRAME_FIELDS = ("A", "b", "lb", "ub")
DESIRED_FIELDS = ("t_s", "q_rad", "qd_rad_s", "qdd_rad_s2", "f_hand_N", *FRAME_FIELDS)
DESIRED_AT_FIELDS = ("A_desired", "b_desired", "lb_desired", "ub_desired", "qd_desired_rad_s", "qdd_desired_rad_s2")
#: Run fields that are lists of one string per frame.
PER_FRAME_LISTS = ("method_status", "messages")
#: Relative agreement of the rebuilt arrays' per-frame checksum with the stored one.
CHECK_RTOL = 1e-9


class RunNotRestorable(ValueError):
    """A stored run whose rebuilt arrays differ from those it was made with (or that has none)."""


def _same(a, b) -> bool:
    return a is b or (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.shape == b.shape
                      and np.array_equal(a, b, equal_nan=True))


def _desired(problem):
    fs = problem.frames()
    return {k: getattr(fs, k) for k in DESIRED_FIELDS}


def _states(problem, run: Run):
    from problems.frames import build_frames

    if getattr(problem, "model", None) is None:
        return {}
    try:
        fs = build_frames(problem.model, run.t_s, run.q_rad, run.qd_rad_s, run.qdd_rad_s2, run.f_hand_N)
    except (ValueError, RuntimeError):  # states the model cannot take (shape, non-finite)
        return {}
    return {k: getattr(fs, k) for k in FRAME_FIELDS}


def _desired_at(problem, run: Run):
    return Run.desired(problem, run.t_s)


def _activation(run: Run, ub) -> np.ndarray:
    from problems.muscles import activation_from_stress

    return activation_from_stress(run.sigma_Ncm2, ub)


def _rebuild(source: str, problem, run: Run):
    if source == "desired":
        return _desired(problem)
    if source == "states":
        return _states(problem, run)
    if source == "desired_at":
        return _desired_at(problem, run)
    raise ValueError(f"unknown rebuild source '{source}'")


def _sources(problem, run: Run):
    """The rebuilds of one run, each computed once when first asked for."""
    cache: dict[str, dict] = {}

    def get(source: str) -> dict:
        if source not in cache:
            cache[source] = _rebuild(source, problem, run)
        return cache[source]
    return get


def plan(run: Run, problem) -> dict[str, str]:
    """Which of the run's arrays its problem rebuilds bit for bit: field -> source."""
    out: dict[str, str] = {}
    built = _sources(problem, run)
    for source, names in (("desired", DESIRED_FIELDS), ("states", FRAME_FIELDS), ("desired_at", DESIRED_AT_FIELDS)):
        todo = [k for k in names if k not in out and getattr(run, k) is not None]
        if todo:
            out.update({k: source for k in todo if _same(getattr(run, k), built(source).get(k))})
    for ub_source in ("ub", "desired", "states"):  # activation = sigma / the ub it was computed with
        ub = run.ub if ub_source == "ub" else built(ub_source).get("ub")
        if ub is not None and ub.shape == run.sigma_Ncm2.shape and _same(run.activation, _activation(run, ub)):
            out["activation"] = f"stress/{ub_source}"
            break
    return out


def _checksum(run: Run, names) -> np.ndarray:
    """Per frame, sum of |x| over the finite entries of the named arrays."""
    total = np.zeros(run.n_frames)
    for k in sorted(names):
        a = np.asarray(getattr(run, k), dtype=float).reshape(run.n_frames, -1)
        total += np.sum(np.abs(np.where(np.isfinite(a), a, 0.0)), axis=1)
    return total


def _jsonable(v):
    if isinstance(v, np.ndarray):
        return {"__array__": v.tolist(), "dtype": str(v.dtype)}
    if isinstance(v, (np.floating, float)):
        return float(v)  # NaN and inf kept (Python's json writes and reads them)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, tuple):
        return list(v)
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    return v


def _from_json(v):
    if isinstance(v, dict) and "__array__" in v:
        return np.asarray(v["__array__"], dtype=v["dtype"])
    return v


def columns(run: Run, rebuild: dict[str, str], muscles) -> tuple[dict[str, np.ndarray], bytes]:
    """The run as per-frame columns for its case file and its metadata (JSON)."""
    n, m = run.n_frames, run.n_muscles
    cols: dict[str, np.ndarray] = {}
    meta = {"rebuild": rebuild, "shapes": {}, "stress_columns": list(muscles)}
    for f in fields(Run):
        name, value = f.name, getattr(run, f.name)
        if name == "rebuildable":
            continue
        if name in PER_FRAME_LISTS and len(value) == n:  # strings per frame: a (dictionary-encoded) column
            cols[f"run:{name}"] = np.array([Status(v).value if name == "method_status" else str(v) for v in value],
                                           dtype=object)
        elif (isinstance(value, np.ndarray) and value.ndim >= 1 and value.shape[0] == n
              and name != "actuator_force_per_unit"):
            if name in rebuild:
                continue
            meta["shapes"][name] = list(value.shape)
            if name == "sigma_Ncm2":  # the muscles' stresses are the store's stress_ columns
                for j, mu in enumerate(muscles):
                    cols[f"stress_{mu}_Ncm2"] = value[:, j]
                value = value[:, m:]
            flat = value.reshape(n, -1)
            if value.ndim == 1:
                cols[f"run:{name}"] = value
            else:
                for j in range(flat.shape[1]):
                    cols[f"run:{name}:{j}"] = flat[:, j]
        else:
            meta[name] = _jsonable(value)
    if rebuild:
        meta["rebuilt"] = sorted(rebuild)
        cols["run:check"] = _checksum(run, rebuild)
    return cols, json.dumps(meta).encode()


def restore(table, meta: bytes, problem) -> Run:
    """The Run stored in a case file's table (a DataFrame) and metadata, its rebuilt arrays
    checked against the stored checksum; :class:`RunNotRestorable` where they differ."""
    info = json.loads(meta)
    n = len(table)
    rebuild = info.get("rebuild", {})
    shapes = info.get("shapes", {})
    muscles = info.get("stress_columns", [])
    kw = {}
    for f in fields(Run):
        name = f.name
        if name in shapes:
            shape = tuple(shapes[name])
            if name == "sigma_Ncm2":
                mus = np.column_stack([table[f"stress_{mu}_Ncm2"].to_numpy(float) for mu in muscles]) if muscles \
                    else np.zeros((n, 0))
                k = shape[1] - len(muscles)
                rest = np.column_stack([table[f"run:{name}:{j}"].to_numpy(float) for j in range(k)]) if k \
                    else np.zeros((n, 0))
                kw[name] = np.hstack([mus, rest])
            elif len(shape) == 1:
                kw[name] = table[f"run:{name}"].to_numpy()
            else:
                width = int(np.prod(shape[1:]))
                kw[name] = np.column_stack([table[f"run:{name}:{j}"].to_numpy() for j in range(width)]).reshape(shape)
        elif name in PER_FRAME_LISTS and f"run:{name}" in table:
            value = [str(v) for v in table[f"run:{name}"]]
            kw[name] = [Status(v) for v in value] if name == "method_status" else value
        elif name in info and name not in rebuild and name != "rebuildable":
            value = _from_json(info[name])
            if name in ("actuators", "actuator_units", "dofs", "muscles") and value is not None:
                value = tuple(value)
            if name == "method_status":
                value = [Status(s) for s in value]
            kw[name] = value
    placeholder = np.zeros((n, 0))  # required arrays that are rebuilt below
    run = Run(**{f.name: kw.get(f.name, placeholder) for f in fields(Run)
                 if f.name in kw or (f.default is MISSING and f.default_factory is MISSING)})
    # rebuild in dependency order: desired (states, times), then the model at the states, then the rest
    built: dict[str, dict] = {}
    for source in ("desired", "states", "desired_at"):
        names = [k for k, s in rebuild.items() if s == source]
        if names:
            built[source] = _rebuild(source, problem, run)
            missing = [k for k in names if k not in built[source]]
            if missing:
                raise RunNotRestorable(f"the problem cannot rebuild {', '.join(missing)} ({source})")
            run = replace(run, **{k: built[source][k] for k in names})
    act = rebuild.get("activation")
    if act:
        ub_source = act.split("/", 1)[1]
        if ub_source == "ub":
            ub = run.ub
        else:
            ub = (built.get(ub_source) or _rebuild(ub_source, problem, run))["ub"]
        run = replace(run, activation=_activation(run, ub))
    if info.get("rebuilt"):
        want = table["run:check"].to_numpy(float)
        got = _checksum(run, info["rebuilt"])
        if got.shape != want.shape:
            raise RunNotRestorable(f"the problem now has {got.shape[0]} frames where the run had {want.shape[0]}")
        bad = np.flatnonzero(np.abs(got - want) > CHECK_RTOL * np.maximum(1.0, np.abs(want)))
        if bad.size:
            raise RunNotRestorable(
                f"the rebuilt {', '.join(info['rebuilt'])} differ from the run's at {bad.size} frame(s), first "
                f"t = {run.t_s[bad[0]]:.4g} s (the model or the motion changed since it ran)")
    return run

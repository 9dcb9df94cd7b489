"""Runs kept for rescoring: a :class:`~solvers.method.Run` in its case file, each of its parts
stored whole or named by the source that rebuilds it.

A run is the frames it faced (:class:`~problems.frames.Frames`), the method's
:class:`~solvers.method.Answer`, and optionally the desired frames at its times and the
trajectory it followed.  Its frame problems (A is F x n x m: 0.6 MB per case, compressed, on the
salute) usually come from a source the problem rebuilds bit for bit, so :func:`plan` records,
where the run was made, one source per part:

* ``faced``: ``"desired"`` (the problem's desired frames: open-loop rows), ``"states"`` (the
  problem's model at the run's own states, which are stored: tracking, trajectory and OpenSim
  rows on our model), or ``"stored"``;
* ``desired``: ``"desired_at"`` (the problem's desired frames at the run's times) or ``"stored"``;
* the answer's ``activation``: ``"stress/solved"`` or ``"stress/faced"`` (σ / the ub it was
  computed with) or ``"stored"``.

:func:`restore` rebuilds what was left out and checks it against a per-frame checksum stored
with the run, so that a rescore after the model or the motion changed refuses the case instead
of scoring other frames than the method faced.  Every other part is serialised generically:
each per-frame array (first axis F) as columns (``stress_<muscle>_Ncm2`` for the muscles'
stresses, which the store keeps anyway; ``run:<part>.<name>`` for (F,) and
``run:<part>.<name>:<j>`` for (F, ...) arrays, flattened), everything else as JSON in the file's
metadata (``bench.harness.store.RUN_KEY``), with the store's format (:data:`RUN_FORMAT`).  So a new
per-frame quantity in ``Answer.extras`` round-trips with no change here.
"""

from __future__ import annotations

import json
from dataclasses import fields, replace

import numpy as np

from problems.errors import UsageError
from problems.frames import Frames
from solvers.base import Status
from solvers.method import Answer, Run

#: The layout of a stored run; a store written by another layout is refused (:func:`check_format`).
RUN_FORMAT = 2
#: Relative agreement of the rebuilt arrays' per-frame checksum with the stored one.
CHECK_RTOL = 1e-9
#: Frames' arrays that a build at the run's states recomputes (the states themselves are stored).
BUILT_AT_STATES = ("A", "b", "lb", "ub")
#: Answer fields that are lists of one string per frame.
PER_FRAME_LISTS = ("method_status", "messages")


class RunNotRestorable(ValueError):
    """A stored run whose rebuilt arrays differ from those it was made with (or that has none)."""


def check_format(meta: bytes | None, where: str) -> None:
    """Refuse a stored run written by another layout of the store, saying how to rerun."""
    if meta is None:
        return
    try:
        fmt = json.loads(meta).get("format")
    except (ValueError, AttributeError):
        return  # damage: the store names it where it reads the file
    if fmt != RUN_FORMAT:
        raise UsageError(f"{where} was written by an earlier version of the suite (stored-run format "
                         f"{fmt or 1}, this version reads {RUN_FORMAT}): run it again into a new folder "
                         f"(e.g. `python -m bench all --out NEW`) instead of --resume or --rescore")


def _same(a, b) -> bool:
    return a is b or (isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.shape == b.shape
                      and np.array_equal(a, b, equal_nan=True))


def _same_frames(a: Frames | None, b: Frames | None, names=Frames.ARRAYS) -> bool:
    return a is not None and b is not None and all(_same(getattr(a, k), getattr(b, k)) for k in names)


def _at_states(problem, faced: Frames) -> Frames | None:
    """The problem's model at the faced frames' states (None where it has no model or cannot
    take them)."""
    from problems.frames import build_frames

    if getattr(problem, "model", None) is None:
        return None
    try:
        return build_frames(problem.model, faced.t_s, faced.q_rad, faced.qd_rad_s, faced.qdd_rad_s2,
                            faced.f_hand_N)
    except (ValueError, RuntimeError):  # states the model cannot take (shape, non-finite)
        return None


def _activation(run: Run, source: str) -> np.ndarray:
    from problems.arm.muscles import activation_from_stress

    ub = run.ub if source == "stress/solved" else run.faced.ub
    return activation_from_stress(run.answer.sigma_Ncm2, ub)


def plan(run: Run, problem) -> dict[str, str]:
    """Where each part of the run comes from: part -> source (see the module's docstring)."""
    out = {"faced": "stored", "desired": "stored" if run.desired is not None else "none"}
    if _same_frames(run.faced, problem.frames()):
        out["faced"] = "desired"
    elif _same_frames(run.faced, _at_states(problem, run.faced), BUILT_AT_STATES):
        out["faced"] = "states"
    if run.desired is not None and _same_frames(run.desired, Run.desired_at(problem, run.faced.t_s)):
        out["desired"] = "desired_at"
    out["activation"] = "stored"
    for source in ("stress/solved", "stress/faced"):
        if run.answer.activation.shape == run.answer.sigma_Ncm2.shape and _same(run.answer.activation,
                                                                                _activation(run, source)):
            out["activation"] = source
            break
    return out


def _rebuilt(rebuild: dict[str, str]) -> list[tuple[str, str]]:
    """The (part, array) pairs a plan rebuilds: those the checksum covers."""
    names = {"desired": Frames.ARRAYS, "states": BUILT_AT_STATES}
    out = [("faced", k) for k in names.get(rebuild.get("faced"), ())]
    if rebuild.get("desired") == "desired_at":
        out += [("desired", k) for k in Frames.ARRAYS]
    return out


def _checksum(run: Run, pairs) -> np.ndarray:
    """Per frame, sum of |x| over the finite entries of the named arrays."""
    total = np.zeros(run.n_frames)
    for part, k in sorted(pairs):
        a = np.asarray(getattr(getattr(run, part), k), dtype=float).reshape(run.n_frames, -1)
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
        return {"__tuple__": [_jsonable(x) for x in v]}
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    return v


def _from_json(v):
    if isinstance(v, dict) and "__array__" in v:
        return np.asarray(v["__array__"], dtype=v["dtype"])
    if isinstance(v, dict) and "__tuple__" in v:
        return tuple(_from_json(x) for x in v["__tuple__"])
    if isinstance(v, dict):
        return {k: _from_json(x) for k, x in v.items()}
    return v


def _put(cols: dict, shapes: dict, key: str, value: np.ndarray, n: int) -> None:
    shapes[key] = list(value.shape)
    if value.ndim == 1:
        cols[f"run:{key}"] = value
    else:
        flat = value.reshape(n, -1)
        for j in range(flat.shape[1]):
            cols[f"run:{key}:{j}"] = flat[:, j]


def _get(table, shapes: dict, key: str) -> np.ndarray:
    shape = tuple(shapes[key])
    if len(shape) == 1:
        return table[f"run:{key}"].to_numpy()
    width = int(np.prod(shape[1:]))
    return np.column_stack([table[f"run:{key}:{j}"].to_numpy() for j in range(width)]).reshape(shape) if width \
        else np.zeros(shape)


def _frames_parts(frames: Frames, skip=()) -> tuple[dict, dict]:
    """A Frames' per-frame arrays (but ``skip``) and its other entries (names, per-unit forces)."""
    arrays = {k: getattr(frames, k) for k in Frames.ARRAYS if k not in skip}
    rest = {f.name: _jsonable(getattr(frames, f.name)) for f in fields(Frames) if f.name not in Frames.ARRAYS}
    return arrays, rest


def columns(run: Run, rebuild: dict[str, str], muscles) -> tuple[dict[str, np.ndarray], bytes]:
    """The run as per-frame columns for its case file and its metadata (JSON)."""
    n, m = run.n_frames, run.n_muscles
    cols: dict[str, np.ndarray] = {}
    shapes: dict[str, list] = {}
    meta: dict = {"format": RUN_FORMAT, "rebuild": rebuild, "shapes": shapes, "stress_columns": list(muscles)}
    skip = {"desired": Frames.ARRAYS, "states": BUILT_AT_STATES}.get(rebuild.get("faced"), ())
    arrays, meta["faced"] = _frames_parts(run.faced, skip)
    for k, v in arrays.items():
        _put(cols, shapes, f"faced.{k}", np.asarray(v), n)
    if run.desired is not None:
        arrays, meta["desired"] = _frames_parts(run.desired, Frames.ARRAYS if rebuild.get("desired") == "desired_at"
                                                else ())
        for k, v in arrays.items():
            _put(cols, shapes, f"desired.{k}", np.asarray(v), n)
    if run.q_desired_rad is not None:
        _put(cols, shapes, "q_desired_rad", np.asarray(run.q_desired_rad), n)
    answer: dict = {}
    for f in fields(Answer):
        name, value = f.name, getattr(run.answer, f.name)
        if name == "sigma_Ncm2":  # the muscles' stresses are the store's stress_ columns
            shapes["answer.sigma_Ncm2"] = list(value.shape)
            for j, mu in enumerate(muscles):
                cols[f"stress_{mu}_Ncm2"] = value[:, j]
            _put(cols, {}, "answer.sigma_Ncm2", value[:, m:], n)
        elif name == "activation" and rebuild.get("activation") != "stored":
            continue
        elif name in PER_FRAME_LISTS and len(value) == n:  # strings per frame: a (dictionary-encoded) column
            cols[f"run:answer.{name}"] = np.array([Status(v).value if name == "method_status" else str(v)
                                                   for v in value], dtype=object)
        elif name == "bounds" and value is not None:
            _put(cols, shapes, "answer.bounds.lb", np.asarray(value[0]), n)
            _put(cols, shapes, "answer.bounds.ub", np.asarray(value[1]), n)
        elif name == "extras":
            per = run.answer.per_frame()
            for k, v in per.items():
                _put(cols, shapes, f"extra.{k}", v, n)
            answer["extras"] = _jsonable(run.answer.summary())
        elif isinstance(value, np.ndarray) and value.ndim >= 1 and value.shape[0] == n:
            _put(cols, shapes, f"answer.{name}", value, n)
        else:
            answer[name] = _jsonable(value)
    meta["answer"] = answer
    pairs = _rebuilt(rebuild)
    if pairs:
        cols["run:check"] = _checksum(run, pairs)
    return cols, json.dumps(meta).encode()


def _frames_from(table, shapes: dict, part: str, rest: dict, n: int, fill: dict | None = None) -> Frames:
    kw = {k: _from_json(v) for k, v in rest.items()}
    for k in ("muscles", "dofs", "actuators", "actuator_units"):
        kw[k] = tuple(kw.get(k) or ())
    for k in Frames.ARRAYS:
        key = f"{part}.{k}"
        kw[k] = _get(table, shapes, key) if key in shapes else (fill or {}).get(k, np.zeros((n, 0)))
    return Frames(**kw)


def restore(table, meta: bytes, problem) -> Run:
    """The Run stored in a case file's table (a DataFrame) and metadata, its rebuilt arrays
    checked against the stored checksum; :class:`RunNotRestorable` where they differ."""
    info = json.loads(meta)
    if info.get("format") != RUN_FORMAT:
        raise RunNotRestorable(f"stored-run format {info.get('format') or 1}, this version reads {RUN_FORMAT}")
    n = len(table)
    rebuild, shapes = info["rebuild"], info["shapes"]
    muscles = info.get("stress_columns", [])
    # faced: stored, the desired frames, or the model at the stored states
    fill = {}
    if rebuild["faced"] == "desired":
        fill = {k: getattr(problem.frames(), k) for k in Frames.ARRAYS}
    faced = _frames_from(table, shapes, "faced", info["faced"], n, fill)
    if rebuild["faced"] == "states":
        built = _at_states(problem, faced)
        if built is None:
            raise RunNotRestorable("the problem cannot rebuild the frames at the run's states")
        faced = replace(faced, **{k: getattr(built, k) for k in BUILT_AT_STATES})
    desired = None
    if rebuild.get("desired") == "desired_at":
        desired = replace(Run.desired_at(problem, faced.t_s), **{k: _from_json(v) for k, v in info["desired"].items()})
    elif rebuild.get("desired") == "stored":
        desired = _frames_from(table, shapes, "desired", info["desired"], n)
    # the answer
    kw = {k: _from_json(v) for k, v in info["answer"].items()}
    mus = (np.column_stack([table[f"stress_{mu}_Ncm2"].to_numpy(float) for mu in muscles]) if muscles
           else np.zeros((n, 0)))
    width = shapes["answer.sigma_Ncm2"][1] - len(muscles)
    rest = (np.column_stack([table[f"run:answer.sigma_Ncm2:{j}"].to_numpy(float) for j in range(width)]) if width
            else np.zeros((n, 0)))
    kw["sigma_Ncm2"] = np.hstack([mus, rest])
    for name in PER_FRAME_LISTS:
        if f"run:answer.{name}" in table:
            value = [str(v) for v in table[f"run:answer.{name}"]]
            kw[name] = [Status(v) for v in value] if name == "method_status" else value
    if isinstance(kw.get("method_status"), list):
        kw["method_status"] = [Status(s) for s in kw["method_status"]]
    for key in shapes:
        if key.startswith("answer.") and key not in ("answer.sigma_Ncm2", "answer.bounds.lb", "answer.bounds.ub"):
            kw[key[len("answer."):]] = _get(table, shapes, key)
    if "answer.bounds.lb" in shapes:
        kw["bounds"] = (_get(table, shapes, "answer.bounds.lb"), _get(table, shapes, "answer.bounds.ub"))
    extras = dict(kw.get("extras") or {})
    extras.update({key[len("extra."):]: _get(table, shapes, key) for key in shapes if key.startswith("extra.")})
    kw["extras"] = extras
    kw.setdefault("activation", np.zeros((n, 0)))
    run = Run(faced=faced, answer=Answer(**kw), desired=desired,
              q_desired_rad=_get(table, shapes, "q_desired_rad") if "q_desired_rad" in shapes else None)
    if rebuild.get("activation", "stored") != "stored":
        run = replace(run, answer=replace(run.answer, activation=_activation(run, rebuild["activation"])))
    pairs = _rebuilt(rebuild)
    if pairs:
        want = table["run:check"].to_numpy(float)
        got = _checksum(run, pairs)
        if got.shape != want.shape:
            raise RunNotRestorable(f"the problem now has {got.shape[0]} frames where the run had {want.shape[0]}")
        bad = np.flatnonzero(np.abs(got - want) > CHECK_RTOL * np.maximum(1.0, np.abs(want)))
        if bad.size:
            parts = sorted({part for part, _ in pairs})
            raise RunNotRestorable(
                f"the rebuilt {' and '.join(parts)} frames differ from the run's at {bad.size} frame(s), first "
                f"t = {run.faced.t_s[bad[0]]:.4g} s (the model or the motion changed since it ran)")
    return run

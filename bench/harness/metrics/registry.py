"""The metrics' registry: each metric a registered function declaring the summary columns it writes.

A metric is a function ``fn(ctx: Scoring) -> dict`` returning its summary entries (and it may
add per-frame columns to ``ctx.frames``); :func:`metric` registers it with its columns, each
with a description that names its unit (units are also in the names: ``_Ncm2``, ``_deg``, ``_s``).
The summary's columns, the report's table and the column glossary derive from these
declarations; a row with a column nobody declared raises, and two declarations of one name
raise when the second is registered.  Columns a method reports itself (``Answer.extras``) are
declared by the method (``extra_columns``), so adding a method stays one file.  The suite's own metrics are
in :mod:`bench.harness.metrics.core` and :mod:`bench.harness.metrics.physical`, registered in that order (the
summary's column order) when the package is imported.
"""


from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import pandas as pd

from solvers.base import Tolerances

#: Below this (in the reserve's own unit, rad/s^2 or N m) a reserve or actuator counts as unused.
RESERVE_USED = 1e-6
#: A trajectory row is flagged when more than this share of its interior nodes ...
ARTEFACT_NODE_SHARE = 0.01
#: ... are more than this far (%) above or below the desired frames' static optimum ...
ARTEFACT_GAP_PCT = 1.0
#: ... while it tracks the desired motion closer than this (deg): the transcription shaped the answer.
ARTEFACT_TRACKING_DEG = 0.01
#: The criteria every row is scored under (eq. 1).
CRITERIA = (2, 3)


class UndeclaredColumnError(KeyError):
    """A summary row (or a method's ``Run.extras``) holds a column no metric or method declares:
    every column is declared once, so that its name has one meaning."""

    def __str__(self) -> str:
        return str(self.args[0])


class DuplicateColumnError(ValueError):
    """Two declarations of one column name (by metrics, or a metric and a method)."""


#: The case's identity, first in every row (declared here, written by the scorer).
IDENTITY = {"case_id": "the case's id: problem/method[backend]/mode?overrides",
            "problem": "problem name", "solver": "method name", "backend": "the method's backend",
            "mode": "open_loop, tracking or trajectory"}
#: Columns the harness adds to a row (timing and provenance; not metrics).
HARNESS = {"settings_fingerprint": "hash of the settings that change this case's answer",
           "wall_s": "wall time of the whole case, the method's process included (s)",
           "timing": "exclusive (one case at a time), two_lanes (one case of ours at a time, beside at most one "
                     "external tool's process on the other CPU) or contended (parallel workers)",
           "worker": "the Dask worker that ran the case",
           "message": "the method's own message, or why the case was skipped or failed"}


@dataclass(frozen=True)
class Metric:
    name: str
    fn: Callable[["Scoring"], dict]
    #: column -> description (unit included); or a function of the problem's DOF names
    columns: Mapping[str, str] | Callable[[tuple[str, ...]], Mapping[str, str]]
    #: columns shown in report.md's tables
    report: tuple[str, ...] = ()

    def declared(self, dofs) -> dict[str, str]:
        cols = self.columns(tuple(dofs)) if callable(self.columns) else self.columns
        return dict(cols)


_METRICS: dict[str, Metric] = {}


def metric(name: str, columns, report: tuple[str, ...] = ()):
    """Register ``fn`` as the metric ``name`` writing ``columns`` (see the module's docstring)."""
    def register(fn):
        new = Metric(name, fn, columns, tuple(report))
        probe = ("dof",)  # per-DOF columns are checked on a probe name
        taken = {c: m.name for m in _METRICS.values() if m.name != name for c in m.declared(probe)}
        taken.update({c: "the harness" for c in (*IDENTITY, *HARNESS)})
        for col in new.declared(probe):
            if col in taken:
                raise DuplicateColumnError(f"metric '{name}' declares column '{col}', already declared by {taken[col]}")
        missing = [c for c in new.report if c not in new.declared(probe)]
        if missing:
            raise ValueError(f"metric '{name}' reports undeclared column(s) {', '.join(missing)}")
        _METRICS[name] = new
        return fn
    return register


def metrics() -> list[Metric]:
    return list(_METRICS.values())


def method_columns() -> dict[str, str]:
    """Columns the registered methods report themselves (``extra_columns``), one meaning each."""
    from solvers.registry import methods

    out: dict[str, tuple[str, str]] = {}
    own = {c for m in _METRICS.values() for c in m.declared(("dof",))} | set(IDENTITY) | set(HARNESS)
    for meth in methods().values():
        for col, text in dict(getattr(meth, "extra_columns", {}) or {}).items():
            if col in own:
                raise DuplicateColumnError(f"method '{meth.name}' declares column '{col}', which a metric declares")
            if col in out and out[col][1] != text:
                raise DuplicateColumnError(f"column '{col}' is declared by methods '{out[col][0]}' and "
                                           f"'{meth.name}' with different meanings")
            out.setdefault(col, (meth.name, text))
    return {c: t for c, (_, t) in out.items()}


def glossary(dofs) -> dict[str, str]:
    """Every summary column, in the summary's order, with its description."""
    out = dict(IDENTITY)
    for m in _METRICS.values():
        out.update(m.declared(dofs))
    out.update(method_columns())
    out.update(HARNESS)
    return out


def summary_columns(dofs) -> list[str]:
    """Every column of summary.csv, in its order (units in the names)."""
    return list(glossary(dofs))


def report_columns() -> list[str]:
    """The columns of report.md's per-problem tables."""
    return ["problem", "solver", "backend", "mode"] + [c for m in _METRICS.values() for c in m.report]


def check_row(row: dict, dofs) -> None:
    """Raise :class:`UndeclaredColumnError` naming any column of a row that is not declared."""
    declared = set(glossary(dofs))
    unknown = sorted(k for k in row if k not in declared)
    if unknown:
        raise UndeclaredColumnError(f"summary column(s) {', '.join(unknown)} not declared (a metric in "
                                    "bench.harness.metrics, or the method's extra_columns; declare each once, "
                                    "with its unit)")


def criterion(sigma: np.ndarray, p: float) -> np.ndarray:
    """Eq. (1) per frame, (F, m) -> (F,), N/cm^2 (negative stresses count by magnitude)."""
    return np.sum(np.abs(sigma) ** p, axis=1) ** (1.0 / p)


@dataclass
class Scoring:
    """What a metric sees: the case, its run, our certificate on every frame and the per-frame
    table being built (``frames``; a metric may add columns)."""

    case: object
    run: object
    dofs: tuple[str, ...]
    threshold_Ncm2: float
    tol: Tolerances
    cert: dict
    statuses: list[str]
    frames: pd.DataFrame
    optimum: Callable[[float], np.ndarray]
    #: the optimum of the problem the certificate accepts answers of (bounds widened by its tolerance)
    certified_optimum: Callable[[float], np.ndarray]
    row: dict = field(default_factory=dict)  # entries of the metrics already run
    #: Measured activity the problem carries (problems.emg.Emg), or None
    emg: object = None
    #: The problem's muscle names (the run's own, else the model's), in column order
    muscles: tuple[str, ...] = ()
    #: The exact optimum of the activation criterion (sum (sigma/u)^2)^(1/2) for scales u (F, m + k)
    activation_optimum: Callable[[np.ndarray], np.ndarray] | None = None
    #: (p, relax_Ncm2) -> (F, 2): the exact optimum's criterion, whole and of its muscles alone, on the
    #: row's frames with the bounds widened by relax_Ncm2
    optimum_parts: Callable[[float, float], np.ndarray] | None = None
    #: the criterion the row's headline gap is taken in ("p2", or "activation_p2": Method.headline_criterion)
    headline: str = "p2"
    #: The joint loads the problem gives its rows (problems.opensim.loads.JointLoads), or None
    loads: object = None
    #: Body weight (N) of the row's joint loads, the reaction map (problems.opensim.loads.ReactionMap) and the
    #: row's forces in its column order, once the joint-loads metric has run
    body_weight_N: float | None = None
    reaction_map: object = None
    row_forces: np.ndarray | None = None

    @property
    def solved(self) -> np.ndarray:
        return self.cert["passed"]

    @property
    def n_solved(self) -> int:
        return int(self.solved.sum())

    @property
    def sigma(self) -> np.ndarray:
        """Stresses on certified frames, NaN elsewhere (F, m + actuators)."""
        return np.where(self.solved[:, None], self.run.answer.sigma_Ncm2, np.nan)

    def on_solved(self, values: np.ndarray) -> np.ndarray:
        return np.where(self.solved, values, np.nan)

    def worst(self, col: str) -> float:
        return self.worst_of(self.frames[col])

    @staticmethod
    def worst_of(values) -> float:
        values = np.asarray(values, dtype=float)
        return float(np.nanmax(values)) if np.isfinite(values).any() else np.nan

    def mean_solved(self, col: str) -> float:
        return float(np.nanmean(self.frames[col])) if self.n_solved else np.nan


@lru_cache(maxsize=1)
def actuator_sigma_max_Ncm2() -> float:
    """The sigma_max that turns an actuator's variable into its control (read once per process)."""
    from problems.arm.model_data import load_model_data

    return load_model_data().max_stress_Ncm2

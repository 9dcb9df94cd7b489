"""Metrics: registered functions, each declaring the summary columns it writes.

A metric is a function ``fn(ctx: Scoring) -> dict`` returning its summary entries (and it may
add per-frame columns to ``ctx.frames``); :func:`metric` registers it with its columns, each
with a description that names its unit (units are also in the names: ``_Ncm2``, ``_deg``, ``_s``).
The summary's columns, the report's table and the column glossary derive from these
declarations; a row with a column nobody declared raises, and two declarations of one name
raise when the second is registered.  Columns a method reports itself (``Answer.extras``) are
declared by the method (``extra_columns``), so adding a method stays one file.

Adding a metric: one function here (or in any module imported before scoring), e.g.::

    @metric("peak_stress", columns={"stress_peak_Ncm2": "largest muscle stress over solved frames (N/cm²)"})
    def peak_stress(ctx):
        return {"stress_peak_Ncm2": ctx.worst_of(np.nanmax(ctx.sigma[:, :ctx.run.n_muscles], axis=1))}

``bench report DIR --rescore`` recomputes every metric from the runs stored in DIR.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import pandas as pd

from problems.opensim.contact import GRAVITY_M_S2
from solvers.base import Status, Tolerances, kkt_residual, residual_inf
from solvers.kernels.dual_newton import solve_dual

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


# ---------------------------------------------------------------------------------------------
# The metrics, in the summary's column order.


@metric("status", report=("status", "frames_solved"), columns={
    "status": "ok (every frame certified), partial, infeasible_frames, failed, unconverged (every node "
              "certified, the whole-motion solve not), skipped, timeout, error",
    "frames": "frames (or mesh nodes) the method faced",
    "frames_solved": "frames that passed our certificate",
    "frames_infeasible": "frames the method reported infeasible (and our certificate did not pass)",
    "frames_method_solved": "frames the method itself claims solved",
    "frames_uncertified": "frames the method claims solved (or inaccurate) that our certificate rejects"})
def status(ctx: Scoring) -> dict:
    run, statuses, n = ctx.run, ctx.statuses, ctx.run.n_frames
    infeasible = sum(s == Status.INFEASIBLE.value for s in statuses)
    st = "ok" if ctx.n_solved == n else "infeasible_frames" if infeasible else "partial" if ctx.n_solved else "failed"
    if st == "ok" and run.answer.converged is False:
        st = "unconverged"
    return {"status": st, "frames": n, "frames_solved": ctx.n_solved, "frames_infeasible": infeasible,
            "frames_method_solved": int(sum(Status(s) is Status.SOLVED for s in run.answer.method_status)),
            "frames_uncertified": int(sum(s == Status.INACCURATE.value for s in statuses))}


@metric("criteria", report=("cost_p2", "cost_p3", "gap_p2_pct", "gap_p3_pct"), columns={
    "cost_p2": "mean over certified frames of C_2 = (sum sigma^2)^(1/2), eq. (1) (N/cm²)",
    "cost_p3": "mean over certified frames of C_3 = (sum |sigma|^3)^(1/3) (N/cm²)",
    "gap_p2_pct": "100 (mean C_2 - mean C_2*) / mean C_2*, C_2* the exact bounded optimum of the same "
                  "frames, over certified frames with an optimum (%)",
    "gap_p3_pct": "as gap_p2_pct for C_3 (%)",
    "gap_p2_certified_pct": "as gap_p2_pct, against the optimum of the problem the row was certified on: the "
                            "bounds widened by its bound tolerance (pinv: stresses down to xi); never below 0 but "
                            "for solver precision (%)",
    "gap_p2_frames_over_1pct": "certified frames whose own C_2 gap exceeds 1 %",
    "frames_without_optimum_p3": "certified frames where the exact p = 3 optimum did not converge"})
def criteria(ctx: Scoring) -> dict:
    frames, sigma, solved = ctx.frames, ctx.sigma, ctx.solved
    out = {}
    for p in CRITERIA:
        c, opt = criterion(sigma, p), ctx.optimum(p)
        frames[f"cost_p{p}"] = c
        frames[f"opt_p{p}"] = opt
        with np.errstate(invalid="ignore", divide="ignore"):
            frames[f"gap_p{p}_pct"] = 100 * (c - opt) / opt
        # the gap over the certified frames where this criterion's own optimum exists
        used = solved & np.isfinite(opt)
        out[f"cost_p{p}"] = float(np.nanmean(c)) if ctx.n_solved else np.nan
        out[f"gap_p{p}_pct"] = (100 * (c[used].mean() - opt[used].mean()) / opt[used].mean()
                                if used.any() else np.nan)
    relaxed = ctx.certified_optimum(2)
    used = solved & np.isfinite(relaxed)
    c2 = frames["cost_p2"].to_numpy()
    out["gap_p2_certified_pct"] = (100 * (c2[used].mean() - relaxed[used].mean()) / relaxed[used].mean()
                                   if used.any() else np.nan)
    used2 = solved & np.isfinite(frames["opt_p2"])
    out["gap_p2_frames_over_1pct"] = int(np.sum(frames["gap_p2_pct"][used2] > 1.0))
    out["frames_without_optimum_p3"] = int(np.sum(solved & ~np.isfinite(frames["opt_p3"])))
    return out


@lru_cache(maxsize=1)
def _sigma_max_Ncm2() -> float:
    """The sigma_max that turns an actuator's variable into its control (read once per process)."""
    from problems.arm.model_data import load_model_data

    return load_model_data().max_stress_Ncm2


def activation_scale(run) -> np.ndarray | None:
    """Per variable, the stress that is activation (or control) 1: a muscle's deliverable stress in
    the frames it faced (its ub there), an actuator's sigma_max (its variable is control x sigma_max);
    None where a muscle has no finite positive ub (that criterion is not defined there)."""
    m = run.n_muscles
    u = np.asarray(run.faced.ub, dtype=float).copy()
    if not (np.isfinite(u[:, :m]).all() and (u[:, :m] > 0).all()):
        return None
    u[:, m:] = _sigma_max_Ncm2()
    return u


@metric("activation", columns={
    "cost_activation_p2": "mean over certified frames of (sum (sigma/u)^2)^(1/2), u a muscle's deliverable "
                          "stress in its frames and an actuator's sigma_max: the activation criterion that SO "
                          "with physiology on and MocoInverse minimise (activations and controls)",
    "gap_activation_p2_pct": "100 (mean - mean*) / mean* of the activation criterion against its exact optimum on "
                             "the same frames and bounds, over certified frames with an optimum (%)"})
def activation(ctx: Scoring) -> dict:
    u = activation_scale(ctx.run)
    if u is None or ctx.activation_optimum is None:
        return {}
    cost = criterion(ctx.sigma / u, 2.0)
    opt = ctx.activation_optimum(u)
    used = ctx.solved & np.isfinite(opt)
    return {"cost_activation_p2": float(np.nanmean(cost)) if ctx.n_solved else np.nan,
            "gap_activation_p2_pct": (100 * (cost[used].mean() - opt[used].mean()) / opt[used].mean()
                                      if used.any() else np.nan)}


@metric("headline", report=("gap_headline_pct",), columns={
    "gap_headline_pct": "the row's headline gap, one rule for every row: in its method's own criterion (the "
                        "activation criterion's gap_activation_p2_pct for SO with physiology on and MocoInverse), "
                        "else gap_p2_muscles_pct, the excess over the exact optimum relative to the optimum's "
                        "muscle part (not diluted by residual actuators); where that is below 0 (a row certified on "
                        "widened bounds, e.g. pinv with xi < 0 as a relaxation) the same against the optimum of "
                        "the widened problem; never below 0 but for solver precision (%)",
    "headline_criterion": "the criterion gap_headline_pct is taken in: p2 or activation_p2",
    "gap_p2_muscles_pct": "100 (mean C_2 - mean C_2*) / mean C_2*(muscles): the excess over the optimum of the "
                          "problem as posed relative to the optimum's muscle part (on the arm, no actuators: "
                          "gap_p2_pct) (%)",
    "cost_p2_muscles": "mean over certified frames of C_2 of the muscles alone (N/cm²); below the optimum's "
                       "where a row shifts load to actuators",
    "gap_p2_muscles_only_pct": "100 (mean C_2(muscles) - mean C_2*(muscles)) / mean C_2*(muscles): the muscles "
                               "against the optimum's muscles; negative where a row shifts load to actuators (%)"})
def headline(ctx: Scoring) -> dict:
    if ctx.optimum_parts is None:
        return {}
    m, solved = ctx.run.n_muscles, ctx.solved
    c2 = criterion(ctx.sigma, 2.0)
    c2_mus = criterion(ctx.sigma[:, :m], 2.0)
    out = {"cost_p2_muscles": float(np.nanmean(c2_mus)) if ctx.n_solved else np.nan}

    def excess(parts, cost):
        used = solved & np.isfinite(parts).all(axis=1)
        if not used.any() or not parts[used, 1].mean() > 0:
            return np.nan
        return 100 * (cost[used].mean() - parts[used, 0].mean()) / parts[used, 1].mean()

    posed = ctx.optimum_parts(2.0, 0.0)
    out["gap_p2_muscles_pct"] = excess(posed, c2)
    used = solved & np.isfinite(posed).all(axis=1)
    out["gap_p2_muscles_only_pct"] = (100 * (c2_mus[used].mean() - posed[used, 1].mean()) / posed[used, 1].mean()
                                      if used.any() and posed[used, 1].mean() > 0 else np.nan)
    if ctx.headline == "activation_p2":
        out["headline_criterion"] = "activation_p2"
        out["gap_headline_pct"] = ctx.row.get("gap_activation_p2_pct", np.nan)
    else:
        out["headline_criterion"] = "p2"
        gap = out["gap_p2_muscles_pct"]
        if gap < -BELOW_OPTIMUM_PCT:  # below the posed optimum: it used the widened bounds it was certified on
            gap = excess(ctx.optimum_parts(2.0, ctx.tol.bound_Ncm2), c2)
        out["gap_headline_pct"] = gap
    return out


#: A gap further below 0 than this (%) is no rounding: the row left the posed problem's bounds (certified on
#: widened ones, e.g. pinv with xi = -1 N/cm2), and its headline is then taken against the widened optimum.
BELOW_OPTIMUM_PCT = 1e-6


@metric("certificate", report=("residual_max", "bound_violation_max_Ncm2"), columns={
    "residual_max": "largest ||A sigma - b||_inf over certified frames (rad/s²)",
    "residual_uncertified_max": "largest ||A sigma - b||_inf over finite frames the certificate rejected (rad/s²)",
    "residual_desired_max": "largest residual on the problem's own desired frames at the row's times, for "
                            "methods that build their own frames (rad/s²)",
    "residual_tolerance_rel": "the certificate's residual tolerance, relative to max(1, ||b||_inf)",
    "bound_tolerance_Ncm2": "the certificate's bound tolerance (N/cm²)",
    "bound_violation_max_Ncm2": "largest violation of lb <= sigma <= ub over certified frames (N/cm²)",
    "bound_violation_uncertified_max_Ncm2": "largest violation of lb <= sigma <= ub over finite frames the "
                                            "certificate rejected (N/cm²)"})
def certificate(ctx: Scoring) -> dict:
    run, frames, cert, solved = ctx.run, ctx.frames, ctx.cert, ctx.solved
    frames["residual"] = ctx.on_solved(cert["residual"])
    frames["residual_any"] = cert["residual"]  # also where the certificate failed
    frames["bound_violation_Ncm2"] = ctx.on_solved(cert["violation"])
    frames["bound_violation_any_Ncm2"] = cert["violation"]  # also where the certificate failed
    out = {"residual_max": ctx.worst("residual"),
           "residual_uncertified_max": ctx.worst_of(np.where(solved, np.nan, cert["residual"])),
           "residual_desired_max": np.nan,
           "residual_tolerance_rel": ctx.tol.residual_rel, "bound_tolerance_Ncm2": ctx.tol.bound_Ncm2,
           "bound_violation_max_Ncm2": ctx.worst("bound_violation_Ncm2"),
           "bound_violation_uncertified_max_Ncm2": ctx.worst_of(np.where(solved, np.nan, cert["violation"]))}
    if run.desired is not None:
        frames["residual_desired"] = np.where(cert["finite"], residual_inf(
            run.desired.A, np.nan_to_num(run.answer.sigma_Ncm2), run.desired.b), np.nan)
        out["residual_desired_max"] = ctx.worst("residual_desired")
    return out


def own_criterion_p(case) -> float:
    """The exponent p of the criterion the row's method minimises exactly on the problem's own bounds, as the
    method declares it (``Method.exact_criterion_p``: qp_bounded 2, nlp_p3 3, nlp_p its criterion.p), NaN
    for the others and for a method not registered in this process."""
    from bench.harness.settings import default_settings
    from problems.errors import UsageError
    from solvers.registry import UnknownSolverError, get_method

    try:
        method = get_method(getattr(case, "solver", ""))
    except UnknownSolverError:
        return float("nan")
    declared = getattr(method, "exact_criterion_p", None)
    try:
        p = declared(case.backend, case.settings(default_settings())) if declared is not None else None
    except UsageError:  # a stored row's parameter this version refuses: no criterion to check it against
        return float("nan")
    return float("nan") if p is None else float(p)


def _kkt_at(ctx: Scoring, p: float, fixed) -> np.ndarray:
    run, solved = ctx.run, ctx.solved
    res = np.full(run.n_frames, np.nan)
    if solved.any():
        s_ok = np.nan_to_num(ctx.sigma)[solved]
        res[solved] = kkt_residual(run.faced.A[solved], s_ok, run.lb[solved], run.ub[solved],
                                   p * np.sign(s_ok) * np.abs(s_ok) ** (p - 1), fixed=fixed)
    return res


@metric("kkt", columns={
    "kkt_p2_max": "largest stationarity residual of the bounded p = 2 problem at the row's stresses, over "
                  "certified frames (0 at its optimum)",
    "kkt_p3_max": "as kkt_p2_max for p = 3",
    "kkt_p": "the exponent of the criterion the row's method minimises exactly, as the method declares it "
             "(qp_bounded 2, nlp_p3 3, nlp_p its criterion.p; empty for the others)",
    "kkt_p_max": "as kkt_p2_max for the row's own criterion kkt_p: at most 1e-9 where the answer is its exact "
                 "optimum (stationarity and the bound multipliers' signs, relative to max(1, |grad f|) over the "
                 "variables the equations do not fix)",
    "kkt_p_frames_over_1e-9": "certified frames whose kkt_p residual exceeds 1e-9"})
def kkt(ctx: Scoring) -> dict:
    from solvers.kernels.presolve import fixed_by_equations

    out = {}
    solved = ctx.solved
    fixed = fixed_by_equations(ctx.run.faced.A[solved])[0] if solved.any() else None  # once, for every p
    for p in CRITERIA:
        ctx.frames[f"kkt_p{p}"] = _kkt_at(ctx, p, fixed)
        out[f"kkt_p{p}_max"] = ctx.worst(f"kkt_p{p}")
    own = own_criterion_p(ctx.case)
    out["kkt_p"] = own
    if np.isfinite(own):
        ctx.frames["kkt_p"] = ctx.frames[f"kkt_p{int(own)}"] if own in CRITERIA else _kkt_at(ctx, own, fixed)
        out["kkt_p_max"] = ctx.worst("kkt_p")
        out["kkt_p_frames_over_1e-9"] = int(np.sum(ctx.frames["kkt_p"] > KKT_OPTIMAL))
    else:
        out["kkt_p_max"], out["kkt_p_frames_over_1e-9"] = np.nan, np.nan
    return out


#: The KKT residual at or below which an answer counts as its criterion's exact optimum (issue 25).
KKT_OPTIMAL = 1e-9


def _error_columns(dofs) -> dict[str, str]:
    out = {"rms_error_deg_max": "largest per-DOF RMS tracking error over the frames (deg)",
           "max_error_deg": "largest absolute tracking error of any DOF at any frame (deg)"}
    for d in dofs:
        out[f"rms_error_{d}_deg"] = f"RMS tracking error of {d} (deg)"
        out[f"max_error_{d}_deg"] = f"largest absolute tracking error of {d} (deg)"
    return out


@metric("tracking_error", columns=_error_columns, report=("rms_error_deg_max",))
def tracking_error(ctx: Scoring) -> dict:
    run, frames = ctx.run, ctx.frames
    err = run.error_deg
    out = {c: np.nan for c in _error_columns(ctx.dofs)}
    for j, d in enumerate(ctx.dofs):
        frames[f"err_{d}_deg"] = err[:, j] if err is not None else np.nan
        frames[f"q_{d}_rad"] = run.faced.q_rad[:, j] if err is not None else np.nan
    if err is not None:
        out["rms_error_deg_max"] = float(np.nanmax(np.sqrt(np.nanmean(err**2, axis=0))))
        out["max_error_deg"] = float(np.nanmax(np.abs(err)))
        for j, d in enumerate(ctx.dofs):
            out[f"rms_error_{d}_deg"] = float(np.sqrt(np.nanmean(err[:, j] ** 2)))
            out[f"max_error_{d}_deg"] = float(np.nanmax(np.abs(err[:, j])))
    return out


@metric("recruitment", report=("active_mean", "eliminated_mean", "saturated_mean"), columns={
    "active_mean": "mean over certified frames of the muscles more than the active threshold above their "
                   "lower bound",
    "active_max": "most active muscles on any certified frame",
    "eliminated_mean": "mean serial eliminations per frame (pinv)",
    "saturated_mean": "mean saturated muscles per frame (pinv's saturation pass)",
    "activation_over_1_frames": "certified frames with some activation above 1"})
def recruitment(ctx: Scoring) -> dict:
    run, frames = ctx.run, ctx.frames
    m, n = run.n_muscles, run.n_frames
    above = np.nan_to_num(ctx.sigma)[:, :m] - np.nan_to_num(run.lb[:, :m])  # at its minimum: not recruited
    frames["active"] = ctx.on_solved(np.sum(above > ctx.threshold_Ncm2, axis=1))
    counts = run.answer.per_frame()
    eliminated = counts.get("eliminated", np.zeros(n))
    saturated = counts.get("saturated", np.zeros(n))
    frames["eliminated"] = eliminated
    frames["saturated"] = saturated
    frames["activation_max"] = ctx.on_solved(np.max(np.nan_to_num(run.answer.activation[:, :m], nan=0.0), axis=1))
    return {"active_mean": ctx.mean_solved("active"), "active_max": ctx.worst("active"),
            "eliminated_mean": float(np.mean(eliminated)), "saturated_mean": float(np.mean(saturated)),
            "activation_over_1_frames": int(np.sum(frames["activation_max"] > 1.0 + 1e-9))}


@metric("work", report=("time_solve_s", "time_frame_median_s"), columns={
    "time_setup_s": "the method's set-up time (s)",
    "time_solve_s": "the method's solve time over every frame (s)",
    "time_frame_median_s": "median time per frame (s)",
    "time_frame_p90_s": "90th percentile of the time per frame (s)",
    "iterations_mean": "mean iterations per frame (the solver's own count)"})
def work(ctx: Scoring) -> dict:
    run = ctx.run
    ctx.frames["iterations"] = run.answer.iterations
    ctx.frames["time_s"] = run.answer.time_frame_s
    timed = bool(np.isfinite(run.answer.time_frame_s).any())
    return {"time_setup_s": run.answer.time_setup_s, "time_solve_s": run.answer.time_solve_s,
            "time_frame_median_s": float(np.nanmedian(run.answer.time_frame_s)) if timed else np.nan,
            "time_frame_p90_s": float(np.nanpercentile(run.answer.time_frame_s, 90)) if timed else np.nan,
            "iterations_mean": float(np.mean(run.answer.iterations))}


@metric("reserves", columns={
    "reserve_max_Nm": "largest reserve torque used (N m; OpenSim methods)",
    "reserve_max_rad_s2": "largest acceleration reserve used (rad/s²; the QPs' reserve option)",
    "frames_needing_reserves": f"frames where a reserve above {RESERVE_USED:g} was used"})
def reserves(ctx: Scoring) -> dict:
    run = ctx.run
    used = run.answer.reserves()
    if used is None:
        return {}
    supplied, unit = used
    res_max = np.nanmax(np.abs(supplied), axis=1) if supplied.size else np.zeros(run.n_frames)
    ctx.frames[f"reserve_max_{unit}"] = res_max
    return {f"reserve_max_{unit}": float(np.nanmax(res_max)) if res_max.size else 0.0,
            "frames_needing_reserves": int(np.sum(res_max > RESERVE_USED))}


@metric("actuators", columns={
    "actuators": "the problem's declared actuators (columns after the muscles')",
    "actuator_max_Nm": "largest torque of a declared torque actuator over certified frames (N m)",
    "actuator_max_N": "largest force of a declared force actuator over certified frames (N)",
    "frames_using_actuators": f"certified frames where some declared actuator exceeds {RESERVE_USED:g}",
    "muscle_share_mean": "mean over certified frames of the muscles' share of the accelerations produced, "
                         "|A_m sigma_m| / (|A_m sigma_m| + |A_a x_a|), 2-norms (1: the muscles alone)",
    "muscle_share_min": "its smallest over certified frames"})
def actuators(ctx: Scoring) -> dict:
    run = ctx.run
    if not run.faced.actuators:
        return {}
    force = run.actuator_force
    columns = {f"actuator_{name}_{run.units[j]}": ctx.on_solved(force[:, j])
               for j, name in enumerate(run.faced.actuators)}
    out = {"actuators": len(run.faced.actuators)}
    for unit in (u for u in ("Nm", "N") if u in run.units):  # torques and forces apart
        cols = [j for j, u in enumerate(run.units) if u == unit]
        columns[f"actuator_max_{unit}"] = ctx.on_solved(np.max(np.abs(np.nan_to_num(force[:, cols])), axis=1))
    # all at once: one column at a time fragments the table at a model's 30 actuators
    ctx.frames = pd.concat([ctx.frames, pd.DataFrame(columns, index=ctx.frames.index)], axis=1)
    for unit in (u for u in ("Nm", "N") if u in run.units):
        out[f"actuator_max_{unit}"] = ctx.worst(f"actuator_max_{unit}")
    total = ctx.on_solved(np.max(np.abs(np.nan_to_num(force)), axis=1))
    out["frames_using_actuators"] = int(np.sum(total > RESERVE_USED))
    m = run.n_muscles
    x = np.nan_to_num(np.asarray(run.answer.sigma_Ncm2, dtype=float))
    by_muscles = np.linalg.norm(np.einsum("fnm,fm->fn", run.faced.A[:, :, :m], x[:, :m]), axis=1)
    by_actuators = np.linalg.norm(np.einsum("fnm,fm->fn", run.faced.A[:, :, m:], x[:, m:]), axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        share = ctx.on_solved(by_muscles / (by_muscles + by_actuators))
    out["muscle_share_mean"] = float(np.nanmean(share)) if np.isfinite(share).any() else np.nan
    out["muscle_share_min"] = float(np.nanmin(share)) if np.isfinite(share).any() else np.nan
    return out


@metric("emg", columns={
    "emg_channels": "EMG channels the problem carries (each the envelope of a muscle group, normalised to its own "
                    "peak: shape and timing are compared, not magnitude)",
    "emg_r_mean": "mean over channels of Pearson's r between EMG and the predicted activation (mean of the "
                  "channel's muscles, sigma/ub) at zero lag, certified frames (silent channels left out)",
    "emg_r_best_mean": "mean over channels of the best r with EMG leading by 0-150 ms",
    "emg_lag_ms_mean": "mean over channels of that best lag (ms; the electromechanical delay)",
    "emg_onoff_mean": "mean over channels of the share of frames where EMG and prediction agree on on/off (on: "
                      "above 20 % of the signal's own peak; a silent channel disagrees wherever EMG is on)",
    "emg_silent_channels": "channels whose prediction never turns on (range below 0.01 activation): no r",
    "emg_by_channel": "per channel, as JSON: r, r_best, lag_ms, onoff_agreement, emg_peak_t_s, pred_peak_t_s, "
                      "silent, frames (also in emg.csv)"},
    report=("emg_r_mean", "emg_onoff_mean"))
def emg_agreement(ctx: Scoring) -> dict:
    import json

    from problems.emg import agreement, channel_predictions

    emg, run = ctx.emg, ctx.run
    if emg is None or ctx.n_solved == 0:
        return {}
    # the method's activation (sigma over the deliverable stress of the problem's frames, or its own),
    # on certified frames
    own = np.asarray(run.answer.activation, dtype=float)[:, :run.n_muscles]
    activation = np.where(ctx.solved[:, None], own, np.nan)
    pred = channel_predictions(activation, ctx.muscles, emg)
    envelope = emg.at(run.faced.t_s)
    columns, per = {}, []
    for c, channel in enumerate(emg.channels):
        columns[f"emg_{channel}"] = envelope[:, c]
        columns[f"emg_pred_{channel}"] = pred[:, c]
        per.append(agreement(run.faced.t_s, pred[:, c], emg, c))
    ctx.frames = pd.concat([ctx.frames, pd.DataFrame(columns, index=ctx.frames.index)], axis=1)
    heard = [a for a in per if not a["silent"]]

    def mean(key: str, rows) -> float:
        values = [a[key] for a in rows if np.isfinite(a[key])]
        return float(np.mean(values)) if values else np.nan

    return {"emg_channels": len(per), "emg_r_mean": mean("r", heard), "emg_r_best_mean": mean("r_best", heard),
            "emg_lag_ms_mean": mean("lag_ms", heard), "emg_onoff_mean": mean("onoff_agreement", per),
            "emg_silent_channels": int(sum(a["silent"] for a in per)),
            "emg_by_channel": json.dumps({a["channel"]: {k: v for k, v in a.items() if k != "channel"} for a in per},
                                         allow_nan=True)}


def _excludes_passive(solver: str) -> bool:
    """Whether the method's stresses leave out what the muscles exert whatever their activation (it declares
    ``stress_excludes_passive``; its runs carry that force in ``extras['passive_Ncm2']``)."""
    from solvers.registry import UnknownSolverError, get_method

    try:
        return bool(getattr(get_method(solver), "stress_excludes_passive", False))
    except UnknownSolverError:
        return False


def row_forces(ctx: Scoring, names: tuple[str, ...], force_per_unit_control: np.ndarray,
               sigma_max_Ncm2: float | None = None) -> np.ndarray | None:
    """The forces the row's actuators exert (F, k) in the order of ``names`` (N along a muscle's path: its
    stress, with what it exerts whatever its activation (``extras['passive_Ncm2']``), times F_max / sigma_max,
    sigma_max the model's (None: the suite's); N or N m for another actuator), or None when the row's actuators
    are not those names."""
    run = ctx.run
    m = run.n_muscles
    own = list(ctx.muscles[:m]) + list(run.faced.actuators)
    if sorted(own) != sorted(names) or len(own) != len(names):
        return None
    sigma = np.asarray(run.answer.sigma_Ncm2, dtype=float)
    muscle = sigma[:, :m].copy()
    passive = run.answer.extras.get("passive_Ncm2")
    if passive is not None:
        muscle = muscle + np.asarray(passive, dtype=float)
    where = {n: j for j, n in enumerate(names)}
    forces = np.empty((run.n_frames, len(names)))
    sigma_max = sigma_max_Ncm2 or _sigma_max_Ncm2()
    for j, name in enumerate(own[:m]):
        forces[:, where[name]] = muscle[:, j] * force_per_unit_control[where[name]] / sigma_max
    if run.faced.actuators:
        for j, name in enumerate(run.faced.actuators):
            forces[:, where[name]] = run.actuator_force[:, j]
    return forces


@metric("joint_loads", columns={
    "joint_loads": "per joint, as JSON: its child body, the peak and mean over certified frames of the resultant "
                   "reaction force on the child (N and BW) and the peak's time (s); the per-frame components are "
                   "jr_<joint>_<fx..mz>_<N|Nm> (on the child, in the child's frame, at the child frame's origin "
                   "jr_<joint>_<px..pz>_m: OpenSim JointReaction's 'on child, in child'), beside the row's "
                   "equation residual (residual_any): forward dynamics with the row's forces",
    "joint_load_peak_N": "the largest peak resultant joint reaction force over the joints (N)",
    "joint_load_peak_BW": "the same in body weights (where a body mass is known)",
    "joint_load_peak_joint": "the joint where it is",
    "body_mass_kg": "the body mass BW is of: the problem's (key body_mass_kg), else a whole-body OpenSim model's "
                    "total mass; none on the built-in arm, a limb (its loads in N only)",
    "joint_loads_note": "why a row carries no joint loads"})
def joint_loads(ctx: Scoring) -> dict:
    """Joint reactions of every row, from the row's own forces at its own states: OpenSim's map on problems from
    OpenSim files (:mod:`problems.opensim.loads`, :mod:`problems.opensim.reactions`), our equations' on the arm
    and our own model files (:mod:`problems.arm.loads`)."""
    import json

    from problems.errors import UsageError

    loads, run = ctx.loads, ctx.run
    if loads is None or ctx.n_solved == 0:
        return {}
    if _excludes_passive(getattr(ctx.case, "solver", "")) and "passive_Ncm2" not in run.answer.extras:
        return {"joint_loads_note": f"a {ctx.case.solver} run stored before its muscles' passive force was kept "
                                    "(extras['passive_Ncm2']): its joint loads would leave that force out; rerun it"}
    try:
        rmap = loads.at(run.faced, ctx.dofs)
    except UsageError as exc:
        return {"joint_loads_note": str(exc)}
    except Exception as exc:  # OpenSim's own failure: a note, never the row lost
        return {"joint_loads_note": f"the reaction map could not be built ({type(exc).__name__}: "
                                    f"{str(exc).strip().splitlines()[-1][:200] if str(exc).strip() else ''})"}
    forces = row_forces(ctx, rmap.actuators, rmap.force_per_unit_control, rmap.sigma_max_Ncm2)
    if forces is None:
        return {"joint_loads_note": "the row's muscles and actuators are not the model's ("
                                    f"{len(rmap.actuators)} in the model): no joint loads"}
    finite = np.isfinite(forces).all(axis=1)
    reaction = rmap.loads(np.where(finite[:, None], forces, 0.0))
    reaction[~finite] = np.nan
    # BW where a body mass is known: the problem's, or a whole-body model's own (not a limb's, as the arm's)
    mass = float(loads.body_mass_kg or (rmap.mass_kg if loads.model_is_whole_body else np.nan))
    bw = mass * GRAVITY_M_S2
    ctx.body_weight_N = bw if np.isfinite(bw) else None
    ctx.reaction_map, ctx.row_forces = rmap, forces
    columns, per = {}, {}
    passive = run.answer.extras.get("passive_Ncm2")
    if passive is not None:  # the muscles' force beyond sigma x PCSA, for the force file (bench.harness.output)
        where = {n: j for j, n in enumerate(rmap.actuators)}
        for j, mu in enumerate(ctx.muscles[:run.n_muscles]):
            columns[f"passive_force_{mu}_N"] = (np.asarray(passive, dtype=float)[:, j]
                                                * rmap.force_per_unit_control[where[mu]]
                                                / (rmap.sigma_max_Ncm2 or _sigma_max_Ncm2()))
    for i, (joint, body) in enumerate(zip(rmap.joints, rmap.bodies)):
        for c, comp in enumerate(("fx", "fy", "fz", "mx", "my", "mz")):
            columns[f"jr_{joint}_{comp}_{'N' if c < 3 else 'Nm'}"] = ctx.on_solved(reaction[:, i, c])
        for c, comp in enumerate(("px", "py", "pz")):
            columns[f"jr_{joint}_{comp}_m"] = rmap.point[:, i, c]
        resultant = ctx.on_solved(np.linalg.norm(reaction[:, i, :3], axis=1))
        columns[f"jr_{joint}_F_N"] = resultant
        ok = np.isfinite(resultant)
        peak = int(np.nanargmax(np.where(ok, resultant, -np.inf))) if ok.any() else None
        per[joint] = {"body": body, "peak_N": float(resultant[peak]) if peak is not None else np.nan,
                      "peak_BW": float(resultant[peak] / bw) if peak is not None else np.nan,
                      "peak_t_s": float(run.faced.t_s[peak]) if peak is not None else np.nan,
                      "mean_N": float(np.nanmean(resultant)) if ok.any() else np.nan,
                      "mean_BW": float(np.nanmean(resultant) / bw) if ok.any() else np.nan}
    ctx.frames = pd.concat([ctx.frames, pd.DataFrame(columns, index=ctx.frames.index)], axis=1)
    worst = max(per, key=lambda j: np.nan_to_num(per[j]["peak_N"], nan=-np.inf))
    return {"joint_loads": json.dumps(per, allow_nan=True), "joint_load_peak_N": per[worst]["peak_N"],
            "joint_load_peak_BW": per[worst]["peak_BW"], "joint_load_peak_joint": worst, "body_mass_kg": mass}


#: Hicks et al. (2015): residual forces at most this share of the peak external force ...
RESIDUAL_FORCE_SHARE = 0.05
#: ... and residual moments at most this share of COM height times the peak external force;
RESIDUAL_MOMENT_SHARE = 0.01
#: a reserve's peak at most this share of the peak joint moment at its coordinate (../shared/FIELD.md).
RESERVE_SHARE = 0.10


@metric("residual_thresholds", columns={
    "external_force_peak_N": "peak over the row's frames of the resultant external force on the model (N)",
    "com_height_m": "mean height of the model's centre of mass over the row's frames (m, along -gravity)",
    "residual_force_max_N": "largest residual force (actuators on the coordinates of a joint to ground) over "
                            "certified frames (N)",
    "residual_force_limit_N": f"Hicks et al. 2015: {RESIDUAL_FORCE_SHARE:.0%} of the peak external force (N)",
    "residual_moment_max_Nm": "largest residual moment over certified frames (N m)",
    "residual_moment_limit_Nm": f"Hicks et al. 2015: {RESIDUAL_MOMENT_SHARE:.0%} of COM height times the peak "
                                "external force (N m)",
    "residuals_within_limits": "both residual maxima within their limits",
    "reserve_share_max": "largest over the reserves (actuators on other coordinates) of the reserve's peak over "
                         "the peak generalized force the motion needs at its coordinate",
    "reserve_share_actuator": "the reserve where it is",
    "reserves_within_limit": f"every reserve's peak within {RESERVE_SHARE:.0%} of its coordinate's peak moment"})
def residual_thresholds(ctx: Scoring) -> dict:
    """A row's residual and reserve actuators against published thresholds (every row of a problem from OpenSim
    files that has them; a gait model without a force plate under one foot fails them, and says so)."""
    rmap, forces = ctx.reaction_map, ctx.row_forces
    if rmap is None or forces is None or not rmap.actuator_coordinate:
        return {}
    run = ctx.run
    solved = ctx.solved & np.isfinite(forces).all(axis=1)
    out: dict = {}
    ext = np.linalg.norm(rmap.external_force_N, axis=1)
    peak_ext = float(ext.max()) if ext.size else 0.0
    height = float(np.mean(rmap.com_m @ rmap.up)) if rmap.com_m is not None and len(rmap.com_m) else np.nan
    units = dict(zip(run.faced.actuators, run.units))
    residual = [j for j, (name, c) in enumerate(zip(rmap.actuators, rmap.actuator_coordinate))
                if c and c in rmap.root_coordinates]
    reserve = [j for j, c in enumerate(rmap.actuator_coordinate) if c and c not in rmap.root_coordinates]
    if peak_ext > 0 and residual and solved.any():
        out.update(external_force_peak_N=peak_ext, com_height_m=height)
        for unit, key, limit in (("N", "force", RESIDUAL_FORCE_SHARE * peak_ext),
                                 ("Nm", "moment", RESIDUAL_MOMENT_SHARE * height * peak_ext)):
            cols = [j for j in residual if units.get(rmap.actuators[j]) == unit]
            if cols:
                out[f"residual_{key}_max_{unit}"] = float(np.abs(forces[solved][:, cols]).max())
                out[f"residual_{key}_limit_{unit}"] = float(limit)
        out["residuals_within_limits"] = bool(all(out[f"residual_{k}_max_{u}"] <= out[f"residual_{k}_limit_{u}"]
                                                  for k, u in (("force", "N"), ("moment", "Nm"))
                                                  if f"residual_{k}_max_{u}" in out))
    if reserve and solved.any():
        dofs, tau = ctx.loads.joint_moments(run.faced)
        shares = {}
        for j in reserve:
            c = rmap.actuator_coordinate[j]
            if c in dofs:
                peak = float(np.abs(tau[:, dofs.index(c)]).max())
                used = float(np.abs(forces[solved, j]).max())
                shares[rmap.actuators[j]] = used / peak if peak > 0 else (np.inf if used > 0 else 0.0)
        if shares:
            worst = max(shares, key=shares.get)
            out.update(reserve_share_max=float(shares[worst]), reserve_share_actuator=worst,
                       reserves_within_limit=bool(shares[worst] <= RESERVE_SHARE))
    return out


@metric("contact", columns={
    "contact_joint": "the joint whose reaction on its child is compared with the problem's measured contact force",
    "contact_samples": "measured samples compared (those within the row's certified frames)",
    "contact_rmse_BW": "RMSE of the predicted against the measured contact force (BW): each predicted component "
                       "resampled linearly to the measured times, then the resultant (or the component compared)",
    "contact_rmse_N": "the same RMSE in N",
    "contact_r": "Pearson's r between predicted and measured contact force",
    "contact_r2": "R² = 1 - SS_res/SS_tot of the prediction against the measurement (negative: worse than its mean)",
    "contact_peak_BW": "the predicted peak over the compared samples (BW)",
    "contact_peak_measured_BW": "the measured peak over the same samples (BW)",
    "contact_peak_error_BW": "predicted less measured peak (BW)",
    "contact_peak_dt_s": "time of the predicted peak less that of the measured one (s)",
    "contact_foot_off_s": "the measured side's foot-off (s), where the problem gives it (figures: stance | swing)",
    "contact_note": "why a problem's measured contact force could not be scored (e.g. its file is gone)"},
    report=("contact_rmse_BW", "contact_r2"))
def contact(ctx: Scoring) -> dict:
    """A row against the problem's measured joint contact force (problems.opensim.contact)."""
    from problems.opensim.contact import scores

    loads = ctx.loads
    measured = getattr(loads, "contact", None)
    if getattr(loads, "note", ""):
        return {"contact_note": loads.note}
    if measured is None or ctx.body_weight_N is None:
        return {}
    cols = [f"jr_{measured.joint}_{c}_N" for c in ("fx", "fy", "fz")]
    if not all(c in ctx.frames for c in cols):
        return {}
    force = np.where(ctx.solved[:, None], ctx.frames[cols].to_numpy(dtype=float), np.nan)
    t = np.asarray(ctx.run.faced.t_s, dtype=float)
    which, pred = measured.predicted(t, force)
    ctx.frames = pd.concat([ctx.frames, pd.DataFrame({
        "contact_measured_N": measured.at(t),
        "contact_pred_N": (np.linalg.norm(force, axis=1) if measured.quantity == "resultant"
                           else force[:, "xyz".index(measured.quantity[1])])}, index=ctx.frames.index)], axis=1)
    out = {"contact_joint": measured.joint, "contact_samples": int(which.size),
           "contact_foot_off_s": np.nan if measured.foot_off_s is None else float(measured.foot_off_s)}
    if which.size < 2:
        return out
    bw = ctx.body_weight_N
    got = scores(measured.force_N[which] / bw, pred / bw, measured.t_s[which])
    out.update({"contact_rmse_BW": got["rmse_BW"], "contact_rmse_N": got["rmse_BW"] * bw, "contact_r": got["r"],
                "contact_r2": got["r2"], "contact_peak_BW": got["peak_BW"],
                "contact_peak_measured_BW": got["peak_measured_BW"], "contact_peak_error_BW": got["peak_error_BW"],
                "contact_peak_dt_s": got["peak_dt_s"]})
    return out


@metric("against_desired", columns={
    "gap_desired_p2_pct": "gap of mean C_2 to the static optimum of the desired frames at the row's times (%)",
    "gap_desired_p2_worst_pct": "largest |gap| at one node to the desired frame's static optimum (%)",
    "gap_desired_p2_worst_t_s": "time of that node (s)",
    "nodes_off_desired": f"nodes more than {ARTEFACT_GAP_PCT:g} % off the desired frame's static optimum",
    "stress_desired_dev_max_Ncm2": "largest |sigma - sigma*| against the desired frames' static optimum (N/cm²)",
    "qd_error_max_rad_s": "largest |qd - qd_desired| (rad/s)",
    "qdd_error_max_rad_s2": "largest |qdd - qdd_desired| (rad/s²)",
    "interior_nodes_off_desired_share": "share of interior nodes (5 % cut at each end) off the desired optimum",
    "transcription_artefact": f"more than {ARTEFACT_NODE_SHARE:.0%} of interior nodes off the desired optimum "
                              f"while tracking closer than {ARTEFACT_TRACKING_DEG:g} deg: the transcription "
                              "shaped the answer"})
def against_desired(ctx: Scoring) -> dict:
    """Scores against the motion that was asked for (rows that carry the desired frames at their
    own times: trajectory and OpenSim rows)."""
    run, frames, solved = ctx.run, ctx.frames, ctx.solved
    if run.desired is None:
        return {}
    sigma_opt, _, _, conv = solve_dual(run.desired.A, run.desired.b, run.desired.ub, p=2.0, lb=run.desired.lb)
    opt = np.where(conv, criterion(sigma_opt, 2.0), np.nan)
    m = run.n_muscles
    dev = np.where((solved & conv)[:, None], np.abs(run.answer.sigma_Ncm2[:, :m] - sigma_opt[:, :m]), np.nan)
    cost = criterion(ctx.sigma, 2.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        gap = 100 * (cost - opt) / opt
    frames["opt_desired_p2"] = opt
    frames["gap_desired_p2_pct"] = gap
    ok = np.isfinite(gap)
    mean_gap = 100 * (cost[ok].mean() - opt[ok].mean()) / opt[ok].mean() if ok.any() else np.nan
    out = {"gap_desired_p2_pct": float(mean_gap),
           "gap_desired_p2_worst_pct": float(np.nanmax(np.abs(gap))) if ok.any() else np.nan,
           "gap_desired_p2_worst_t_s": float(run.faced.t_s[np.nanargmax(np.abs(gap))]) if ok.any() else np.nan,
           "nodes_off_desired": int(np.sum(ok & (np.abs(np.nan_to_num(gap)) > ARTEFACT_GAP_PCT))),
           "stress_desired_dev_max_Ncm2": ctx.worst_of(dev)}
    out["qd_error_max_rad_s"] = float(np.nanmax(np.abs(run.faced.qd_rad_s - run.desired.qd_rad_s)))
    out["qdd_error_max_rad_s2"] = float(np.nanmax(np.abs(run.faced.qdd_rad_s2 - run.desired.qdd_rad_s2)))
    n = run.n_frames
    edge = max(1, int(round(0.05 * n)))
    interior = np.zeros(n, dtype=bool)
    interior[edge:n - edge] = True
    off = interior & ok & (np.abs(np.nan_to_num(gap)) > ARTEFACT_GAP_PCT)
    share = off.sum() / max(1, (interior & ok).sum())
    err = run.error_deg
    tracks = err is not None and float(np.nanmax(np.abs(err))) < ARTEFACT_TRACKING_DEG
    out["interior_nodes_off_desired_share"] = float(share)
    out["transcription_artefact"] = bool(tracks and share > ARTEFACT_NODE_SHARE)
    return out


@metric("tendon_compliance", columns={
    "tendon_rigid_diff_peak_N": "with compliant tendons beside the same muscles' rigid-tendon answer (collocation."
                                "compare_rigid_tendons): the largest |tendon force compliant - rigid| over muscles and "
                                "points (N); per point tendon_force_<muscle>_N and rigid_tendon_force_<muscle>_N",
    "tendon_rigid_diff_of_peak": "the same over the rigid answer's peak muscle force",
    "tendon_rigid_diff_muscle": "the muscle where it is",
    "tendon_rigid_diff_t_s": "and when (s)"})
def tendon_compliance(ctx: Scoring) -> dict:
    """A compliant-tendon row against the rigid-tendon answer solved beside it, muscle by muscle."""
    extras = ctx.run.answer.extras
    compliant, rigid = extras.get("tendon_force_N"), extras.get("rigid_tendon_force_N")
    if compliant is None or rigid is None:
        return {}
    compliant, rigid = np.asarray(compliant, dtype=float), np.asarray(rigid, dtype=float)
    muscles = list(ctx.muscles[:compliant.shape[1]])
    columns = {}
    for j, mu in enumerate(muscles):
        columns[f"tendon_force_{mu}_N"] = compliant[:, j]
        columns[f"rigid_tendon_force_{mu}_N"] = rigid[:, j]
    ctx.frames = pd.concat([ctx.frames, pd.DataFrame(columns, index=ctx.frames.index)], axis=1)
    diff = np.abs(compliant - rigid)
    if not np.isfinite(diff).any():
        return {}
    f, j = np.unravel_index(int(np.nanargmax(diff)), diff.shape)
    peak = float(np.nanmax(np.abs(rigid))) or 1.0
    return {"tendon_rigid_diff_peak_N": float(diff[f, j]), "tendon_rigid_diff_of_peak": float(diff[f, j]) / peak,
            "tendon_rigid_diff_muscle": muscles[j], "tendon_rigid_diff_t_s": float(ctx.run.faced.t_s[f])}

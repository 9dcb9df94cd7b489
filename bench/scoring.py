"""One certificate and one scoring code for every case, on the frames it faced.

* **Certificate** (the one meaning of *solved*): a frame is solved when the stresses are
  finite, ``||A sigma - b||_inf <= residual_rel * max(1, ||b||_inf)`` and the bound violation
  is at most ``bound_Ncm2``, with the method's tolerances (``Method.tolerances``; the default
  1e-6, 1e-6 N/cm^2; pinv accepts stresses down to its ξ).  The method's own claim is kept
  in its own column (``method_status``) and counted (``frames_method_solved``).
* ``cost_p`` of eq. (1): ``C_p = (sum_j |sigma_j|^p)^(1/p)`` per frame (N/cm^2; every column,
  declared actuators included), averaged over the solved frames; ``gap_p_pct = 100 (mean C_p -
  mean C_p*) / mean C_p*`` against the exact optimum ``C_p*`` on the same frames of the problem
  in the Run (lb <= sigma <= ub; a method that relaxes a bound, as qp_nonneg, says so in its Run).
* active muscles: muscle stress above its lower bound by more than the threshold in the
  settings (default 1 % of 31.39 N/cm^2; the bound is 0 on the built-in problems, min_control
  times 31.39 on OpenSim models); declared actuators are reported in N m in their own columns.
* tracking error per DOF (deg): RMS and max over frames, where there is a trajectory.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pandas as pd

from solvers.base import TOLERANCES, Status, Tolerances, bound_violation, kkt_residual, residual_inf
from solvers.dual_newton import solve_dual
from solvers.method import Run

#: Below this (in the reserve's own unit, rad/s^2 or N m) a reserve counts as unused.
RESERVE_USED = 1e-6


def criterion(sigma: np.ndarray, p: float) -> np.ndarray:
    """Eq. (1) per frame, (F, m) -> (F,), N/cm^2 (negative stresses count by magnitude)."""
    return np.sum(np.abs(sigma) ** p, axis=1) ** (1.0 / p)


#: Cases that share frames share their optimum: keyed by the frames' content (a hash of A, b,
#: lb, ub) and p, so that runs that come back from worker processes as new arrays still hit.
_OPTIMA: dict[tuple[str, float], np.ndarray] = {}


def _content_key(*arrays: np.ndarray) -> str:
    h = hashlib.blake2b(digest_size=20)
    for a in arrays:
        a = np.ascontiguousarray(a, dtype=float)
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def exact_optimum(run: Run, p: float) -> np.ndarray:
    """The exact optimum's criterion on the run's frames (its lb, ub; NaN where not computable)."""
    key = (_content_key(run.A, run.b, run.lb, run.ub), float(p))
    hit = _OPTIMA.get(key)
    if hit is not None:
        return hit.copy()
    ok = np.isfinite(run.A).all(axis=(1, 2)) & np.isfinite(run.b).all(axis=1) & ~np.isnan(run.ub).any(axis=1)
    out = np.full(run.n_frames, np.nan)
    if ok.any():
        sigma, _, _, conv = solve_dual(run.A[ok], run.b[ok], run.ub[ok], p=p, lb=run.lb[ok])
        c = criterion(sigma, p)
        c[~conv] = np.nan
        out[ok] = c
    if len(_OPTIMA) > 64:
        _OPTIMA.clear()
    _OPTIMA[key] = out
    return out.copy()


def certify_run(run: Run, tol: Tolerances = TOLERANCES) -> dict[str, np.ndarray]:
    """Our certificate on every frame of a run: residual (F,), bound violation (F,), passed (F,)."""
    sigma = np.asarray(run.sigma_Ncm2, dtype=float)
    finite = (np.isfinite(sigma).all(axis=1) & np.isfinite(run.A).all(axis=(1, 2))
              & np.isfinite(run.b).all(axis=1))
    sig0 = np.where(finite[:, None], sigma, 0.0)
    resid = np.where(finite, residual_inf(np.nan_to_num(run.A), sig0, np.nan_to_num(run.b)), np.nan)
    viol = np.where(finite, bound_violation(sig0, run.lb, np.nan_to_num(run.ub, nan=np.inf)), np.nan)
    scale = np.maximum(1.0, np.max(np.abs(np.nan_to_num(run.b)), axis=1))
    with np.errstate(invalid="ignore"):
        passed = finite & (resid <= tol.residual_rel * scale) & (viol <= tol.bound_Ncm2)
    return {"residual": resid, "violation": viol, "passed": passed, "finite": finite}


def frame_status(method_status: list, passed: np.ndarray) -> list[str]:
    """Certified per-frame status: ``solved`` where the certificate passed; otherwise the
    method's own non-success status, or ``inaccurate`` where it claimed success (or an
    inaccurate answer) that the certificate rejects."""
    out = []
    for claim, ok in zip(method_status, passed):
        claim = Status(claim)
        if ok:
            out.append(Status.SOLVED.value)
        elif claim in (Status.SOLVED, Status.INACCURATE):
            out.append(Status.INACCURATE.value)
        else:
            out.append(claim.value)
    return out


def score(case, run: Run, threshold_Ncm2: float, dofs: tuple[str, ...], tol: Tolerances = TOLERANCES
          ) -> tuple[dict, pd.DataFrame]:
    """Summary row (dict) and per-frame table for one case."""
    cert = certify_run(run, tol)
    solved, finite = cert["passed"], cert["finite"]
    statuses = frame_status(run.method_status, solved)
    sigma = np.where(solved[:, None], run.sigma_Ncm2, np.nan)
    n_frames = run.n_frames
    frames = pd.DataFrame({"case_id": case.id, "problem": case.problem, "solver": case.solver,
                           "backend": case.backend, "mode": case.mode, "frame": np.arange(n_frames),
                           "t_s": run.t_s, "status": statuses,
                           "method_status": [Status(s).value for s in run.method_status]})
    for p in (2, 3):
        c = criterion(sigma, p)
        opt = exact_optimum(run, p)
        frames[f"cost_p{p}"] = c
        frames[f"opt_p{p}"] = opt
        with np.errstate(invalid="ignore", divide="ignore"):
            frames[f"gap_p{p}_pct"] = 100 * (c - opt) / opt
    sig0 = np.nan_to_num(sigma)
    frames["residual"] = np.where(solved, cert["residual"], np.nan)
    frames["residual_any"] = cert["residual"]  # also where the certificate failed
    frames["bound_violation_Ncm2"] = np.where(solved, cert["violation"], np.nan)
    if run.A_desired is not None:
        frames["residual_desired"] = np.where(finite, residual_inf(
            run.A_desired, np.nan_to_num(run.sigma_Ncm2), run.b_desired), np.nan)
    m = run.n_muscles
    above = sig0[:, :m] - np.nan_to_num(run.lb[:, :m])  # a muscle held at its minimum is not recruited
    frames["active"] = np.where(solved, np.sum(above > threshold_Ncm2, axis=1), np.nan)
    actuator_max = None
    units_present = ()
    if run.actuators:
        force = run.actuator_force
        for j, name in enumerate(run.actuators):
            frames[f"actuator_{name}_{run.units[j]}"] = np.where(solved, force[:, j], np.nan)
        units_present = tuple(u for u in ("Nm", "N") if u in run.units)
        for unit in units_present:  # torques and forces apart
            cols = [j for j, u in enumerate(run.units) if u == unit]
            frames[f"actuator_max_{unit}"] = np.where(
                solved, np.max(np.abs(np.nan_to_num(force[:, cols])), axis=1), np.nan)
        actuator_max = np.where(solved, np.max(np.abs(np.nan_to_num(force)), axis=1), np.nan)
    zeros = np.zeros(n_frames)
    eliminated = run.eliminated if run.eliminated is not None else zeros
    saturated = run.saturated if run.saturated is not None else zeros
    frames["eliminated"] = eliminated
    frames["saturated"] = saturated
    frames["iterations"] = run.iterations
    frames["time_s"] = run.time_frame_s
    reserve_max = None
    if run.reserves is not None:
        reserve_max = np.nanmax(np.abs(run.reserves), axis=1) if run.reserves.size else zeros
        frames[f"reserve_max_{run.reserve_unit}"] = reserve_max
    # Stationarity of the bounded p = 2 and p = 3 problems at this solution (0 at their optima).
    for p in (2, 3):
        kkt = np.full(n_frames, np.nan)
        if solved.any():
            s_ok = sig0[solved]
            kkt[solved] = kkt_residual(run.A[solved], s_ok, run.lb[solved], run.ub[solved],
                                       p * np.abs(s_ok) ** (p - 1))
        frames[f"kkt_p{p}"] = kkt
    act_max = np.max(np.nan_to_num(run.activation[:, :m], nan=0.0), axis=1)
    frames["activation_max"] = np.where(solved, act_max, np.nan)
    err = run.error_deg
    for j, d in enumerate(dofs):
        frames[f"err_{d}_deg"] = err[:, j] if err is not None else np.nan
        frames[f"q_{d}_rad"] = run.q_rad[:, j] if err is not None else np.nan
    # Each criterion's gap over the certified frames where its own exact optimum exists (a
    # p = 3 optimum that did not converge on a frame leaves the p = 2 gap alone).
    has_opt = {p: solved & np.isfinite(frames[f"opt_p{p}"]) for p in (2, 3)}

    def gap(p):
        used = has_opt[p]
        if not used.any():
            return np.nan
        c, o = frames[f"cost_p{p}"][used].mean(), frames[f"opt_p{p}"][used].mean()
        return 100 * (c - o) / o

    def worst(col):
        return float(np.nanmax(frames[col])) if frames[col].notna().any() else np.nan

    timed = bool(np.isfinite(run.time_frame_s).any())
    n_solved = int(solved.sum())
    infeasible = sum(s == Status.INFEASIBLE.value for s in statuses)
    status = ("ok" if n_solved == n_frames else
              "infeasible_frames" if infeasible else "partial" if n_solved else "failed")
    if status == "ok" and run.converged is False:  # every node certified, the whole solve not
        status = "unconverged"
    row = {
        "case_id": case.id, "problem": case.problem, "solver": case.solver, "backend": case.backend,
        "mode": case.mode, "status": status, "frames": n_frames, "frames_solved": n_solved,
        "frames_infeasible": infeasible,
        "frames_method_solved": int(sum(Status(s) is Status.SOLVED for s in run.method_status)),
        "frames_uncertified": int(sum(s == Status.INACCURATE.value for s in statuses)),
        "cost_p2": float(np.nanmean(frames["cost_p2"])) if n_solved else np.nan,
        "cost_p3": float(np.nanmean(frames["cost_p3"])) if n_solved else np.nan,
        "gap_p2_pct": gap(2), "gap_p3_pct": gap(3),
        "gap_p2_frames_over_1pct": int(np.sum(frames["gap_p2_pct"][has_opt[2]] > 1.0)),
        "frames_without_optimum_p3": int(np.sum(solved & ~np.isfinite(frames["opt_p3"]))),
        "residual_max": worst("residual"),
        "residual_uncertified_max": float(np.nanmax(np.where(solved, np.nan, cert["residual"])))
        if (finite & ~solved).any() else np.nan,
        "residual_desired_max": worst("residual_desired") if "residual_desired" in frames else np.nan,
        "residual_tolerance_rel": tol.residual_rel, "bound_tolerance_Ncm2": tol.bound_Ncm2,
        "kkt_p2_max": worst("kkt_p2"), "kkt_p3_max": worst("kkt_p3"),
        "bound_violation_max_Ncm2": worst("bound_violation_Ncm2"),
        "rms_error_deg_max": np.nan, "max_error_deg": np.nan,
        "active_mean": float(np.nanmean(frames["active"])) if n_solved else np.nan,
        "active_max": worst("active"),
        "eliminated_mean": float(np.mean(eliminated)), "saturated_mean": float(np.mean(saturated)),
        "activation_over_1_frames": int(np.sum(frames["activation_max"] > 1.0 + 1e-9)),
        "time_setup_s": run.time_setup_s, "time_solve_s": run.time_solve_s,
        "time_frame_median_s": float(np.nanmedian(run.time_frame_s)) if timed else np.nan,
        "time_frame_p90_s": float(np.nanpercentile(run.time_frame_s, 90)) if timed else np.nan,
        "iterations_mean": float(np.mean(run.iterations)),
        "message": run.message,
        **run.extras,
    }
    if actuator_max is not None:
        row["actuators"] = len(run.actuators)
        for unit in units_present:
            row[f"actuator_max_{unit}"] = worst(f"actuator_max_{unit}")
        row["frames_using_actuators"] = int(np.sum(actuator_max > RESERVE_USED))
    row.update(_against_desired(run, frames, solved))
    if reserve_max is not None:
        row[f"reserve_max_{run.reserve_unit}"] = float(np.nanmax(reserve_max)) if reserve_max.size else 0.0
        row["frames_needing_reserves"] = int(np.sum(reserve_max > RESERVE_USED))
    for d in dofs:
        row[f"rms_error_{d}_deg"] = np.nan
        row[f"max_error_{d}_deg"] = np.nan
    if err is not None:
        row["rms_error_deg_max"] = float(np.nanmax(np.sqrt(np.nanmean(err**2, axis=0))))
        row["max_error_deg"] = float(np.nanmax(np.abs(err)))
        for j, d in enumerate(dofs):
            row[f"rms_error_{d}_deg"] = float(np.sqrt(np.nanmean(err[:, j] ** 2)))
            row[f"max_error_{d}_deg"] = float(np.nanmax(np.abs(err[:, j])))
    check_row(row, dofs)
    return row, frames


#: A trajectory row is flagged when more than this share of its interior nodes ...
ARTEFACT_NODE_SHARE = 0.01
#: ... are more than this far (%) above or below the desired frames' static optimum ...
ARTEFACT_GAP_PCT = 1.0
#: ... while it tracks the desired motion closer than this (deg): the transcription shaped the answer.
ARTEFACT_TRACKING_DEG = 0.01


def _against_desired(run: Run, frames: pd.DataFrame, solved: np.ndarray) -> dict:
    """Scores against the motion that was asked for (rows that carry the desired frames at
    their own times: trajectory and OpenSim rows): per node the static optimum of the desired
    frame and the gap to it; the row's mean and worst gap, the largest rate errors, and the
    transcription-artefact flag."""
    if run.ub_desired is None or run.A_desired is None:
        return {}
    sigma_opt, _, _, conv = solve_dual(run.A_desired, run.b_desired, run.ub_desired, p=2.0, lb=run.lb_desired)
    opt = np.where(conv, criterion(sigma_opt, 2.0), np.nan)
    m = run.n_muscles
    dev = np.where((solved & conv)[:, None], np.abs(run.sigma_Ncm2[:, :m] - sigma_opt[:, :m]), np.nan)
    cost = criterion(np.where(solved[:, None], run.sigma_Ncm2, np.nan), 2.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        gap = 100 * (cost - opt) / opt
    frames["opt_desired_p2"] = opt
    frames["gap_desired_p2_pct"] = gap
    ok = np.isfinite(gap)
    mean_gap = 100 * (cost[ok].mean() - opt[ok].mean()) / opt[ok].mean() if ok.any() else np.nan
    out = {"gap_desired_p2_pct": float(mean_gap),
           "gap_desired_p2_worst_pct": float(np.nanmax(np.abs(gap))) if ok.any() else np.nan,
           "gap_desired_p2_worst_t_s": float(run.t_s[np.nanargmax(np.abs(gap))]) if ok.any() else np.nan,
           "nodes_off_desired": int(np.sum(ok & (np.abs(np.nan_to_num(gap)) > ARTEFACT_GAP_PCT))),
           "stress_desired_dev_max_Ncm2": float(np.nanmax(dev)) if np.isfinite(dev).any() else np.nan}
    if run.qd_desired_rad_s is not None:
        out["qd_error_max_rad_s"] = float(np.nanmax(np.abs(run.qd_rad_s - run.qd_desired_rad_s)))
        out["qdd_error_max_rad_s2"] = float(np.nanmax(np.abs(run.qdd_rad_s2 - run.qdd_desired_rad_s2)))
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


class UndeclaredColumnError(KeyError):
    """A summary row (or a method's ``Run.extras``) holds a column that :func:`summary_columns`
    does not declare: every column is declared there once, so that its name has one meaning."""

    def __str__(self) -> str:
        return str(self.args[0])


#: Columns the harness adds to a scored row (not metrics): timing and provenance.
HARNESS_COLUMNS = ("settings_fingerprint", "wall_s", "timing", "worker")


def check_row(row: dict, dofs) -> None:
    """Raise :class:`UndeclaredColumnError` naming any column of a scored row that is not declared."""
    declared = set(summary_columns(dofs)) | set(HARNESS_COLUMNS)
    unknown = sorted(k for k in row if k not in declared)
    if unknown:
        raise UndeclaredColumnError(f"summary column(s) {', '.join(unknown)} not declared in "
                                    "bench.scoring.summary_columns (declare each once, with its unit)")


def summary_columns(dofs) -> list[str]:
    """Every column of summary.csv, in its order: the one declaration of each (units in the
    names); a scored row with any other column raises (:func:`check_row`)."""
    base = ["case_id", "problem", "solver", "backend", "mode", "status", "frames", "frames_solved",
            "frames_infeasible", "frames_method_solved", "frames_uncertified", "cost_p2", "cost_p3",
            "gap_p2_pct", "gap_p3_pct", "gap_p2_frames_over_1pct", "frames_without_optimum_p3", "residual_max",
            "residual_uncertified_max",
            "residual_desired_max", "residual_tolerance_rel", "bound_tolerance_Ncm2", "kkt_p2_max", "kkt_p3_max",
            "bound_violation_max_Ncm2", "rms_error_deg_max", "max_error_deg", "active_mean", "active_max",
            "eliminated_mean", "saturated_mean", "activation_over_1_frames", "time_setup_s", "time_solve_s",
            "time_frame_median_s", "time_frame_p90_s", "iterations_mean"]
    per_dof = [f"{k}_error_{d}_deg" for d in dofs for k in ("rms", "max")]
    extra = ["replay_drift_deg_max", "replay_time_to_1deg_s", "constraint_violation_max", "ipopt_status",
             "mesh_intervals", "compile_s", "derivatives", "reserve_max_Nm", "reserve_max_rad_s2",
             "frames_needing_reserves", "actuators", "actuator_max_Nm", "actuator_max_N", "frames_using_actuators",
             "gap_desired_p2_pct", "gap_desired_p2_worst_pct", "gap_desired_p2_worst_t_s", "nodes_off_desired",
             "stress_desired_dev_max_Ncm2", "qd_error_max_rad_s",
             "qdd_error_max_rad_s2",
             "interior_nodes_off_desired_share", "transcription_artefact"]
    return base + per_dof + extra + ["settings_fingerprint", "wall_s", "message"]


def stresses_wide(run: Run, muscles: tuple[str, ...]) -> dict[str, np.ndarray]:
    """Per-frame stress and activation columns, one per muscle (for the results store;
    declared actuators have their own columns in the frames table)."""
    out = {}
    for j, mu in enumerate(muscles):
        out[f"stress_{mu}_Ncm2"] = run.sigma_Ncm2[:, j]
        out[f"activation_{mu}"] = run.activation[:, j]
    return out

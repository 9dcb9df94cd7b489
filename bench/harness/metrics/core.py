"""The metrics of every row, in the summary's column order: status, the criteria and the headline gap, the
certificate, KKT, tracking error, recruitment, the work done."""

from __future__ import annotations

import numpy as np

from bench.harness.metrics.registry import CRITERIA, Scoring, actuator_sigma_max_Ncm2, criterion, metric
from solvers.base import Status, kkt_residual, residual_inf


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




def activation_scale(run) -> np.ndarray | None:
    """Per variable, the stress that is activation (or control) 1: a muscle's deliverable stress in
    the frames it faced (its ub there), an actuator's sigma_max (its variable is control x sigma_max);
    None where a muscle has no finite positive ub (that criterion is not defined there)."""
    m = run.n_muscles
    u = np.asarray(run.faced.ub, dtype=float).copy()
    if not (np.isfinite(u[:, :m]).all() and (u[:, :m] > 0).all()):
        return None
    u[:, m:] = actuator_sigma_max_Ncm2()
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

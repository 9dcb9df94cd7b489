"""The metrics of what a row's forces mean physically, after the core ones: reserves and actuators, EMG
agreement, joint loads, residual thresholds, the implant's contact force, the desired motion, tendon compliance."""

from __future__ import annotations

import numpy as np
import pandas as pd

from bench.harness.metrics.registry import (
    ARTEFACT_GAP_PCT,
    ARTEFACT_NODE_SHARE,
    ARTEFACT_TRACKING_DEG,
    RESERVE_USED,
    Scoring,
    actuator_sigma_max_Ncm2,
    criterion,
    metric,
)
from problems.opensim.contact import GRAVITY_M_S2
from solvers.kernels.dual_newton import solve_dual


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
    sigma_max = sigma_max_Ncm2 or actuator_sigma_max_Ncm2()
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
                                                / (rmap.sigma_max_Ncm2 or actuator_sigma_max_Ncm2()))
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

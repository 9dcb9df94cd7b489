"""The ``knee_contact`` study's reading: which criterion predicts the in-vivo knee contact force best?"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from bench.studies.readings.common import criterion_label, fmt

#: Reference results on a contact-force file, for the reading to compare with (not computed here): the file's
#: name -> (what, RMSE BW, r, R²).  The data's curators' numbers in ../shared/opensim-models/SOURCES.md (gc5).
PUBLISHED = {"PS_ngait_og_ss1_eTibia.csv": [
    ("the paper's OpenSim 3.3 SO + JointReaction outputs (Modenese et al. 2021)", 0.311, 0.920, 0.837),
    ("OpenSim 4.6 SO + JointReaction on a consistent copy", 0.360, 0.912, 0.781)]}


def knee_rows(summary: pd.DataFrame) -> pd.DataFrame:
    """The rows with a contact-force score, each named by its criterion, in the spec's order."""
    ran = summary[summary["status"].isin(["ok", "partial", "unconverged"])].copy()
    if "contact_rmse_BW" not in ran:
        return ran.iloc[:0]
    ran = ran[ran["contact_rmse_BW"].notna()]
    ran["criterion"] = [criterion_label(r) for _, r in ran.iterrows()]
    return ran


def knee_trials(rows: pd.DataFrame, files: dict) -> pd.DataFrame:
    """The knee rows with their trial (``_trial``: the measured contact force's file, one per trial) and their
    variant of the problem (``_physiology`` on/off, ``_floor``: the muscles' min_control as set, "" for the
    model's own; ``_variant`` both in words), from each problem's entry in the run's problem files."""
    def entry(p):
        return files.get(p) or {}

    def floor(p):
        v = entry(p).get("min_control")
        return "" if v is None else f"{float(v):g}"

    return rows.assign(
        _trial=[str((entry(p).get("contact") or {}).get("file", p)) for p in rows["problem"]],
        _physiology=["on" if entry(p).get("physiology") else "off" for p in rows["problem"]],
        _floor=[floor(p) for p in rows["problem"]],
        _variant=[f"physiology {'on' if entry(p).get('physiology') else 'off'}"
                  + (f", min_control {floor(p)}" if floor(p) else "") for p in rows["problem"]])


def read_knee(out: Path, summary: pd.DataFrame) -> list[str]:
    """The knee_contact study's reading: every number computed from its results (the published ones named)."""
    from bench.harness.output import read_manifest

    lines = ["# Which criterion predicts the in-vivo knee force? (`knee_contact`)", "",
             "Grand Challenge patient 5 (instrumented left knee), one gait cycle (heel strike to heel strike), "
             "against the implant's measured force. The predicted force is the walker knee's reaction on the tibia"
             " (OpenSim JointReaction's 'on child, in child'), from each row's own muscle and actuator forces at "
             "its own states; each component resampled linearly to the implant's samples, then the resultant, in "
             "body weights (the problems' body mass), as the paper scores it. The implant's medial and lateral "
             "forces are not components of that reaction (that needs a contact model): only the resultant is "
             "compared. Rows: every exponent p of Σσ^p solved exactly, SO's own criterion solved exactly "
             "(`so_criterion`), OpenSim SO and MocoInverse; each problem a variant of the trial (physiology on, "
             "off, and on with a 0 activation floor).", ""]
    rows = knee_rows(summary)
    if rows.empty:
        return lines + ["No case with a contact force ran (the gc5 data is absent here, or OpenSim is).", ""]
    files = read_manifest(out).get("settings", {}).get("problem_files", {})
    for problem, g_all in rows.groupby("problem", sort=False):
        g = g_all[g_all["solver"] != "qp_joint_load"]  # the anchors; the knee-load term has its own table
        fewer = g[g["contact_samples"] < g["contact_samples"].max()]
        lines += [f"## {problem}", "", "| criterion | certified frames | knee RMSE (BW) | r | R² | peak error (BW) "
                  "| peak time error (s) | largest knee force (BW) | EMG r |", "|---|---|---|---|---|---|---|---|---|"]
        for _, r in g.iterrows():
            emg = r["emg_r_mean"] if "emg_r_mean" in r else np.nan
            lines.append(f"| {r['criterion']} | {int(r['frames_solved'])}/{int(r['frames'])} | "
                         f"{fmt(r['contact_rmse_BW'])} | {fmt(r['contact_r'])} | {fmt(r['contact_r2'])} | "
                         f"{fmt(r['contact_peak_error_BW'])} | {fmt(r['contact_peak_dt_s'])} | "
                         f"{fmt(r['contact_peak_BW'])} | {fmt(emg)} |")
        if len(fewer):
            lines += ["", "Scored on fewer implant samples (uncertified frames leave gaps that are not interpolated "
                          "across): " + ", ".join(f"{r['criterion']} ({int(r['contact_samples'])} of "
                                                  f"{int(g['contact_samples'].max())})" for _, r in fewer.iterrows())
                      + "."]
        best = g.loc[g["contact_rmse_BW"].idxmin()]
        best_r2 = g.loc[g["contact_r2"].idxmax()]
        lines += ["", f"Best by RMSE: **{best['criterion']}** ({fmt(best['contact_rmse_BW'])} BW, R² "
                      f"{fmt(best['contact_r2'])}); by R²: **{best_r2['criterion']}** "
                      f"({fmt(best_r2['contact_r2'])}).", ""]
        contact = (files.get(problem) or {}).get("contact") or {}
        for what, rmse, r_pub, r2 in PUBLISHED.get(Path(contact.get("file", "")).name, []):
            lines.append(f"- {what} (reference values from SOURCES.md, not run here): RMSE {rmse:g} BW, r {r_pub:g}, "
                         f"R² {r2:g}; the best "
                         f"row here is {fmt(abs(best['contact_rmse_BW'] - rmse), 2)} BW "
                         f"{'above' if best['contact_rmse_BW'] > rmse else 'below'} it.")
        so = g[g["solver"] == "opensim_so"]
        exact = g[g["solver"] == "so_criterion"]
        if len(so) and len(exact):
            lines.append("- OpenSim SO and SO's criterion solved exactly: knee RMSE "
                         f"{fmt(so['contact_rmse_BW'].iloc[0])} and {fmt(exact['contact_rmse_BW'].iloc[0])} BW.")
        heard = g[g["emg_r_mean"].notna()] if "emg_r_mean" in g else g.iloc[:0]
        if len(heard) >= 3:
            rank = heard[["contact_rmse_BW", "emg_r_mean"]].rank()
            rho = float(np.corrcoef(rank["contact_rmse_BW"], -rank["emg_r_mean"])[0, 1])
            verdict = ("alike" if rho >= 0.5 else "in opposite orders" if rho <= -0.5 else "neither alike nor "
                       "opposite")
            lines.append(f"- Knee force and EMG rank these {len(heard)} criteria {verdict}: Spearman's ρ "
                         f"{fmt(rho)} between the order by knee RMSE (lowest first) and by EMG r (highest first).")
        else:
            lines.append("- No EMG scored on this problem: knee force and EMG cannot be ranked against each other "
                         "here (the trial's EMG is in its c3d file, which the suite does not yet read).")
        lines.append("")
        figure = _knee_figure(out, summary, g, problem)
        if figure:
            lines += [f"![{problem}]({figure})", ""]
        lines += _joint_load_term(g_all)
    trials = knee_trials(rows, files)
    for (trial_file, _), g in trials[trials["solver"] == "so_criterion"].groupby(["_trial", "_physiology"],
                                                                                  sort=False):
        trial = Path(trial_file).name
        on, zero = g[g["_floor"] != "0"], g[g["_floor"] == "0"]
        if len(on) and len(zero) and g["_physiology"].iloc[0] == "on":
            lines += [f"The model's own activation floor ({trial}): SO's criterion solved exactly gives knee RMSE "
                      f"{fmt(on['contact_rmse_BW'].iloc[0])} BW with it and {fmt(zero['contact_rmse_BW'].iloc[0])} "
                      f"BW without (peak {fmt(on['contact_peak_BW'].iloc[0])} against "
                      f"{fmt(zero['contact_peak_BW'].iloc[0])} BW).", ""]
    if trials["_trial"].nunique() > 1:
        lines += [f"## Over the {trials['_trial'].nunique()} trials (mean ± SD)", "",
                  "Per variant of the problems (muscle physiology, activation floor) and criterion, over the trials "
                  "that ran it (n); the SD is the sample SD (n − 1).", "",
                  "| variant | criterion | n | RMSE (BW) | R² |", "|---|---|---|---|---|"]
        for (variant, crit), g in trials.groupby(["_variant", "criterion"], sort=False):
            rmse, r2 = g["contact_rmse_BW"].astype(float), g["contact_r2"].astype(float)
            sd = len(g) > 1  # one trial of this variant: no SD
            lines.append(f"| {variant} | {crit} | {g['_trial'].nunique()} | {fmt(rmse.mean())}"
                         + (f" ± {fmt(rmse.std())}" if sd else "") + f" | {fmt(r2.mean())}"
                         + (f" ± {fmt(r2.std())}" if sd else "") + " |")
        lines.append("")
    else:
        lines += ["One trial: no mean ± SD over trials (add trials to the problem file: one [[problem]] each).", ""]
    skipped = summary[summary["status"] == "skipped"].drop_duplicates(["solver", "backend"])
    if len(skipped):
        lines += ["Not run: " + "; ".join(f"{r['problem']} {r['solver']}[{r['backend']}]: {r['message']}"
                                          for _, r in skipped.iterrows()), ""]
    return lines


def _joint_load_term(g: pd.DataFrame) -> list[str]:
    """The w sweep of qp_joint_load on a problem: how much knee load the muscles shed, at what cost in stress."""
    import json

    rows = g[g["solver"] == "qp_joint_load"].copy()
    if rows.empty:
        return []
    rows["w"] = rows["param_joint_load.weight"].astype(float).fillna(0.0) if "param_joint_load.weight" in rows \
        else 0.0
    rows = rows.sort_values("w")
    base = rows.iloc[0]
    joint = base["joint_load_joint"]
    lines = [f"### The knee-load term (`qp_joint_load`, {joint})", "",
             "min Σσ² + w |F/BW|², F the knee's reaction force on the tibia as an affine map of the forces (the "
             "same map the scores use), certified like every row; w = 0 is the exact p = 2 optimum.", "",
             "| w | mean knee force (BW) | peak knee force (BW) | knee RMSE (BW) | R² | muscles' C₂ above the p = 2 "
             "optimum's (%) | EMG r | KKT |", "|---|---|---|---|---|---|---|---|"]
    for _, r in rows.iterrows():
        knee = json.loads(r["joint_loads"]).get(joint, {}) if isinstance(r.get("joint_loads"), str) else {}
        emg = r["emg_r_mean"] if "emg_r_mean" in r else np.nan
        lines.append(f"| {r['w']:g} | {fmt(knee.get('mean_BW'))} | {fmt(knee.get('peak_BW'))} | "
                     f"{fmt(r['contact_rmse_BW'])} | {fmt(r['contact_r2'])} | "
                     f"{fmt(r.get('gap_p2_muscles_only_pct'))} | {fmt(emg)} | "
                     f"{fmt(r.get('kkt_joint_load_max'), 2)} |")
    best = rows.loc[rows["contact_rmse_BW"].idxmin()]
    lines += ["", f"The knee RMSE is least at w = {best['w']:g} ({fmt(best['contact_rmse_BW'])} BW; w = 0: "
                  f"{fmt(base['contact_rmse_BW'])} BW). That w is chosen on the same implant data it is scored on: "
                  "a fit, not a prediction.", ""]
    return lines


def _knee_figure(out: Path, summary: pd.DataFrame, rows: pd.DataFrame, problem: str) -> str | None:
    """The problem's measured contact force and every criterion's prediction (bench.plots.contact_force)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bench.harness.store import Store
    from bench.plots import DOUBLE_COLUMN_IN, PAPER_STYLE, contact_force

    store = Store(out)
    frames = pd.concat([store.case_frames(cid)[["case_id", "t_s", "contact_pred_N", "contact_measured_N"]]
                        for cid in rows["case_id"]], ignore_index=True)
    with plt.rc_context(PAPER_STYLE):
        fig, ax = plt.subplots(figsize=(DOUBLE_COLUMN_IN, 3.0))
        if not contact_force(ax, frames, rows, label=lambda r: r["criterion"]):
            plt.close(fig)
            return None
        ax.set_title(f"{problem}: knee contact force, each criterion against the implant")
        fig.tight_layout(pad=0.3)
        name = f"knee_{problem}.png"
        fig.savefig(out / name, dpi=130, bbox_inches="tight")
        plt.close(fig)
    return name

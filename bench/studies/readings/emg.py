"""The ``emg_criterion`` study's reading: which criterion agrees best with measured EMG (walk3d)?"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from bench.studies.readings.common import criterion_label, fmt
from problems.opensim.contact import CONTACT_N  # contact: vertical ground force above it (N), as the foot-off


def gait_events(loads_data: Path) -> dict[str, list[float]]:
    """Heel strikes and toe-offs of each foot from an ExternalLoads data file (``ground_force_<side>_vy``
    above :data:`CONTACT_N`): ``{"heel_strike_r": [...], "toe_off_r": [...], ...}``, times in s."""
    from problems.opensim.io import read_storage

    _, labels, t, data = read_storage(Path(loads_data))
    out: dict[str, list[float]] = {}
    for side in ("r", "l"):
        name = f"ground_force_{side}_vy"
        if name not in labels:
            continue
        contact = data[:, labels.index(name)] > CONTACT_N
        change = np.flatnonzero(np.diff(contact.astype(int)))
        out[f"heel_strike_{side}"] = [float(t[i + 1]) for i in change if contact[i + 1]]
        out[f"toe_off_{side}"] = [float(t[i + 1]) for i in change if not contact[i + 1]]
    return out


def emg_rows(summary: pd.DataFrame) -> pd.DataFrame:
    """Per problem and criterion, the row the reading uses: for each p the backend with more certified
    frames (the first listed on a tie); the other methods' rows that ran."""
    ran = summary[summary["status"].isin(["ok", "partial"]) & summary["emg_channels"].notna()].copy()
    ran["criterion"] = [criterion_label(r) for _, r in ran.iterrows()]
    ran["_rank"] = -ran["frames_solved"].fillna(-1)
    ran["_p"] = [float(r["param_criterion.p"]) if r["solver"] == "nlp_p" else np.inf for _, r in ran.iterrows()]
    ran = ran.sort_values(["_p", "criterion", "_rank"], kind="stable")  # by p, the other methods last
    ran = ran.groupby(["problem", "criterion"], sort=False).head(1)
    order = list(dict.fromkeys(summary["problem"]))
    ran = ran.assign(_problem=[order.index(p) for p in ran["problem"]]).sort_values(["_problem", "_p"], kind="stable")
    return ran.drop(columns=["_rank", "_p", "_problem"])


def read_emg(out: Path, summary: pd.DataFrame) -> list[str]:
    """The emg_criterion study's reading: every number computed from its results."""
    from bench.harness.output import read_manifest
    from bench.harness.run import emg_table

    lines = ["# Which criterion do the muscles follow? (`emg_criterion`)", "",
             "walk3d (OpenSim Moco's 3-D walking example) over 0.48-1.61 s, frames at 100 Hz, against the trial's "
             "EMG of 10 right-leg muscle groups. EMG is normalised per channel, so r and on/off compare shape and "
             "timing, not magnitude; a channel's prediction is the mean activation of its muscles (sigma/ub). "
             "r_best is the best Pearson r with EMG leading by 0-150 ms, at the lag shown. For each p the "
             "backend with more certified frames is used. OpenSim SO minimises the sum of squared activations: "
             "with physiology off that is p = 2 in stresses (sigma = a sigma_max); with physiology on it weighs each "
             "muscle by its deliverable stress, another criterion than p = 2 on the same bounds.", ""]
    rows = emg_rows(summary)
    if rows.empty:
        return lines + ["No case with EMG ran (the walk3d example data is absent here).", ""]
    for problem, g in rows.groupby("problem", sort=False):
        lines += [f"## {problem}", "",
                  "| criterion | backend | certified frames | r (mean) | r_best (mean) | lag (ms, mean) | on/off | "
                  "silent channels |", "|---|---|---|---|---|---|---|---|"]
        for _, r in g.iterrows():
            lines.append(f"| {r['criterion']} | {r['backend']} | {int(r['frames_solved'])} | {fmt(r['emg_r_mean'])} "
                         f"| {fmt(r['emg_r_best_mean'])} | {fmt(r['emg_lag_ms_mean'])} | "
                         f"{fmt(r['emg_onoff_mean'])} | {int(r['emg_silent_channels'])} |")
        best = g.loc[g["emg_r_best_mean"].idxmax()]
        onoff = g.loc[g["emg_onoff_mean"].idxmax()]
        lines += ["", f"Best overall by r_best: **{best['criterion']}** ({fmt(best['emg_r_best_mean'])} at "
                      f"{fmt(best['emg_lag_ms_mean'])} ms); by on/off agreement: **{onoff['criterion']}** "
                      f"({fmt(onoff['emg_onoff_mean'])}).", ""]
        channels = emg_table(g)
        lines += ["| channel | muscles | best criterion (r_best) | its r_best | its lag (ms) | silent under |",
                  "|---|---|---|---|---|---|"]
        missed = []
        for channel, c in channels.groupby("channel", sort=False):
            heard = c[~c["silent"].astype(bool) & c["r_best"].notna()]
            silent = [criterion_label(summary[summary["case_id"] == cid].iloc[0]) for cid in c[c["silent"].astype(bool)]
                      ["case_id"]]
            if heard.empty:
                lines.append(f"| {channel} | {c['muscles'].iloc[0]} | - | - | - | {', '.join(silent) or '-'} |")
                missed.append(channel)
                continue
            top = heard.loc[heard["r_best"].idxmax()]
            crit = criterion_label(summary[summary["case_id"] == top["case_id"]].iloc[0])
            lines.append(f"| {channel} | {c['muscles'].iloc[0]} | {crit} | {fmt(top['r_best'])} | "
                         f"{fmt(top['lag_ms'])} | {', '.join(silent) or '-'} |")
            if top["r_best"] < 0.5:
                missed.append(channel)
        lines += ["", "Channels no criterion gets right (silent under every criterion, or best r_best below 0.5): "
                      + (", ".join(missed) if missed else "none") + ".", ""]
        figure = _emg_figure(out, summary, g, problem)
        if figure:
            lines += [f"![{problem}]({figure})", ""]
    files = read_manifest(out).get("settings", {}).get("problem_files", {})
    for problem in dict.fromkeys(rows["problem"]):
        loads = files.get(problem, {}).get("external_loads_data")
        if loads and Path(loads).is_file():
            events = gait_events(Path(loads))
            lines.append(f"Gait events of {problem} (ground reactions, vertical force above {CONTACT_N:g} N): "
                         + "; ".join(f"{k.replace('_', ' ')} {', '.join(f'{t:.3g} s' for t in v)}"
                                     for k, v in events.items() if v) + ".")
    lines.append("")
    from problems.protocol import CAPABILITIES, PHYSIOLOGY_OFF, PHYSIOLOGY_ON

    # (a backend for the physiology the problem does not have: the other backend's row is the method's; "backend
    # runs on it" said so in runs made before the one skip rule)
    other_physiology = summary["message"].fillna("").map(
        lambda text: "backend runs on it" in text or any(CAPABILITIES[c] in text for c in (PHYSIOLOGY_ON,
                                                                                           PHYSIOLOGY_OFF)))
    skipped = summary[(summary["status"] == "skipped") & ~other_physiology]
    skipped = skipped.drop_duplicates(["solver", "backend"])
    if len(skipped):
        lines += ["Not run: " + "; ".join(f"{r['solver']}[{r['backend']}]: {r['message']}"
                                          for _, r in skipped.iterrows()), ""]
    return lines


def _emg_figure(out: Path, summary: pd.DataFrame, rows: pd.DataFrame, problem: str) -> str | None:
    """One panel per channel over the window: EMG and every criterion's prediction, gait events
    (from the problem's ground reactions) marked; returns the file name."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bench.harness.output import read_manifest
    from bench.harness.store import Store
    from bench.plots import DOUBLE_COLUMN_IN, PAPER_STYLE

    store = Store(out)
    tables = {r["criterion"]: store.case_frames(r["case_id"]) for _, r in rows.iterrows()}
    channels = [c[len("emg_pred_"):] for c in next(iter(tables.values())).columns if c.startswith("emg_pred_")]
    if not channels:
        return None
    files = read_manifest(out).get("settings", {}).get("problem_files", {})
    loads = files.get(problem, {}).get("external_loads_data")
    events = gait_events(Path(loads)) if loads and Path(loads).is_file() else {}
    cols = 2
    nrows = (len(channels) + cols - 1) // cols
    colours = plt.get_cmap("viridis")(np.linspace(0, 0.9, len(tables)))
    with plt.rc_context(PAPER_STYLE):
        fig, axes = plt.subplots(nrows, cols, figsize=(DOUBLE_COLUMN_IN, 1.3 * nrows), sharex=True, squeeze=False)
        for k, channel in enumerate(channels):
            ax = axes[k // cols][k % cols]
            first = next(iter(tables.values()))
            ax.plot(first["t_s"], first[f"emg_{channel}"], color="black", lw=1.4, label="EMG")
            for colour, (crit, f) in zip(colours, tables.items()):
                other = not crit.startswith("p = ")  # SO and the like: dashed
                ax.plot(f["t_s"], f[f"emg_pred_{channel}"], color="tab:orange" if other else colour,
                        ls="--" if other else "-", lw=0.8, label=crit)
            lo, hi = float(first["t_s"].min()), float(first["t_s"].max())
            for name, times in events.items():
                for t in times:
                    if lo <= t <= hi:
                        ax.axvline(t, color="tab:red" if name.startswith("heel") else "tab:blue",
                                   ls="-" if name.endswith("_r") else ":", lw=0.6)
            ax.set_title(channel.replace("_", " "))
            ax.set_ylim(0, 1.05)
            ax.grid(True, lw=0.3, alpha=0.5)
        for k in range(len(channels), nrows * cols):
            axes[k // cols][k % cols].axis("off")
        for ax in axes[-1]:
            ax.set_xlabel("t (s)")
        axes[0][0].set_ylabel("EMG / activation")
        handles, labels = axes[0][0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 8), fontsize=6, frameon=False)
        fig.suptitle(f"{problem}: EMG and predicted activation (red: heel strike, blue: toe-off; solid right, "
                     "dotted left)", fontsize=8)
        fig.tight_layout(rect=(0, 0.05, 1, 0.97))
    name = f"emg_{problem}.png"
    fig.savefig(out / name, dpi=130)
    plt.close(fig)
    return name

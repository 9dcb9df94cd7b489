"""The ``pinv_departure`` study's reading: where the note's method departs from the exact optimum."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from bench.studies.readings.common import active_sets, fmt


def read_departure(out: Path, summary: pd.DataFrame, threshold: float) -> list[str]:
    from bench.harness.store import Store

    params = [c for c in summary.columns if c.startswith("param_problem.")]
    pinv = summary[summary["solver"] == "pinv"]
    exact = summary[(summary["solver"] == "qp_bounded") & (summary["backend"] == "dual_newton")]

    def point(row):
        return tuple((c, row[c]) for c in params if pd.notna(row[c]))

    exact_by = {point(r): r for _, r in exact.iterrows()}

    def short(col: str) -> str:
        return col.removeprefix("param_problem.")

    lines = ["# Where the note's method departs from the exact optimum (`pinv_departure`)", "",
             "One factor at a time around the salute; pinv[numba] against the exact bounded QP on the same frames.", "",
             "| parameter | value | pinv status | gap p=2 mean (%) | worst frame (%) | frames > 1 % | "
             "active-set disagreement with the QP (muscles per frame) |", "|---|---|---|---|---|---|---|"]
    worst = (None, -np.inf, None)
    for _, r in pinv.iterrows():
        key = point(r)
        name, value = key[0] if key else ("(none)", "")
        frames = Store(out).case_frames(r["case_id"])
        gap = frames["gap_p2_pct"].to_numpy()
        worst_frame = float(np.nanmax(gap)) if np.isfinite(gap).any() else np.nan
        disagreement = np.nan
        if key in exact_by:
            a, _, a_ok = active_sets(out, r["case_id"], threshold)
            b, names, b_ok = active_sets(out, exact_by[key]["case_id"], threshold)
            both = a_ok & b_ok
            disagreement = float((a != b)[both].sum(axis=1).mean()) if both.any() else np.nan
            gap = np.where(both, gap, np.nan)
            worst_frame = float(np.nanmax(gap)) if np.isfinite(gap).any() else np.nan
            if np.isfinite(worst_frame) and worst_frame > worst[1]:
                f = int(np.nanargmax(gap))
                dropped = [names[j] for j in np.flatnonzero(b[f] & ~a[f])]
                added = [names[j] for j in np.flatnonzero(a[f] & ~b[f])]
                act = float(frames["activation_max"].iloc[f])
                where = f"{short(name)} = {value}, frame {f} (t = {frames['t_s'].iloc[f]:.3f} s)"
                worst = (where, worst_frame, (dropped, added, act))
        over = r["gap_p2_frames_over_1pct"]
        lines.append(f"| {short(name)} | {value} | {r['status']} | {fmt(r['gap_p2_pct'])} | "
                     f"{fmt(worst_frame)} | {int(over) if pd.notna(over) else '-'} | {fmt(disagreement)} |")
    lines.append("")
    if worst[0] is not None:
        dropped, added, act = worst[2]
        lines.append(f"**Worst frame:** {worst[0]}: {fmt(worst[1])} % above the optimum; the optimum uses "
                     f"{', '.join(dropped) or 'no muscle'} that pinv eliminated, pinv uses "
                     f"{', '.join(added) or 'no muscle'} that the optimum leaves at rest; pinv's largest "
                     f"activation there {fmt(act)}.")
        lines.append("")
    lines += [f"![gap vs {short(p)}](sweep_gap_p2_pct_vs_problem_{short(p)}.png)" for p in params] + [""]
    return lines

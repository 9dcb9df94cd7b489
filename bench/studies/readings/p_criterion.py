"""The ``p_criterion`` study's reading: does p = 2 predict the active muscles that other exponents give?"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from bench.studies.readings.common import active_sets, best_per_p, fmt, max_stress_Ncm2, stresses, stresses_at


def _agreement(out: Path, g: pd.DataFrame, p: float) -> tuple[float | None, float | None, float | None]:
    """Largest |sigma difference| (N/cm^2) between the backends at this p, on frames all certified,
    that difference over the largest stress on those frames, and the largest relative difference of
    their costs sum |sigma|^p there (per frame, over the larger of the two)."""
    rows = g[(g["p"] == p) & g["status"].isin(["ok", "partial"])]
    if len(rows) < 2:
        return None, None, None
    runs = [(stresses(out, cid), active_sets(out, cid, 0.0)[2]) for cid in rows["case_id"]]
    both = np.logical_and.reduce([ok for _, ok in runs])
    if not both.any():
        return None, None, None
    ref = runs[0][0][both]
    diff = float(max(np.abs(s[both] - ref).max() for s, _ in runs[1:]))
    cost = np.sum(np.abs(ref) ** p, axis=1)
    cost_rel = float(max((np.abs(np.sum(np.abs(s[both]) ** p, axis=1) - cost)
                          / np.maximum(np.maximum(cost, np.sum(np.abs(s[both]) ** p, axis=1)), 1e-300)).max()
                         for s, _ in runs[1:]))
    return diff, diff / max(float(np.abs(ref).max()), 1e-300), cost_rel


def read_p(out: Path, summary: pd.DataFrame, threshold: float) -> list[str]:
    rows = summary[summary["solver"] == "nlp_p"].copy()
    rows["p"] = rows["param_criterion.p"].astype(float)
    backends = ", ".join(dict.fromkeys(rows["backend"]))
    lines = ["# Does p = 2 predict the active muscles? (`p_criterion`)", "",
             f"Active: stress above {threshold:.4g} N/cm² ({100 * threshold / max_stress_Ncm2():.3g} % of the "
             f"model's σ_max). Every exponent solved exactly by "
             f"nlp_p with each backend ({backends}); per problem and p the table reads the backend with the "
             "most certified frames, and only on certified frames. *Backends agree*: the largest stress "
             "difference between the backends on the frames both certified, in N/cm² and over the largest "
             "stress there (the goal: 1e-4), and the largest relative difference of their costs Σ|σ|^p "
             "(the goal: 1e-6). *KKT*: the largest KKT residual at the row's p per backend "
             "(`kkt_p_max`; 1e-9 and below: the exact optimum), and its frames above 1e-9. *C_p*: eq. (1), "
             "(Σ|σ|^p)^(1/p), over the muscles, mean over certified frames.", "",
             "| problem | p | backend | status | certified frames (per backend) | backends agree (N/cm²) "
             "| / largest stress | costs agree (relative) | KKT (per backend: max, frames > 1e-9) "
             "| C_p (mean, N/cm²) | active (mean) | muscles that differ from p = 2, per frame (mean) "
             "| frames with a different active set | muscles most often added or dropped |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    headline = []
    for prob, g in rows.groupby("problem", sort=False):
        best = best_per_p(g)
        base = best[best["p"] == 2.0]
        if base.empty:
            continue
        ref, names, ref_ok = active_sets(out, base["case_id"].iloc[0], threshold)
        for r in best.itertuples():
            sets, _, solved = active_sets(out, r.case_id, threshold)
            ok = solved & ref_ok
            diff = (sets != ref)[ok]
            changed = diff.any(axis=1)
            counts = diff.sum(axis=0)
            top = ", ".join(f"{names[j]} ({int(counts[j])})" for j in np.argsort(-counts)[:3] if counts[j] > 0)
            per_backend = ", ".join(f"{b.backend} {int(b.frames_solved) if b.frames_solved == b.frames_solved else 0}"
                                    for b in g[g["p"] == r.p].itertuples())
            kkt = "; ".join(f"{b['backend']} {fmt(b.get('kkt_p_max'), 2)}, {fmt(b.get('kkt_p_frames_over_1e-9'))}"
                            for b in g[g["p"] == r.p].to_dict("records"))
            stress = stresses(out, r.case_id)[solved]  # its own criterion, eq. (1), on certified frames
            c_p = float(np.mean(np.sum(np.abs(stress) ** r.p, axis=1) ** (1.0 / r.p))) if len(stress) else None
            agree, agree_rel, cost_rel = _agreement(out, g, r.p)
            lines.append(f"| {prob} | {r.p:g} | {r.backend} | {r.status} | {int(r.frames_solved)}/{int(r.frames)} "
                         f"({per_backend}) | {fmt(agree, 2)} | {fmt(agree_rel, 2)} | {fmt(cost_rel, 2)} | {kkt} "
                         f"| {fmt(c_p)} | "
                         f"{fmt(r.active_mean)} | {fmt(diff.sum(axis=1).mean())} | "
                         f"{int(changed.sum())} / {int(ok.sum())} | {top or '-'} |")
            if prob == "salute":
                headline.append((r.p, r.active_mean, diff.sum(axis=1).mean()))
    lines.append("")
    if headline:
        by_p = {p: (a, d) for p, a, d in headline}
        if 2.0 in by_p and 3.0 in by_p and 4.0 in by_p:
            lines.append(f"**Reading.** On the salute p = 2 activates {fmt(by_p[2.0][0])} muscles on average, "
                         f"p = 3 {fmt(by_p[3.0][0])}, p = 4 {fmt(by_p[4.0][0])}; per frame the active set of p = 3 "
                         f"differs from p = 2's by {fmt(by_p[3.0][1])} muscles, p = 4's by {fmt(by_p[4.0][1])}.")
            lines.append("")
    lines += ["![active vs p](sweep_active_mean_vs_criterion_p.png)", ""]
    lines += _stress_pattern(out, rows)
    return lines


def _stress_pattern(out: Path, rows: pd.DataFrame, problem: str = "salute", t_s: float = 1.5) -> list[str]:
    """The stresses' pattern against p: every muscle's stress at one frame of one problem (the
    held salute pose), for each p, from the backend the table reads."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = rows[rows["problem"] == problem]
    if g.empty:
        return []
    best = best_per_p(g)
    fig, ax = plt.subplots(figsize=(10, 4))
    names = None
    for r in best.itertuples():
        frames = stresses_at(out, r.case_id, t_s)
        if frames is None:
            continue
        names, values = frames
        ax.plot(np.arange(len(names)), values, marker="o", ms=3, lw=0.8, label=f"p = {r.p:g} ({r.backend})")
    if names is None:
        plt.close(fig)
        return []
    ax.set_xticks(np.arange(len(names)), names, rotation=90, fontsize=6)
    ax.set_ylabel("stress (N/cm²)")
    ax.set_title(f"{problem} at t = {t_s:g} s: every muscle's stress for each p")
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(out / "stress_pattern_vs_p.png", dpi=130)
    plt.close(fig)
    return [f"The stresses' pattern at one frame (the {problem} at {t_s:g} s), for each p:", "",
            "![stresses vs p](stress_pattern_vs_p.png)", ""]

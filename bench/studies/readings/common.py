"""What the studies' readings share: a stored case's stresses and active sets, numbers as the readings print
them, a row's criterion in words, and performance profiles."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pandas as pd


@functools.lru_cache(maxsize=256)
def case_stresses(out: Path, case_id: str):
    """A stored case's muscle names, stresses (F, m), certified frames (F,) and times (F,),
    read once per case for all the readings."""
    from bench.harness.store import Store

    frames = Store(out).case_frames(case_id)
    cols = [c for c in frames.columns if c.startswith("stress_") and c.endswith("_Ncm2")]
    return ([c[len("stress_"):-len("_Ncm2")] for c in cols], frames[cols].to_numpy(dtype=float),
            (frames["status"] == "solved").to_numpy(), frames["t_s"].to_numpy())


@functools.lru_cache(maxsize=64)
def muscle_floor(out: Path, case_id: str) -> np.ndarray | float:
    """The muscles' lower bounds (F, m) on the case's problem (0 on the built-in arm; min_control
    times sigma_max on OpenSim models), from the problem the run's manifest describes."""
    from bench.harness.cases import Case, case_problem
    from bench.harness.output import read_manifest
    from bench.harness.settings import Settings

    man = read_manifest(out)
    case = Case.parse(case_id)
    settings = case.settings(Settings.from_dict(man["settings"])) if man.get("settings") else case.settings(
        Settings())
    lb = case_problem(case, settings, {}).frames().lb
    return lb[:, : len(case_stresses(out, case_id)[0])]


def active_sets(out: Path, case_id: str, threshold: float):
    """(F, m) booleans: muscles more than the active threshold above their lower bound per frame
    (the summary's definition of active; from the store), the muscle names, and which frames the
    certificate accepted."""
    names, stress, solved, _ = case_stresses(out, case_id)
    floor = muscle_floor(out, case_id)
    if np.shape(floor) != stress.shape:  # frames the method built itself (not the problem's): lb as the problem's
        floor = np.broadcast_to(np.min(floor, axis=0), stress.shape) if np.ndim(floor) == 2 else 0.0
    return stress > floor + threshold, names, solved


def fmt(v, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return f"{v:.{digits}g}"


def stresses(out: Path, case_id: str) -> np.ndarray:
    return case_stresses(out, case_id)[1]


def max_stress_Ncm2() -> float:
    from problems.arm.model_data import load_model_data

    return load_model_data().max_stress_Ncm2


def stresses_at(out: Path, case_id: str, t_s: float):
    """(muscle names, stresses) of a case at the frame nearest ``t_s``, or None if not certified there."""
    names, stress, solved, t = case_stresses(out, case_id)
    k = int(np.argmin(np.abs(t - t_s)))
    return (names, stress[k]) if solved[k] else None


def best_per_p(g: pd.DataFrame) -> pd.DataFrame:
    """Per p, the backend's row with the most certified frames (the first listed on a tie)."""
    order = g.assign(_rank=-g["frames_solved"].fillna(-1)).sort_values(["p", "_rank"], kind="stable")
    return order.groupby("p", sort=True).head(1).drop(columns="_rank")


def criterion_label(row) -> str:
    if row["solver"] == "nlp_p":
        return f"p = {float(row['param_criterion.p']):g}"
    if row["solver"] == "qp_joint_load":
        w = row.get("param_joint_load.weight")
        return f"p = 2 + {float(w) if w == w and w is not None else 0.0:g} |F/BW|²"
    return f"{row['solver']}[{row['backend']}]"


def performance_profiles(out: Path, summary: pd.DataFrame, study: str, params: list[str],
                         cost: str | None = "cost_p2") -> list[str]:
    """Dolan-More profiles over a study's points (a point: the problem and the ``params``
    columns): for each method[backend], the fraction of points it solved (status ok) within
    tau times the best time there, and (with ``cost``) within tau times the best cost."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    df = summary.copy()
    df["point"] = [repr(tuple(row)) for row in df[["problem", *params]].itertuples(index=False)]
    df["label"] = df["solver"] + "[" + df["backend"] + "]"
    ok = df[df["status"] == "ok"]
    taus = np.logspace(0, 3, 200)
    fig, axes = plt.subplots(1, 2 if cost else 1, figsize=(10 if cost else 5.5, 4), squeeze=False)
    axes = axes[0]
    head = "| method | solved (ok) | within 1.1× best time | within 10× best time |"
    lines = [f"# Performance profiles (Dolan–Moré) over the `{study}` points", "",
             head + (" cost within 1.001× best |" if cost else ""), "|---|---|---|---|" + ("---|" if cost else "")]
    best_t = ok.groupby("point")["time_solve_s"].min()
    best_c = ok.groupby("point")[cost].min() if cost else None
    points = df["point"].nunique()
    for label, g in df.groupby("label", sort=False):
        g_ok = g[g["status"] == "ok"]
        rt = (g_ok["time_solve_s"] / g_ok["point"].map(best_t)).to_numpy()
        axes[0].step(taus, [(rt <= t).sum() / points for t in taus], where="post", label=label)
        row = f"| {label} | {len(g_ok)}/{len(g)} | {(rt <= 1.1).sum() / points:.2f} | {(rt <= 10).sum() / points:.2f} |"
        if cost:
            rc = (g_ok[cost] / g_ok["point"].map(best_c)).to_numpy()
            axes[1].step(1 + (taus - 1) / 1000, [(rc <= 1 + (t - 1) / 1000).sum() / points for t in taus],
                         where="post", label=label)
            row += f" {(rc <= 1.001).sum() / points:.2f} |"
        lines.append(row)
    axes[0].set_xscale("log")
    axes[0].set_xlabel("τ (time / best time at the point)")
    if cost:
        axes[1].set_xlabel(f"τ ({cost} / best at the point)")
    for ax in axes:
        ax.set_ylabel("fraction of points")
        ax.grid(True, lw=0.3, alpha=0.5)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "performance_profiles.png", dpi=130)
    plt.close(fig)
    return lines + ["", "![profiles](performance_profiles.png)", ""]

"""Plots: each function draws a DataFrame onto a given ``Axes``; ``save_all`` writes files."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from bench.cases import PRIMARY_BACKENDS  # noqa: E402

MAX_STRESS_NCM2 = 31.39


def _case_label(row) -> str:
    return f"{row['solver']}[{row['backend']}] {row['mode']}"


def stresses(ax, df: pd.DataFrame, pcsa_cm2: dict | None = None) -> None:
    """Fig. 4 style: each muscle's stress over time, % of 31.39 N/cm^2 (one case)."""
    for i, (muscle, g) in enumerate(df.groupby("muscle", sort=False)):
        label = f"{muscle} ({pcsa_cm2[muscle]:.1f})" if pcsa_cm2 else muscle
        style = ("-", "--", ":")[(i // 10) % 3]  # ten colours, so every ten muscles change dash
        ax.plot(g["t_s"], 100 * g["stress_Ncm2"] / MAX_STRESS_NCM2, lw=0.9, ls=style, label=label)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("stress (% of 31.39 N/cm²)")
    ax.legend(fontsize=5, ncol=3, loc="upper right", title="muscle (PCSA cm²)", title_fontsize=6)


def tracking_error(ax, frames: pd.DataFrame, dofs: list[str]) -> None:
    """Fig. 3 style: RMS over DOF of the tracking error, per case, over time."""
    for key, g in frames.groupby(["solver", "backend", "mode"], sort=False):
        cols = [f"err_{d}_deg" for d in dofs if f"err_{d}_deg" in g]
        if not cols:
            continue
        rms = np.sqrt(np.nanmean(g[cols].to_numpy() ** 2, axis=1))
        ax.plot(g["t_s"], rms, label=f"{key[0]}[{key[1]}]")
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("RMS error over DOF (deg)")
    ax.legend(fontsize=6)


def trajectories(ax, t_s, q_desired_deg, q_sim_deg, dofs) -> None:
    """Fig. 2 style: desired (dashed) and simulated (solid) angles."""
    for j, d in enumerate(dofs):
        line, = ax.plot(t_s, q_sim_deg[:, j], label=d)
        ax.plot(t_s, q_desired_deg[:, j], ls="--", color=line.get_color(), lw=0.8)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("angle (deg); dashed = desired")
    ax.legend(fontsize=7)


def cost_vs_runtime(ax, summary: pd.DataFrame) -> None:
    """Mean p = 2 criterion against total solve time for the cases of one problem; the
    primary backend of each solver is labelled."""
    for mode, marker in (("open_loop", "o"), ("tracking", "s"), ("trajectory", "^")):
        s = summary[(summary["mode"] == mode) & summary["cost_p2"].notna()]
        ax.scatter(s["time_solve_s"], s["cost_p2"], marker=marker, label=mode, alpha=0.8)
        for _, row in s[s["backend"].isin(PRIMARY_BACKENDS)].iterrows():
            ax.annotate(row["solver"], (row["time_solve_s"], row["cost_p2"]), fontsize=6,
                        xytext=(3, 3), textcoords="offset points")
    ax.set_xscale("log")
    ax.set_xlabel("solve time, whole motion (s)")
    ax.set_ylabel("mean C (p = 2), N/cm²")
    ax.legend(fontsize=7)


def active_counts(ax, frames: pd.DataFrame) -> None:
    """Active muscles per frame, one line per solver (open loop, first backend)."""
    sub = frames[frames["mode"] == "open_loop"]
    for solver, g in sub.groupby("solver", sort=False):
        first = g[g["backend"] == g["backend"].iloc[0]]
        ax.plot(first["t_s"], first["active"], label=solver, lw=1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("active muscles")
    ax.legend(fontsize=7)


def pinv_gap(ax, frames: pd.DataFrame) -> None:
    """Per-frame gap of pinv to the exact bounded optimum (p = 2), open loop and tracking."""
    for mode, g in frames[frames["solver"] == "pinv"].groupby("mode"):
        ax.plot(g["t_s"], g["gap_p2_pct"], label=mode, lw=1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("pinv gap to exact optimum, p = 2 (%)")
    ax.legend(fontsize=7)


def save(fig, out: Path, name: str) -> None:
    for ext in ("png", "pdf"):
        fig.savefig(out / f"{name}.{ext}", dpi=110, bbox_inches="tight")
    plt.close(fig)


def save_all(out: Path, summary: pd.DataFrame, frames: pd.DataFrame, stresses_df: pd.DataFrame,
             dofs: list[str], pcsa: dict) -> list[str]:
    """All standard plots, per problem; returns the file stems written."""
    written = []
    for prob, fr in frames.groupby("problem", sort=False):
        fig, ax = plt.subplots(figsize=(7, 4.5))
        cost_vs_runtime(ax, summary[summary["problem"] == prob])
        ax.set_title(prob)
        save(fig, out, f"cost_vs_runtime_{prob}")
        written.append(f"cost_vs_runtime_{prob}")
        for name, fn in (("active_counts", active_counts), ("pinv_gap", pinv_gap)):
            fig, ax = plt.subplots(figsize=(7, 3.5))
            fn(ax, fr)
            ax.set_title(prob)
            save(fig, out, f"{name}_{prob}")
            written.append(f"{name}_{prob}")
        tr = fr[fr["mode"] == "tracking"]
        if len(tr):
            fig, ax = plt.subplots(figsize=(7, 3.5))
            tracking_error(ax, tr, dofs)
            ax.set_title(f"{prob}: tracking error")
            save(fig, out, f"tracking_error_{prob}")
            written.append(f"tracking_error_{prob}")
        st = stresses_df[(stresses_df["problem"] == prob)]
        for (solver, backend, mode), g in st.groupby(["solver", "backend", "mode"], sort=False):
            if backend not in PRIMARY_BACKENDS:
                continue
            fig, ax = plt.subplots(figsize=(8, 4.5))
            stresses(ax, g, pcsa)
            ax.set_title(f"{prob}: {solver} {mode}")
            save(fig, out, f"stresses_{prob}_{solver}_{mode}")
            written.append(f"stresses_{prob}_{solver}_{mode}")
        pin = fr[(fr["solver"] == "pinv") & (fr["mode"] == "tracking")]
        if len(pin) and f"q_{dofs[0]}_rad" in pin:
            qs = np.degrees(pin[[f"q_{d}_rad" for d in dofs]].to_numpy())
            qd = qs - pin[[f"err_{d}_deg" for d in dofs]].to_numpy()
            t = pin["t_s"].to_numpy()
            fig, ax = plt.subplots(figsize=(7, 4))
            trajectories(ax, t, qd, qs, dofs)
            ax.set_title(f"{prob}: pinv tracking")
            save(fig, out, f"trajectories_{prob}")
            written.append(f"trajectories_{prob}")
    return written

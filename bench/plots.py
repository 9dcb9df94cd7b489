"""Plots: each function draws a DataFrame onto a given ``Axes``; ``save_all`` writes files."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from bench.cases import PRIMARY_BACKENDS  # noqa: E402

#: Backends that solve a different problem from their method's primary one (muscle physiology,
#: another transcription): plotted beside the primary backends.
DISTINCT_BACKENDS = ("physiology_on", "hermite_simpson")


def _case_label(row) -> str:
    return f"{row['solver']}[{row['backend']}] {row['mode']}"


def plotted(backend: str, all_backends: bool = False) -> bool:
    """Whether a backend gets its own per-case plots (the others give the same stresses to
    solver precision, as summary.csv shows); ``all_backends``: every one."""
    return all_backends or backend in PRIMARY_BACKENDS or backend in DISTINCT_BACKENDS


def stresses(ax, df: pd.DataFrame, pcsa_cm2: dict | None = None, max_stress_Ncm2: float | None = None) -> None:
    """Fig. 4 style: each muscle's stress over time, in % of the model's sigma_max where it is
    given (the manifest's), else in N/cm² (one case)."""
    df = df[df.groupby("muscle")["stress_Ncm2"].transform(lambda s: s.notna().any())]  # this model's muscles
    for i, (muscle, g) in enumerate(df.groupby("muscle", sort=False)):
        label = f"{muscle} ({pcsa_cm2[muscle]:.1f})" if pcsa_cm2 else muscle
        style = ("-", "--", ":")[(i // 10) % 3]  # ten colours, so every ten muscles change dash
        y = 100 * g["stress_Ncm2"] / max_stress_Ncm2 if max_stress_Ncm2 else g["stress_Ncm2"]
        ax.plot(g["t_s"], y, lw=0.9, ls=style, label=label)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"stress (% of {max_stress_Ncm2:g} N/cm²)" if max_stress_Ncm2 else "stress (N/cm²)")
    # beside the axes, never over the data
    ax.legend(fontsize=5, ncol=1 if df["muscle"].nunique() <= 16 else 2, loc="upper left", bbox_to_anchor=(1.01, 1.0),
              title="muscle (PCSA cm²)", title_fontsize=6, borderaxespad=0.0)


def tracking_error(ax, frames: pd.DataFrame, dofs: list[str]) -> None:
    """Fig. 3 style: RMS over DOF of the tracking error, per case, over time (the plotted
    backends only: the other backends of a method track to the same curve)."""
    frames = frames[frames["backend"].map(plotted)]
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


def cost_vs_runtime(axes, summary: pd.DataFrame) -> None:
    """Every case of one problem, one row each (``solver[backend] mode``, fastest first): its
    solve time for the whole motion (left, log scale) and its gap to the exact optimum of
    the p = 2 criterion (right, %), so that every backend is named and no label overlaps."""
    ax_t, ax_g = axes
    s = summary[summary["time_solve_s"].notna() & summary["status"].isin(["ok", "partial", "unconverged",
                                                                           "infeasible_frames"])]
    s = s.sort_values("time_solve_s", ascending=False)
    y = np.arange(len(s))
    colours = {m: c for m, c in zip(("open_loop", "tracking", "trajectory"), ("C0", "C1", "C2"))}
    col = [colours.get(m, "C7") for m in s["mode"]]
    ax_t.scatter(s["time_solve_s"], y, c=col, s=14)
    ax_t.set_xscale("log")
    ax_t.set_yticks(y, [_case_label(r) + ("" if r["status"] == "ok" else f" ({r['status']})")
                        for _, r in s.iterrows()], fontsize=5)
    ax_t.set_xlabel("solve time, whole motion (s)")
    ax_g.scatter(s["gap_p2_pct"], y, c=col, s=14)
    ax_g.set_xscale("symlog", linthresh=1e-3)
    ax_g.axvline(0.0, color="0.6", lw=0.6)
    ax_g.set_xlabel("gap to the exact optimum, p = 2 (%)")
    for ax in axes:
        ax.grid(True, axis="x", lw=0.3, alpha=0.5)
        ax.set_ylim(-0.8, len(s) - 0.2)
    handles = [plt.Line2D([], [], ls="", marker="o", color=c, label=m) for m, c in colours.items()]
    ax_g.legend(handles=handles, fontsize=6, loc="lower right")


def active_counts(ax, frames: pd.DataFrame) -> None:
    """Active muscles per frame, one line per solver (open loop, first backend)."""
    sub = frames[frames["mode"] == "open_loop"]
    for solver, g in sub.groupby("solver", sort=False):
        first = g[g["backend"] == g["backend"].iloc[0]]
        ax.plot(first["t_s"], first["active"], label=solver, lw=1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("active muscles")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)


def pinv_gap(ax, frames: pd.DataFrame) -> None:
    """Per-frame gap of pinv to the exact bounded optimum (p = 2), open loop and tracking."""
    for mode, g in frames[frames["solver"] == "pinv"].groupby("mode"):
        ax.plot(g["t_s"], g["gap_p2_pct"], label=mode, lw=1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("pinv gap to exact optimum, p = 2 (%)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)


def save(fig, out: Path, name: str) -> None:
    for ext in ("png", "pdf"):
        fig.savefig(out / f"{name}.{ext}", dpi=110, bbox_inches="tight")
    plt.close(fig)


def save_all(out: Path, summary: pd.DataFrame, frames: pd.DataFrame, stresses_df: pd.DataFrame,
             dofs: list[str], pcsa: dict, all_backends: bool = False, models: dict | None = None) -> list[str]:
    """All standard plots, per problem; returns the file stems written.  Per-case plots are
    made for the plotted backends (:func:`plotted`), or with ``all_backends`` for every one.
    ``models``: each problem's own coordinates and PCSA (the manifest's), where problems differ."""
    written = []
    all_dofs, all_pcsa = dofs, pcsa
    for prob, fr in frames.groupby("problem", sort=False):
        own = (models or {}).get(prob, {})
        dofs, pcsa = own.get("dofs", all_dofs), own.get("pcsa_cm2", all_pcsa)
        rows = summary[summary["problem"] == prob]
        fig, axes = plt.subplots(1, 2, figsize=(9, 1.2 + 0.13 * max(len(rows), 8)), sharey=True)
        cost_vs_runtime(axes, rows)
        fig.suptitle(f"{prob}: time and cost of every case")
        save(fig, out, f"cost_vs_runtime_{prob}")
        written.append(f"cost_vs_runtime_{prob}")
        for name, fn in (("active_counts", active_counts), ("pinv_gap", pinv_gap)):
            if name == "pinv_gap" and not fr["gap_p2_pct"][fr["solver"] == "pinv"].notna().any():
                continue  # no pinv frames here (skipped where lb != 0): no empty plot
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
            if not plotted(backend, all_backends):
                continue
            fig, ax = plt.subplots(figsize=(9, 4.5))
            stresses(ax, g, pcsa, own.get("max_stress_Ncm2"))
            ax.set_title(f"{prob}: {solver}[{backend}] {mode}")
            stem = f"stresses_{prob}_{solver}_{mode}" + ("" if backend in PRIMARY_BACKENDS else f"_{backend}")
            save(fig, out, stem)
            written.append(stem)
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

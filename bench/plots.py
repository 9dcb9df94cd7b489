"""Plots: each function draws a DataFrame onto a given ``Axes``; ``save_all`` writes files."""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from solvers.registry import distinct_backends, primary_backend  # noqa: E402

#: What the report shows beyond every row (the note's method, the README's table): a study spec.
REPORT_SPEC = Path(__file__).resolve().parent / "studies" / "reports" / "report.toml"


@lru_cache(maxsize=1)
def report_spec() -> dict:
    """The report's spec (:data:`REPORT_SPEC`): ``focus.method`` and the ``glance`` rows."""
    import tomllib

    return tomllib.loads(REPORT_SPEC.read_text())


def focus_method() -> str:
    """The method at the centre of the report's own figures (the note's: ``pinv``)."""
    return str(report_spec()["focus"]["method"])


def _case_label(row) -> str:
    return f"{row['solver']}[{row['backend']}] {row['mode']}"


def is_primary(solver: str, backend: str) -> bool:
    """Whether ``backend`` stands for its method (its first backend; a method not registered in
    this process: every backend does)."""
    primary = primary_backend(solver)
    return primary is None or backend == primary


def plotted(solver: str, backend: str, all_backends: bool = False) -> bool:
    """Whether a backend gets its own per-case plots (the others give the same stresses to
    solver precision, as summary.csv shows); ``all_backends``: every one."""
    return all_backends or is_primary(solver, backend) or backend in distinct_backends(solver)


#: Text sizes for a journal's figure (pt): nothing below 7 at the printed width.
PAPER_STYLE = {"font.size": 7, "axes.labelsize": 7, "axes.titlesize": 8, "xtick.labelsize": 7,
               "ytick.labelsize": 7, "legend.fontsize": 7, "legend.title_fontsize": 7, "figure.titlesize": 8,
               "lines.linewidth": 1.0, "axes.linewidth": 0.6}
#: Printed widths (in): a single journal column, and the full page width.
SINGLE_COLUMN_IN, DOUBLE_COLUMN_IN = 3.5, 7.0
#: In a stress plot, this many muscles (largest peak stress) get a colour and a legend entry.
NAMED_MUSCLES = 8


def figure(ncols: int = 1, width_in: float = SINGLE_COLUMN_IN, height_in: float = 2.4, **kw):
    """A figure at a printed width, its axes made in the paper style (:data:`PAPER_STYLE`); text
    drawn later takes the style only inside ``plt.rc_context(PAPER_STYLE)``, as :func:`save_all` does."""
    with plt.rc_context(PAPER_STYLE):
        return plt.subplots(1, ncols, figsize=(width_in, height_in), **kw)


def stresses(ax, df: pd.DataFrame, pcsa_cm2: dict | None = None, max_stress_Ncm2: float | None = None,
             named: int = NAMED_MUSCLES) -> None:
    """Fig. 4 style: each muscle's stress over time, in % of the model's sigma_max where it is
    given (the manifest's), else in N/cm² (one case).  The ``named`` muscles with the largest peak
    stress get a colour and a legend entry; the others are thin grey lines (legend: how many)."""
    df = df[df.groupby("muscle")["stress_Ncm2"].transform(lambda s: s.notna().any())]  # this model's muscles
    peak = df.groupby("muscle", sort=False)["stress_Ncm2"].max().sort_values(ascending=False)
    top = list(peak.index[:named])
    rest = [m for m in peak.index if m not in top]
    scale = (100.0 / max_stress_Ncm2) if max_stress_Ncm2 else 1.0
    for muscle in rest:
        g = df[df["muscle"] == muscle]
        ax.plot(g["t_s"], scale * g["stress_Ncm2"], lw=0.5, color="0.75", zorder=1)
    for i, muscle in enumerate(top):
        g = df[df["muscle"] == muscle]
        label = f"{muscle} ({pcsa_cm2[muscle]:.1f})" if pcsa_cm2 and muscle in pcsa_cm2 else muscle
        ax.plot(g["t_s"], scale * g["stress_Ncm2"], lw=1.0, label=label, zorder=2, **distinct(i, len(g)))
    if rest:
        ax.plot([], [], lw=0.5, color="0.75", label=f"{len(rest)} others")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"stress (% of {max_stress_Ncm2:g} N/cm²)" if max_stress_Ncm2 else "stress (N/cm²)")
    # beside the axes, never over the data
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), title="muscle (PCSA cm²)", borderaxespad=0.0,
              frameon=False)


#: Line styles and markers taken in turn, so that series that coincide stay visible (one over another).
LINE_STYLES = ("-", "--", ":", "-.")
MARKERS = ("o", "s", "^", "v", "D", "x", "+", "*")


def distinct(i: int, n_points: int) -> dict:
    """Matplotlib keywords for the i-th series: its own colour, line style and marker (every so often,
    offset per series so that markers of coinciding lines do not cover one another)."""
    every = max(n_points // 12, 1)
    return {"color": f"C{i % 10}", "ls": LINE_STYLES[i % len(LINE_STYLES)], "marker": MARKERS[i % len(MARKERS)],
            "markevery": (min(i * max(every // 4, 1), every - 1) if every > 1 else 0, every), "markersize": 3,
            "markerfacecolor": "none"}


def legend_beside(ax, **kw) -> None:
    """The legend to the right of the axes: never over the data; the axes narrowed so that axes and legend
    fit the figure's printed width (a saved figure is cropped to what it draws, and a legend beyond the
    figure would widen it past the column, its text then printed below 7 pt)."""
    if not ax.get_legend_handles_labels()[0]:
        return
    legend = ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, frameon=False, **kw)
    legend.set_in_layout(True)  # the figure's layout (bench.plots.save: tight) makes room for it


def tracking_error(ax, frames: pd.DataFrame, dofs: list[str]) -> None:
    """Fig. 3 style: RMS over DOF of the tracking error, per case, over time (the plotted
    backends only: the other backends of a method track to the same curve)."""
    frames = frames[[plotted(s, b) for s, b in zip(frames["solver"], frames["backend"])]]
    for i, (key, g) in enumerate(frames.groupby(["solver", "backend", "mode"], sort=False)):
        cols = [f"err_{d}_deg" for d in dofs if f"err_{d}_deg" in g]
        if not cols:
            continue
        rms = np.sqrt(np.nanmean(g[cols].to_numpy() ** 2, axis=1))
        ax.plot(g["t_s"], rms, label=f"{key[0]} [{key[1]}]", lw=0.9, **distinct(i, len(g)))
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("tracking error, RMS over coordinates (deg)")
    legend_beside(ax)


def trajectories(ax, t_s, q_desired_deg, q_sim_deg, dofs) -> None:
    """Fig. 2 style: desired (dashed) and simulated (solid) angles."""
    for j, d in enumerate(dofs):
        line, = ax.plot(t_s, q_sim_deg[:, j], label=d)
        ax.plot(t_s, q_desired_deg[:, j], ls="--", color=line.get_color(), lw=0.8)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("angle (deg); dashed = desired")
    legend_beside(ax)


#: Marker of each mode in the cost-vs-runtime figure.
MODE_MARKERS = {"open_loop": "o", "tracking": "s", "trajectory": "^"}
#: Statuses drawn as answers (the others: failed, at their time, with no gap).
ANSWERED = ("ok", "partial", "unconverged", "infeasible_frames")


def cost_vs_runtime(axes, summary: pd.DataFrame) -> None:
    """Two panels, one row per case of one problem (``solver[backend] mode``, slowest first): its
    solve time for the whole motion (left, log scale) and its headline gap to the exact optimum
    (right, %: ``gap_headline_pct``, the rule of ``bench.harness.metrics``).  The marker gives the
    mode (circle open loop, square tracking, triangle trajectory); a case that failed is a grey cross at
    its time, labelled with its status, and has no gap; cases without a time (skipped) are left out."""
    ax_t, ax_g = axes
    s = summary[summary["time_solve_s"].notna()].sort_values("time_solve_s", ascending=False)
    gap = "gap_headline_pct" if "gap_headline_pct" in s else "gap_p2_pct"
    y = np.arange(len(s))
    answered = s["status"].isin(ANSWERED).to_numpy()
    for mode, marker in MODE_MARKERS.items():
        pick = (s["mode"] == mode).to_numpy() & answered
        ax_t.scatter(s["time_solve_s"][pick], y[pick], marker=marker, s=12, color="C0")
        ax_g.scatter(s[gap][pick], y[pick], marker=marker, s=12, color="C0")
    ax_t.scatter(s["time_solve_s"][~answered], y[~answered], marker="x", s=14, color="0.45")
    labels = [_case_label(r) + ("" if r["status"] == "ok" else f" ({r['status']})") for _, r in s.iterrows()]
    ax_t.set_yticks(y, labels)
    for tick, ok in zip(ax_t.get_yticklabels(), answered):
        if not ok:
            tick.set_color("0.45")
    ax_t.set_xscale("log")
    ax_t.set_xlabel("solve time, whole motion (s)")
    ax_g.set_xscale("symlog", linthresh=1e-3)
    ax_g.axvline(0.0, color="0.6", lw=0.6)
    ax_g.set_xlabel("above the exact optimum (%), headline rule" if gap == "gap_headline_pct"
                    else "above the exact Σσ² optimum (%)")
    for ax in axes:
        ax.grid(True, axis="x", lw=0.3, alpha=0.5)
        ax.set_ylim(-0.8, len(s) - 0.2)
    handles = [plt.Line2D([], [], ls="", marker=mk, color="C0", label=m.replace("_", " "))
               for m, mk in MODE_MARKERS.items()]
    handles.append(plt.Line2D([], [], ls="", marker="x", color="0.45", label="failed (no gap)"))
    ax_g.margins(x=0.08)
    ax_g.legend(handles=handles, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=2,
                frameon=False)  # above the axes: never over a point


def active_counts(ax, frames: pd.DataFrame) -> None:
    """Active muscles per frame, one line per solver (open loop, first backend)."""
    sub = frames[frames["mode"] == "open_loop"]
    for i, (solver, g) in enumerate(sub.groupby("solver", sort=False)):
        first = g[g["backend"] == g["backend"].iloc[0]]
        ax.plot(first["t_s"], first["active"], label=solver, lw=0.9, **distinct(i, len(first)))
    ax.set_xlabel("time (s)")
    ax.set_ylabel("active muscles (count)")
    legend_beside(ax)


def pinv_gap(ax, frames: pd.DataFrame) -> None:
    """Per-frame gap of the report's focus method (the note's pinv) to the exact bounded optimum (p = 2):
    one line per backend and mode, each over its own frames in time order."""
    focus = focus_method()
    pinv = frames[frames["solver"] == focus]
    for i, ((backend, mode), g) in enumerate(pinv.groupby(["backend", "mode"], sort=False)):
        g = g.sort_values("t_s")
        ax.plot(g["t_s"], g["gap_p2_pct"], label=f"{backend}, {mode.replace('_', ' ')}", lw=0.9,
                **distinct(i, len(g)))
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"{focus} above the exact Σσ² optimum (%)")
    legend_beside(ax)


def contact_force(ax, frames: pd.DataFrame, rows: pd.DataFrame, label=None) -> bool:
    """Each row's predicted joint contact force against the measured one (BW, over the motion's time), stance
    and swing of the measured side marked where the problem gives its foot-off; ``label(row)``: a row's name
    in the legend (default: method [backend]).  False where no row has a contact force."""
    rows = rows[rows["contact_rmse_BW"].notna()] if "contact_rmse_BW" in rows else rows.iloc[:0]
    if rows.empty or "contact_pred_N" not in frames:
        return False
    drawn = False
    for i, (_, r) in enumerate(rows.iterrows()):
        g = frames[frames["case_id"] == r["case_id"]].sort_values("t_s")
        bw = float(r["body_mass_kg"]) * 9.81
        if not drawn:
            ax.plot(g["t_s"], g["contact_measured_N"] / bw, color="k", lw=1.6, label="measured (implant)")
            drawn = True
        name = label(r) if label else f"{r['solver']} [{r['backend']}]"
        ax.plot(g["t_s"], g["contact_pred_N"] / bw, lw=0.9, label=f"{name}: RMSE {r['contact_rmse_BW']:.2f}",
                **distinct(i, len(g)))
    foot_off = rows["contact_foot_off_s"].dropna() if "contact_foot_off_s" in rows else pd.Series([], dtype=float)
    if len(foot_off):
        ax.axvline(float(foot_off.iloc[0]), color="0.5", lw=0.7, ls=":")
        ax.text(float(foot_off.iloc[0]), ax.get_ylim()[1], " swing", va="top", ha="left", color="0.4")
        ax.text(float(foot_off.iloc[0]), ax.get_ylim()[1], "stance ", va="top", ha="right", color="0.4")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"{rows['contact_joint'].iloc[0]} contact force (BW)")
    legend_beside(ax)
    return True


def tendon_compliance(axes, case_frames: pd.DataFrame, shown: int = 16) -> bool:
    """A compliant-tendon row against the rigid-tendon answer of the same muscles (one case's frames): left,
    each muscle's largest |compliant - rigid| tendon force over the motion (the ``shown`` largest); right, the
    three muscles where they part most, both answers over time.  False where the case has no such columns."""
    names = [c[len("tendon_force_"):-len("_N")] for c in case_frames.columns
             if c.startswith("tendon_force_") and f"rigid_{c}" in case_frames]
    if not names:
        return False
    t = case_frames["t_s"].to_numpy(dtype=float)
    comp = case_frames[[f"tendon_force_{m}_N" for m in names]].to_numpy(dtype=float)
    rigid = case_frames[[f"rigid_tendon_force_{m}_N" for m in names]].to_numpy(dtype=float)
    peak = np.nanmax(np.abs(comp - rigid), axis=0)
    order = np.argsort(-np.nan_to_num(peak, nan=-1.0))
    top = order[:shown][::-1]
    axes[0].barh(np.arange(top.size), peak[top], color="0.35")
    axes[0].set_yticks(np.arange(top.size), [names[i] for i in top])
    axes[0].set_xlabel("largest |compliant − rigid| tendon force (N)")
    axes[0].set_title(f"{min(shown, len(names))} of {len(names)} muscles", loc="left")
    for k, i in enumerate(order[:3]):
        style = {**distinct(k, t.size), "ls": "-"}
        axes[1].plot(t, comp[:, i], lw=1.0, label=f"{names[i]} compliant", **style)
        axes[1].plot(t, rigid[:, i], lw=1.0, ls="--", color=axes[1].lines[-1].get_color(), label=f"{names[i]} rigid")
    axes[1].set_xlabel("time (s)")
    axes[1].set_ylabel("tendon force (N)")
    legend_beside(axes[1])
    return True


def failed_title(title: str, summary_rows: pd.DataFrame) -> str:
    """A plot's title, with "failed" (or the status) when its case did not pass the certificate."""
    statuses = set(summary_rows["status"]) if len(summary_rows) else {"ok"}
    bad = sorted(st for st in statuses if st != "ok")
    return title + (f" [{', '.join(bad)}]" if bad else "")


#: The figures drawn as PDF too by default (report.md's: the ones a paper takes); ``pdf="all"`` draws every one.
PDF_FIGURES = ("cost_vs_runtime", "pinv_gap", "contact_force")


def save(fig, out: Path, name: str, pdf: str = "report", record: bool = True) -> list[Path]:
    """``name``.png, and .pdf for the figures of :data:`PDF_FIGURES` (``pdf="all"``: every figure; "none":
    none).  A PDF of an earlier run's figure that is not drawn as PDF now is removed (it would not match).
    Returns the files written; ``record``: also list them as the run's derived files (a worker process
    drawing for :func:`save_all` leaves that to its parent)."""
    from bench.harness.output import record_derived

    exts = ["png"]
    if pdf == "all" or (pdf == "report" and name.startswith(PDF_FIGURES)):
        exts.append("pdf")
    else:
        stale = out / f"{name}.pdf"
        if stale.is_file() and not stale.is_symlink():
            stale.unlink()
    fig.tight_layout(pad=0.3)  # labels and a legend beside the axes inside the printed width
    for ext in exts:
        fig.savefig(out / f"{name}.{ext}", dpi=110, bbox_inches="tight")
    plt.close(fig)
    paths = [out / f"{name}.{ext}" for ext in exts]
    if record:
        record_derived(out, paths)
    return paths


#: From this many figures on, :func:`save_all` draws them in worker processes, one per CPU up to 4 (matplotlib is
#: single-threaded; the main job's ~60 figures took ~34 s on one CPU of a 2-core machine).
PARALLEL_FROM_FIGURES = 16


def save_all(out: Path, summary: pd.DataFrame, frames: pd.DataFrame, stresses_df: pd.DataFrame,
             dofs: list[str], pcsa: dict, all_backends: bool = False, models: dict | None = None,
             pdf: str = "report", workers: int | None = None) -> list[str]:
    """All standard plots, per problem, at a journal's printed widths and text sizes
    (:data:`PAPER_STYLE`); returns the file stems written.  Per-case plots are made for the
    plotted backends (:func:`plotted`), or with ``all_backends`` for every one.  ``models``: each
    problem's own coordinates and PCSA (the manifest's), where problems differ.  ``workers``: processes
    that draw (default: one per CPU up to 4 from :data:`PARALLEL_FROM_FIGURES` figures on, else this one); the
    files are the same either way."""
    from bench.harness.output import record_derived

    data = {"out": out, "summary": summary, "frames": frames, "stresses_df": stresses_df, "dofs": dofs,
            "pcsa": pcsa, "all_backends": all_backends, "models": models or {}, "pdf": pdf}
    tasks = _figure_tasks(data)
    if workers is None:
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
        workers = min(cpus, 4) if len(tasks) >= PARALLEL_FROM_FIGURES else 1
    import multiprocessing as mp

    if workers > 1 and len(tasks) > 1 and "fork" in mp.get_all_start_methods():
        from concurrent.futures import ProcessPoolExecutor

        # forked, so that the workers share the run's tables instead of each unpickling a copy (spawned
        # workers took longer than drawing on one CPU); they draw with matplotlib's Agg and nothing else
        _DRAWER.clear()
        _DRAWER.update(data)
        try:
            with ProcessPoolExecutor(min(workers, len(tasks)), mp_context=mp.get_context("fork")) as pool:
                drawn = list(pool.map(_draw_task, tasks, chunksize=1))
        finally:
            _DRAWER.clear()
    else:
        with plt.rc_context(PAPER_STYLE):
            drawn = [_draw(task, data, record=False) for task in tasks]
    written = []
    for task, paths in zip(tasks, drawn):
        if paths:
            record_derived(out, paths)
            written.append(task[0])
    return written


_DRAWER: dict = {}


def _draw_task(task: tuple) -> list[Path]:
    with plt.rc_context(PAPER_STYLE):
        return _draw(task, _DRAWER, record=False)


def _problem_view(data: dict, prob: str):
    """One problem's frames, summary rows, stresses, coordinates, PCSA and model entry (cut once per process)."""
    views = data.setdefault("_views", {})
    if prob not in views:
        own = data["models"].get(prob, {})
        st = data["stresses_df"]
        views[prob] = (data["frames"][data["frames"]["problem"] == prob],
                       data["summary"][data["summary"]["problem"] == prob], own.get("dofs", data["dofs"]),
                       own.get("pcsa_cm2", data["pcsa"]), own, st[st["problem"] == prob] if len(st) else st)
    return views[prob]


def _figure_tasks(data: dict) -> list[tuple]:
    """Every figure to draw, as (file stem, kind, problem, ...): what :func:`_draw` draws."""
    tasks = []
    all_backends = data["all_backends"]
    for prob, fr in data["frames"].groupby("problem", sort=False):
        tasks.append((f"cost_vs_runtime_{prob}", "cost_vs_runtime", prob))
        tasks.append((f"active_counts_{prob}", "active_counts", prob))
        if fr["gap_p2_pct"][fr["solver"] == focus_method()].notna().any():  # none of its frames: no empty plot
            tasks.append((f"pinv_gap_{prob}", "pinv_gap", prob))
        tasks.append((f"contact_force_{prob}", "contact_force", prob))  # drawn only where there is one
        if (fr["mode"] == "tracking").any():
            tasks.append((f"tracking_error_{prob}", "tracking_error", prob))
        st = data["stresses_df"][data["stresses_df"]["problem"] == prob]
        for (solver, backend, mode), _ in st.groupby(["solver", "backend", "mode"], sort=False):
            if plotted(solver, backend, all_backends):
                stem = f"stresses_{prob}_{solver}_{mode}" + ("" if is_primary(solver, backend) else f"_{backend}")
                tasks.append((stem, "stresses", prob, solver, backend, mode))
        if "tendon_rigid_diff_peak_N" in data["summary"]:
            summary = data["summary"]
            rows = summary[(summary["problem"] == prob) & summary["tendon_rigid_diff_peak_N"].notna()]
            seen: dict[str, int] = {}
            for case_id, solver, backend in zip(rows["case_id"], rows["solver"], rows["backend"]):
                stem = f"tendon_compliance_{prob}_{solver}_{backend}"
                seen[stem] = seen.get(stem, 0) + 1  # two such cases (other settings): _2, _3, in the summary's order
                tasks.append((stem + (f"_{seen[stem]}" if seen[stem] > 1 else ""), "tendon_compliance", prob, case_id))
        pin = fr[(fr["solver"] == focus_method()) & (fr["mode"] == "tracking")]
        own = data["models"].get(prob, {})
        dofs = own.get("dofs", data["dofs"])
        if len(pin) and f"q_{dofs[0]}_rad" in pin:
            tasks.append((f"trajectories_{prob}", "trajectories", prob))
    return tasks


def _draw(task: tuple, data: dict, record: bool = True) -> list[Path]:
    """Draw and save one figure of :func:`_figure_tasks`; the files written ([] where there is nothing)."""
    stem, kind, prob = task[:3]
    out, pdf = data["out"], data["pdf"]
    fr, rows, dofs, pcsa, own, st = _problem_view(data, prob)
    if kind == "cost_vs_runtime":
        shown = int(rows["time_solve_s"].notna().sum())
        fig, axes = plt.subplots(1, 2, figsize=(DOUBLE_COLUMN_IN, 0.9 + 0.14 * max(shown, 8)), sharey=True)
        cost_vs_runtime(axes, rows)
        axes[0].set_title(prob, loc="left")  # short: the legend sits above the right panel
        fig.tight_layout()
    elif kind in ("active_counts", "pinv_gap"):
        fig, ax = plt.subplots(figsize=(SINGLE_COLUMN_IN, 2.4))
        (active_counts if kind == "active_counts" else pinv_gap)(ax, fr)
        ax.set_title(prob)
    elif kind == "contact_force":
        shown_rows = rows[[plotted(s, b, data["all_backends"]) for s, b in zip(rows["solver"], rows["backend"])]]
        fig, ax = plt.subplots(figsize=(DOUBLE_COLUMN_IN, 2.6))
        if not contact_force(ax, fr, shown_rows):
            plt.close(fig)
            return []
        ax.set_title(f"{prob}: joint contact force, predicted and measured")
    elif kind == "tracking_error":
        fig, ax = plt.subplots(figsize=(SINGLE_COLUMN_IN, 2.4))
        tracking_error(ax, fr[fr["mode"] == "tracking"], dofs)
        ax.set_title(f"{prob}: tracking error")
    elif kind == "stresses":
        solver, backend, mode = task[3:]
        g = st[(st["solver"] == solver) & (st["backend"] == backend) & (st["mode"] == mode)]
        fig, ax = plt.subplots(figsize=(DOUBLE_COLUMN_IN, 2.8))
        stresses(ax, g, pcsa, own.get("max_stress_Ncm2"))
        case_rows = rows[(rows["solver"] == solver) & (rows["backend"] == backend) & (rows["mode"] == mode)]
        ax.set_title(failed_title(f"{prob}: {solver}[{backend}] {mode}", case_rows))
    elif kind == "trajectories":
        pin = fr[(fr["solver"] == focus_method()) & (fr["mode"] == "tracking")]
        pin = pin[pin["backend"] == pin["backend"].iloc[0]]  # one backend's run
        qs = np.degrees(pin[[f"q_{d}_rad" for d in dofs]].to_numpy())
        qd = qs - pin[[f"err_{d}_deg" for d in dofs]].to_numpy()
        fig, ax = plt.subplots(figsize=(SINGLE_COLUMN_IN, 2.6))
        trajectories(ax, pin["t_s"].to_numpy(), qd, qs, dofs)
        ax.set_title(f"{prob}: {focus_method()}[{pin['backend'].iloc[0]}] tracking")
    elif kind == "tendon_compliance":
        case = fr[fr["case_id"] == task[3]] if "case_id" in fr else fr.iloc[:0]
        fig, axes = plt.subplots(1, 2, figsize=(DOUBLE_COLUMN_IN, 3.2), gridspec_kw={"width_ratios": [1, 1.4]})
        if not tendon_compliance(axes, case):
            plt.close(fig)
            return []
        fig.suptitle(f"{prob}: {task[3].split('/')[1]} with compliant tendons against rigid ones", fontsize="medium")
        fig.tight_layout()
    else:
        raise ValueError(f"unknown figure kind {kind!r}")
    return save(fig, out, stem, pdf, record=record)

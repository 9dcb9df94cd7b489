"""``python -m bench paper``: the note's Figs. 2-4 and results table, on our model.

Runs the salute with ``pinv`` in the tracking loop: instantaneous and interval
accelerations, each with and without on-line correction, and writes to ``OUT``:
``fig2_trajectories``, ``fig3_rms_error``, ``fig4_stresses`` (PNG and PDF) and
``table.csv`` / ``table.md``, and a sweep over Z (``z_sweep.csv`` / ``.md``).
"""

from __future__ import annotations

import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from bench import plots  # noqa: E402
from problems.registry import get_problem  # noqa: E402
from solvers.kernels.pinv import PinvSolver  # noqa: E402
from solvers.trajectory.tracking import TrackingSettings, track  # noqa: E402

VARIANTS = [("instantaneous", True), ("instantaneous", False), ("interval", True), ("interval", False)]


#: The committed reproduction (``python -m bench paper --update-committed`` refreshes it).
COMMITTED = Path("results/paper")


def paper(out: Path) -> pd.DataFrame:
    out.mkdir(parents=True, exist_ok=True)
    prob = get_problem("salute")
    motion, dofs = prob.motion, prob.model.data.coordinates
    rows, runs = [], {}
    for mode, corr in VARIANTS:
        t0 = time.perf_counter()
        res = track(prob.model, motion, PinvSolver(), TrackingSettings(correction=corr, accelerations=mode))
        wall = time.perf_counter() - t0
        err = res.error_deg(motion)
        runs[(mode, corr)] = res
        row = {"accelerations": mode, "correction": corr, "frames_done": res.frames_done,
               "runtime_s": wall}
        for j, d in enumerate(dofs):
            row[f"rms_{d}_deg"] = float(np.sqrt(np.nanmean(err[:, j] ** 2)))
            row[f"max_{d}_deg"] = float(np.nanmax(np.abs(err[:, j])))
        row["final_rms_error_deg"] = float(np.sqrt(np.nanmean(err[res.frames_done - 1] ** 2)))
        elim = np.array([len(i.get("eliminated", [])) for i in res.info[: res.frames_done]])
        row["eliminated_fraction_mean"] = float(elim.mean() / prob.model.data.n_muscles)
        row["saturated_max"] = int(max(len(i.get("saturated", [])) for i in res.info[: res.frames_done]))
        row["activation_over_1_frames"] = int(np.sum(np.nanmax(res.activation, axis=1) > 1))
        rows.append(row)
    table = pd.DataFrame(rows)
    table.to_csv(out / "table.csv", index=False, float_format="%.6g")
    (out / "table.md").write_text(_markdown(table))
    sweep = z_sweep(prob)
    sweep.to_csv(out / "z_sweep.csv", index=False, float_format="%.6g")
    (out / "z_sweep.md").write_text(_markdown(sweep))

    with plt.rc_context(plots.PAPER_STYLE):  # a journal's text sizes at its column widths
        _figures(out, prob, motion, runs, dofs)
    from bench.harness.provenance import write_record_json

    write_record_json(out / "record.json", {"study": "paper"}, say=False)  # the machine docs/paper.md names
    print(_markdown(table))
    return table


def _figures(out: Path, prob, motion, runs: dict, dofs) -> None:
    best = runs[("interval", True)]
    fig, ax = plt.subplots(figsize=(plots.SINGLE_COLUMN_IN, 2.6))
    plots.trajectories(ax, motion.t_s, np.degrees(motion.q_rad), np.degrees(best.q_rad), dofs)
    ax.set_title("Fig. 2 analogue: salute, pinv (interval, corrected)")
    plots.save(fig, out, "fig2_trajectories", pdf="all")  # a paper takes PDFs

    fig, ax = plt.subplots(figsize=(plots.SINGLE_COLUMN_IN, 2.6))
    for (mode, corr), res in runs.items():
        rms = np.sqrt(np.nanmean(res.error_deg(motion) ** 2, axis=1))
        ax.plot(motion.t_s, rms, label=f"{mode}, correction {'on' if corr else 'off'}")
    ax.axhline(0.25, color="k", ls=":", lw=0.8, label="note: 0.25 deg")
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("RMS error over the 5 DOF (deg)")
    ax.legend()
    ax.set_title("Fig. 3 analogue")
    plots.save(fig, out, "fig3_rms_error", pdf="all")

    data = prob.model.data
    long = pd.DataFrame({"t_s": np.repeat(motion.t_s, data.n_muscles),
                         "muscle": np.tile(np.array(data.muscle_names), motion.n_frames),
                         "stress_Ncm2": best.sigma_Ncm2.ravel()})
    fig, ax = plt.subplots(figsize=(plots.DOUBLE_COLUMN_IN, 3.0))
    plots.stresses(ax, long, dict(zip(data.muscle_names, data.pcsa_cm2)), data.max_stress_Ncm2)
    ax.set_title("Fig. 4 analogue: pinv stresses (interval, with correction)")
    plots.save(fig, out, "fig4_stresses", pdf="all")


def z_sweep(prob, values=(10.0, 100.0, 1e3, 1e4, 1e6, np.inf)) -> pd.DataFrame:
    """How pinv's open-loop answer on the salute depends on Z (Z = inf: hard removal)."""
    from bench.harness.settings import default_settings
    from problems.frames import motion_frames
    from solvers.base import certify
    from solvers.kernels.qp import QPSolver
    from solvers.registry import get_method

    fs = motion_frames(prob.model, prob.motion)
    # the one certificate: pinv's own tolerances, as bench all applies them (bound tolerance max(1e-6, |xi|))
    tol = get_method("pinv").tolerances("numba", default_settings())
    opt = np.sum(QPSolver(True).solve_frames(fs.A, fs.b, fs.lb, fs.ub).sigma_Ncm2 ** 2, axis=1)
    hard = PinvSolver(Z=np.inf).solve_frames(fs.A, fs.b, fs.lb, fs.ub).sigma_Ncm2
    rows = []
    for z in values:
        sol = PinvSolver(Z=z).solve_frames(fs.A, fs.b, fs.lb, fs.ub)
        claimed = np.array([s.value == "solved" for s in sol.status])
        # Solved = our certificate passed, as in bench all (the method's own claim is its own column)
        _, _, ok = certify(fs.A, fs.b, fs.lb, fs.ub, np.nan_to_num(sol.sigma_Ncm2), tol)
        ok &= np.isfinite(sol.sigma_Ncm2).all(axis=1)
        cost = np.sum(np.maximum(sol.sigma_Ncm2, 0) ** 2, axis=1)
        gap = 100 * (cost[ok] - opt[ok]) / opt[ok]
        both = ok & np.isfinite(hard).all(axis=1)
        rows.append({"Z": z, "frames_solved": int(ok.sum()), "frames_claimed": int(claimed.sum()),
                     "frames_rank_deficient": int(sum(s.value == "rank_deficient" for s in sol.status)),
                     "eliminated_mean": float(np.mean([len(i["eliminated"]) for i in sol.info])),
                     # per frame, on the sum of squares itself (summary.csv's gap_p2_pct is on
                     # the mean of C = (sum sigma^2)^(1/2): another quantity, so another name)
                     "gap_sum_sq_frame_mean_pct": float(gap.mean()), "gap_sum_sq_frame_max_pct": float(gap.max()),
                     "min_stress_Ncm2": float(np.nanmin(sol.sigma_Ncm2)),
                     "max_diff_to_hard_removal_Ncm2": float(np.abs(sol.sigma_Ncm2[both] - hard[both]).max())})
    return pd.DataFrame(rows)


def _markdown(df: pd.DataFrame) -> str:
    cols = list(df.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in df.itertuples(index=False):
        lines.append("| " + " | ".join(f"{v:.3g}" if isinstance(v, float) else str(v) for v in r) + " |")
    return "\n".join(lines) + "\n"

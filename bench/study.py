"""``python -m bench studies``: the studies that test the note's claims, each a sweep spec in
``bench/studies/``, run on the sweep engine, then read: every number in a study's
``reading.md`` is computed here from its results (nothing typed in).

* ``p_criterion``: does p = 2 predict the active muscles that other exponents give?
* ``pinv_departure``: where does the note's method depart from the exact optimum (load, speed,
  noise, strength), and on which frames?
* ``z_and_xi``: how the answer depends on Z and xi, with the conditioning of A_s A_s^T.
* performance profiles (Dolan-More) of time and cost over the departure study's cases.

Each study writes ``OUT/<study>/`` (the sweep's results store, ``summary.csv``, plots) and
``OUT/<study>/reading.md``; ``OUT/README.md`` lists them.
"""

from __future__ import annotations

import functools
import time
from pathlib import Path

import numpy as np
import pandas as pd

STUDIES = ("p_criterion", "pinv_departure", "z_and_xi")
#: The committed results (``python -m bench studies --update-committed``).
COMMITTED = Path("results/studies")


def run_study(name: str, out: Path, engine, settings: dict, problems: list[str] | None = None) -> pd.DataFrame:
    from bench.harness import run_cases
    from bench.report import read_summary
    from bench.sweep import expand, load_spec, spec_path, spec_problem_files, write_plots

    path = spec_path(name)
    spec = load_spec(path)
    settings = settings.with_overrides({"problem_files": spec_problem_files(spec, path, problems)})
    cases = expand(spec, settings, problems)
    run_cases(cases, out, settings, resume=False, write_stresses=True, progress=True, engine=engine)
    summary = read_summary(out)
    write_plots(out, summary, spec.get("sweep", {}).get("plots", []))
    return summary


@functools.lru_cache(maxsize=256)
def _case_stresses(out: Path, case_id: str):
    """A stored case's muscle names, stresses (F, m), certified frames (F,) and times (F,),
    read once per case for all the readings."""
    from bench.store import Store

    frames = Store(out).case_frames(case_id)
    cols = [c for c in frames.columns if c.startswith("stress_") and c.endswith("_Ncm2")]
    return ([c[len("stress_"):-len("_Ncm2")] for c in cols], frames[cols].to_numpy(dtype=float),
            (frames["status"] == "solved").to_numpy(), frames["t_s"].to_numpy())


@functools.lru_cache(maxsize=64)
def _muscle_floor(out: Path, case_id: str) -> np.ndarray | float:
    """The muscles' lower bounds (F, m) on the case's problem (0 on the built-in arm; min_control
    times sigma_max on OpenSim models), from the problem the run's manifest describes."""
    from bench.cases import Case, case_problem
    from bench.output import read_manifest
    from bench.settings import Settings

    man = read_manifest(out)
    case = Case.parse(case_id)
    settings = case.settings(Settings.from_dict(man["settings"])) if man.get("settings") else case.settings(
        Settings())
    lb = case_problem(case, settings, {}).frames().lb
    return lb[:, : len(_case_stresses(out, case_id)[0])]


def _active_sets(out: Path, case_id: str, threshold: float):
    """(F, m) booleans: muscles more than the active threshold above their lower bound per frame
    (the summary's definition of active; from the store), the muscle names, and which frames the
    certificate accepted."""
    names, stress, solved, _ = _case_stresses(out, case_id)
    floor = _muscle_floor(out, case_id)
    if np.shape(floor) != stress.shape:  # frames the method built itself (not the problem's): lb as the problem's
        floor = np.broadcast_to(np.min(floor, axis=0), stress.shape) if np.ndim(floor) == 2 else 0.0
    return stress > floor + threshold, names, solved


def _fmt(v, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return f"{v:.{digits}g}"


def _stresses(out: Path, case_id: str) -> np.ndarray:
    return _case_stresses(out, case_id)[1]


def _best_per_p(g: pd.DataFrame) -> pd.DataFrame:
    """Per p, the backend's row with the most certified frames (the first listed on a tie)."""
    order = g.assign(_rank=-g["frames_solved"].fillna(-1)).sort_values(["p", "_rank"], kind="stable")
    return order.groupby("p", sort=True).head(1).drop(columns="_rank")


def _agreement(out: Path, g: pd.DataFrame, p: float) -> float | None:
    """Largest |sigma difference| (N/cm^2) between the backends at this p, on frames all certified."""
    rows = g[(g["p"] == p) & g["status"].isin(["ok", "partial"])]
    if len(rows) < 2:
        return None
    runs = [(_stresses(out, cid), _active_sets(out, cid, 0.0)[2]) for cid in rows["case_id"]]
    both = np.logical_and.reduce([ok for _, ok in runs])
    if not both.any():
        return None
    return float(max(np.abs(s[both] - runs[0][0][both]).max() for s, _ in runs[1:]))


def _max_stress_Ncm2() -> float:
    from problems.model_data import load_model_data

    return load_model_data().max_stress_Ncm2


def read_p(out: Path, summary: pd.DataFrame, threshold: float) -> list[str]:
    rows = summary[summary["solver"] == "nlp_p"].copy()
    rows["p"] = rows["param_criterion.p"].astype(float)
    backends = ", ".join(dict.fromkeys(rows["backend"]))
    lines = ["# Does p = 2 predict the active muscles? (`p_criterion`)", "",
             f"Active: stress above {threshold:.4g} N/cm² ({100 * threshold / _max_stress_Ncm2():.3g} % of the "
             f"model's σ_max). Every exponent solved exactly by "
             f"nlp_p with each backend ({backends}); per problem and p the table reads the backend with the "
             "most certified frames, and only on certified frames. *Backends agree*: the largest stress "
             "difference between the backends on the frames both certified. *C_p*: eq. (1), (Σ|σ|^p)^(1/p), "
             "over the muscles, mean over certified frames.", "",
             "| problem | p | backend | status | certified frames (per backend) | backends agree (N/cm²) "
             "| C_p (mean, N/cm²) | active (mean) | muscles that differ from p = 2, per frame (mean) "
             "| frames with a different active set | muscles most often added or dropped |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    headline = []
    for prob, g in rows.groupby("problem", sort=False):
        best = _best_per_p(g)
        base = best[best["p"] == 2.0]
        if base.empty:
            continue
        ref, names, ref_ok = _active_sets(out, base["case_id"].iloc[0], threshold)
        for r in best.itertuples():
            sets, _, solved = _active_sets(out, r.case_id, threshold)
            ok = solved & ref_ok
            diff = (sets != ref)[ok]
            changed = diff.any(axis=1)
            counts = diff.sum(axis=0)
            top = ", ".join(f"{names[j]} ({int(counts[j])})" for j in np.argsort(-counts)[:3] if counts[j] > 0)
            per_backend = ", ".join(f"{b.backend} {int(b.frames_solved) if b.frames_solved == b.frames_solved else 0}"
                                    for b in g[g["p"] == r.p].itertuples())
            stress = _stresses(out, r.case_id)[solved]  # its own criterion, eq. (1), on certified frames
            c_p = float(np.mean(np.sum(np.abs(stress) ** r.p, axis=1) ** (1.0 / r.p))) if len(stress) else None
            lines.append(f"| {prob} | {r.p:g} | {r.backend} | {r.status} | {int(r.frames_solved)}/{int(r.frames)} "
                         f"({per_backend}) | {_fmt(_agreement(out, g, r.p), 2)} | {_fmt(c_p)} | "
                         f"{_fmt(r.active_mean)} | {_fmt(diff.sum(axis=1).mean())} | "
                         f"{int(changed.sum())} / {int(ok.sum())} | {top or '-'} |")
            if prob == "salute":
                headline.append((r.p, r.active_mean, diff.sum(axis=1).mean()))
    lines.append("")
    if headline:
        by_p = {p: (a, d) for p, a, d in headline}
        if 2.0 in by_p and 3.0 in by_p and 4.0 in by_p:
            lines.append(f"**Reading.** On the salute p = 2 activates {_fmt(by_p[2.0][0])} muscles on average, "
                         f"p = 3 {_fmt(by_p[3.0][0])}, p = 4 {_fmt(by_p[4.0][0])}; per frame the active set of p = 3 "
                         f"differs from p = 2's by {_fmt(by_p[3.0][1])} muscles, p = 4's by {_fmt(by_p[4.0][1])}.")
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
    best = _best_per_p(g)
    fig, ax = plt.subplots(figsize=(10, 4))
    names = None
    for r in best.itertuples():
        frames = _stresses_at(out, r.case_id, t_s)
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


def _stresses_at(out: Path, case_id: str, t_s: float):
    """(muscle names, stresses) of a case at the frame nearest ``t_s``, or None if not certified there."""
    names, stress, solved, t = _case_stresses(out, case_id)
    k = int(np.argmin(np.abs(t - t_s)))
    return (names, stress[k]) if solved[k] else None


def read_departure(out: Path, summary: pd.DataFrame, threshold: float) -> list[str]:
    from bench.store import Store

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
            a, _, a_ok = _active_sets(out, r["case_id"], threshold)
            b, names, b_ok = _active_sets(out, exact_by[key]["case_id"], threshold)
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
        lines.append(f"| {short(name)} | {value} | {r['status']} | {_fmt(r['gap_p2_pct'])} | "
                     f"{_fmt(worst_frame)} | {int(over) if pd.notna(over) else '-'} | {_fmt(disagreement)} |")
    lines.append("")
    if worst[0] is not None:
        dropped, added, act = worst[2]
        lines.append(f"**Worst frame:** {worst[0]}: {_fmt(worst[1])} % above the optimum; the optimum uses "
                     f"{', '.join(dropped) or 'no muscle'} that pinv eliminated, pinv uses "
                     f"{', '.join(added) or 'no muscle'} that the optimum leaves at rest; pinv's largest "
                     f"activation there {_fmt(act)}.")
        lines.append("")
    lines += [f"![gap vs {short(p)}](sweep_gap_p2_pct_vs_problem_{short(p)}.png)" for p in params] + [""]
    return lines


def _pinv_conditioning(problem_name: str, z: float, xi: float) -> tuple[float, float]:
    """Median and largest condition number of A_s A_s^T at pinv's final column scaling."""
    from problems.registry import get_problem
    from solvers.pinv import PinvSolver

    fs = get_problem(problem_name).frames()
    sol = PinvSolver(backend="numpy", Z=z, xi_Ncm2=xi).solve_frames(fs.A, fs.b, fs.lb, fs.ub)
    scale = np.ones(fs.ub.shape)
    for f, info in enumerate(sol.info):
        for j in info["eliminated"]:
            scale[f, j] /= z
    a_s = fs.A * scale[:, None, :]
    cond = np.linalg.cond(a_s @ a_s.transpose(0, 2, 1))
    return float(np.median(cond)), float(np.max(cond))


def read_z(out: Path, summary: pd.DataFrame) -> list[str]:
    pinv = summary[summary["solver"] == "pinv"].copy()
    pinv["Z"] = pinv["param_pinv.Z"].astype(float)
    pinv["xi"] = pinv["param_pinv.xi_Ncm2"].astype(float)
    lines = ["# Z and ξ (`z_and_xi`)", "",
             "pinv[numba] on the desired frames; cond = condition number of A_s A_sᵀ at pinv's final scaling "
             "(ξ = −0.01, numpy backend, median / largest over the frames).", "",
             "| problem | Z | ξ (N/cm²) | status | certified | uncertified (claimed solved) | gap p=2 (%) | "
             "cond median | cond max |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in pinv.sort_values(["problem", "Z", "xi"]).itertuples():
        cmed, cmax = _pinv_conditioning(r.problem, r.Z, r.xi) if r.xi == -0.01 else (np.nan, np.nan)
        lines.append(f"| {r.problem} | {r.Z:g} | {r.xi:g} | {r.status} | {int(r.frames_solved)}/{int(r.frames)} | "
                     f"{int(r.frames_uncertified)} | {_fmt(r.gap_p2_pct)} | {_fmt(cmed)} | {_fmt(cmax)} |")
    ok = pinv[(pinv["problem"] == "salute") & (pinv["xi"] == -0.01)].sort_values("Z")
    lines.append("")
    if len(ok):
        steps = "; ".join(f"Z = {r.Z:g}: {_fmt(r.gap_p2_pct)} % ({int(r.frames_solved)}/{int(r.frames)} certified)"
                          for r in ok.itertuples())
        lines.append(f"**Reading.** On the salute with ξ = −0.01, pinv's gap to the exact optimum (over its "
                     f"certified frames) and how many frames pass: {steps}.")
        lines.append("")
    lines += ["![gap vs Z](sweep_gap_p2_pct_vs_pinv_Z.png)",
              "![certified frames vs Z](sweep_frames_solved_vs_pinv_Z.png)", ""]
    return lines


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


def studies(out: Path, names: tuple[str, ...] = STUDIES, jobs: int = 2, scheduler: str | None = None,
            problems: list[str] | None = None) -> Path:
    """Run and read the studies (``problems``: only these of each study's problems)."""
    from bench.engine import DaskEngine
    from bench.settings import default_settings

    settings = default_settings()
    threshold = settings.active_threshold_Ncm2
    out.mkdir(parents=True, exist_ok=True)
    index = ["# Studies (`python -m bench studies`)", ""]
    t_all = time.perf_counter()
    with DaskEngine(jobs=jobs, scheduler=scheduler) as engine:
        for name in names:
            t0 = time.perf_counter()
            folder = out / name
            summary = run_study(name, folder, engine, settings, problems)
            _case_stresses.cache_clear()  # the store was just (re)written
            params = [c for c in summary.columns if c.startswith("param_")]
            if name == "p_criterion":  # two exact backends of one criterion: time only
                lines = read_p(folder, summary, threshold)
                lines += [""] + performance_profiles(folder, summary, name, params, cost=None)
            elif name == "pinv_departure":
                lines = read_departure(folder, summary, threshold)
                lines += [""] + performance_profiles(folder, summary, name,
                                                     [c for c in params if c.startswith("param_problem.")])
            else:  # one method at many settings: no profile across methods to draw
                lines = read_z(folder, summary)
            (folder / "reading.md").write_text("\n".join(lines) + "\n")
            index.append(f"- [{name}]({name}/reading.md): {len(summary)} cases, {time.perf_counter() - t0:.0f} s")
    index += ["", f"All studies: {time.perf_counter() - t_all:.0f} s on {engine.describe()}.", ""]
    (out / "README.md").write_text("\n".join(index))
    return out

"""``python -m bench studies``: the studies that test the note's claims, each a sweep spec in
``bench/studies/``, run on the sweep engine, then read: every number in a study's
``reading.md`` is computed here from its results (nothing typed in).

* ``p_criterion``: does p = 2 predict the active muscles that other exponents give?
* ``pinv_departure``: where does the note's method depart from the exact optimum (load, speed,
  noise, strength), and on which frames?
* ``z_and_xi``: how the answer depends on Z and xi, with the conditioning of A_s A_s^T.
* ``emg_criterion``: which criterion (p, physiology, SO) agrees best with measured EMG on walk3d?
* ``knee_contact``: which criterion predicts the in-vivo knee contact force best (Grand Challenge patient 5)?
* performance profiles (Dolan-More) of time and cost over the departure study's cases.

Each study writes ``OUT/<study>/`` (the sweep's results store, ``summary.csv``, plots) and
``OUT/<study>/reading.md``; ``OUT/README.md`` lists them.
"""

from __future__ import annotations

import functools
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

if TYPE_CHECKING:  # for the hints: the modules import the settings where they use them
    from bench.harness.settings import Settings

STUDIES = ("p_criterion", "pinv_departure", "z_and_xi", "emg_criterion", "knee_contact")
#: The committed results (``python -m bench studies --update-committed``).
COMMITTED = Path("results/studies")


def run_study(name: str, out: Path, engine, settings: Settings,
              problems: list[str] | None = None) -> pd.DataFrame:
    from bench.harness.run import run_cases
    from bench.report import read_summary
    from bench.studies.sweep import expand, load_spec, spec_path, spec_problem_files, write_plots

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
    from bench.harness.store import Store

    frames = Store(out).case_frames(case_id)
    cols = [c for c in frames.columns if c.startswith("stress_") and c.endswith("_Ncm2")]
    return ([c[len("stress_"):-len("_Ncm2")] for c in cols], frames[cols].to_numpy(dtype=float),
            (frames["status"] == "solved").to_numpy(), frames["t_s"].to_numpy())


@functools.lru_cache(maxsize=64)
def _muscle_floor(out: Path, case_id: str) -> np.ndarray | float:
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


def _agreement(out: Path, g: pd.DataFrame, p: float) -> tuple[float | None, float | None, float | None]:
    """Largest |sigma difference| (N/cm^2) between the backends at this p, on frames all certified,
    that difference over the largest stress on those frames, and the largest relative difference of
    their costs sum |sigma|^p there (per frame, over the larger of the two)."""
    rows = g[(g["p"] == p) & g["status"].isin(["ok", "partial"])]
    if len(rows) < 2:
        return None, None, None
    runs = [(_stresses(out, cid), _active_sets(out, cid, 0.0)[2]) for cid in rows["case_id"]]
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


def _max_stress_Ncm2() -> float:
    from problems.arm.model_data import load_model_data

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
            kkt = "; ".join(f"{b['backend']} {_fmt(b.get('kkt_p_max'), 2)}, {_fmt(b.get('kkt_p_frames_over_1e-9'))}"
                            for b in g[g["p"] == r.p].to_dict("records"))
            stress = _stresses(out, r.case_id)[solved]  # its own criterion, eq. (1), on certified frames
            c_p = float(np.mean(np.sum(np.abs(stress) ** r.p, axis=1) ** (1.0 / r.p))) if len(stress) else None
            agree, agree_rel, cost_rel = _agreement(out, g, r.p)
            lines.append(f"| {prob} | {r.p:g} | {r.backend} | {r.status} | {int(r.frames_solved)}/{int(r.frames)} "
                         f"({per_backend}) | {_fmt(agree, 2)} | {_fmt(agree_rel, 2)} | {_fmt(cost_rel, 2)} | {kkt} "
                         f"| {_fmt(c_p)} | "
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
    from solvers.kernels.pinv import PinvSolver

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


#: Contact in the ground reactions: vertical force above this (N), the same as the contact force's foot-off.
from problems.opensim.contact import CONTACT_N  # noqa: E402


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


def _criterion(row) -> str:
    if row["solver"] == "nlp_p":
        return f"p = {float(row['param_criterion.p']):g}"
    if row["solver"] == "qp_joint_load":
        w = row.get("param_joint_load.weight")
        return f"p = 2 + {float(w) if w == w and w is not None else 0.0:g} |F/BW|²"
    return f"{row['solver']}[{row['backend']}]"


def emg_rows(summary: pd.DataFrame) -> pd.DataFrame:
    """Per problem and criterion, the row the reading uses: for each p the backend with more certified
    frames (the first listed on a tie); the other methods' rows that ran."""
    ran = summary[summary["status"].isin(["ok", "partial"]) & summary["emg_channels"].notna()].copy()
    ran["criterion"] = [_criterion(r) for _, r in ran.iterrows()]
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
            lines.append(f"| {r['criterion']} | {r['backend']} | {int(r['frames_solved'])} | {_fmt(r['emg_r_mean'])} "
                         f"| {_fmt(r['emg_r_best_mean'])} | {_fmt(r['emg_lag_ms_mean'])} | "
                         f"{_fmt(r['emg_onoff_mean'])} | {int(r['emg_silent_channels'])} |")
        best = g.loc[g["emg_r_best_mean"].idxmax()]
        onoff = g.loc[g["emg_onoff_mean"].idxmax()]
        lines += ["", f"Best overall by r_best: **{best['criterion']}** ({_fmt(best['emg_r_best_mean'])} at "
                      f"{_fmt(best['emg_lag_ms_mean'])} ms); by on/off agreement: **{onoff['criterion']}** "
                      f"({_fmt(onoff['emg_onoff_mean'])}).", ""]
        channels = emg_table(g)
        lines += ["| channel | muscles | best criterion (r_best) | its r_best | its lag (ms) | silent under |",
                  "|---|---|---|---|---|---|"]
        missed = []
        for channel, c in channels.groupby("channel", sort=False):
            heard = c[~c["silent"].astype(bool) & c["r_best"].notna()]
            silent = [_criterion(summary[summary["case_id"] == cid].iloc[0]) for cid in c[c["silent"].astype(bool)]
                      ["case_id"]]
            if heard.empty:
                lines.append(f"| {channel} | {c['muscles'].iloc[0]} | - | - | - | {', '.join(silent) or '-'} |")
                missed.append(channel)
                continue
            top = heard.loc[heard["r_best"].idxmax()]
            crit = _criterion(summary[summary["case_id"] == top["case_id"]].iloc[0])
            lines.append(f"| {channel} | {c['muscles'].iloc[0]} | {crit} | {_fmt(top['r_best'])} | "
                         f"{_fmt(top['lag_ms'])} | {', '.join(silent) or '-'} |")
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
    ran["criterion"] = [_criterion(r) for _, r in ran.iterrows()]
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
                         f"{_fmt(r['contact_rmse_BW'])} | {_fmt(r['contact_r'])} | {_fmt(r['contact_r2'])} | "
                         f"{_fmt(r['contact_peak_error_BW'])} | {_fmt(r['contact_peak_dt_s'])} | "
                         f"{_fmt(r['contact_peak_BW'])} | {_fmt(emg)} |")
        if len(fewer):
            lines += ["", "Scored on fewer implant samples (uncertified frames leave gaps that are not interpolated "
                          "across): " + ", ".join(f"{r['criterion']} ({int(r['contact_samples'])} of "
                                                  f"{int(g['contact_samples'].max())})" for _, r in fewer.iterrows())
                      + "."]
        best = g.loc[g["contact_rmse_BW"].idxmin()]
        best_r2 = g.loc[g["contact_r2"].idxmax()]
        lines += ["", f"Best by RMSE: **{best['criterion']}** ({_fmt(best['contact_rmse_BW'])} BW, R² "
                      f"{_fmt(best['contact_r2'])}); by R²: **{best_r2['criterion']}** "
                      f"({_fmt(best_r2['contact_r2'])}).", ""]
        contact = (files.get(problem) or {}).get("contact") or {}
        for what, rmse, r_pub, r2 in PUBLISHED.get(Path(contact.get("file", "")).name, []):
            lines.append(f"- {what} (reference values from SOURCES.md, not run here): RMSE {rmse:g} BW, r {r_pub:g}, "
                         f"R² {r2:g}; the best "
                         f"row here is {_fmt(abs(best['contact_rmse_BW'] - rmse), 2)} BW "
                         f"{'above' if best['contact_rmse_BW'] > rmse else 'below'} it.")
        so = g[g["solver"] == "opensim_so"]
        exact = g[g["solver"] == "so_criterion"]
        if len(so) and len(exact):
            lines.append("- OpenSim SO and SO's criterion solved exactly: knee RMSE "
                         f"{_fmt(so['contact_rmse_BW'].iloc[0])} and {_fmt(exact['contact_rmse_BW'].iloc[0])} BW.")
        heard = g[g["emg_r_mean"].notna()] if "emg_r_mean" in g else g.iloc[:0]
        if len(heard) >= 3:
            rank = heard[["contact_rmse_BW", "emg_r_mean"]].rank()
            rho = float(np.corrcoef(rank["contact_rmse_BW"], -rank["emg_r_mean"])[0, 1])
            verdict = ("alike" if rho >= 0.5 else "in opposite orders" if rho <= -0.5 else "neither alike nor "
                       "opposite")
            lines.append(f"- Knee force and EMG rank these {len(heard)} criteria {verdict}: Spearman's ρ "
                         f"{_fmt(rho)} between the order by knee RMSE (lowest first) and by EMG r (highest first).")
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
                      f"{_fmt(on['contact_rmse_BW'].iloc[0])} BW with it and {_fmt(zero['contact_rmse_BW'].iloc[0])} "
                      f"BW without (peak {_fmt(on['contact_peak_BW'].iloc[0])} against "
                      f"{_fmt(zero['contact_peak_BW'].iloc[0])} BW).", ""]
    if trials["_trial"].nunique() > 1:
        lines += [f"## Over the {trials['_trial'].nunique()} trials (mean ± SD)", "",
                  "Per variant of the problems (muscle physiology, activation floor) and criterion, over the trials "
                  "that ran it (n); the SD is the sample SD (n − 1).", "",
                  "| variant | criterion | n | RMSE (BW) | R² |", "|---|---|---|---|---|"]
        for (variant, crit), g in trials.groupby(["_variant", "criterion"], sort=False):
            rmse, r2 = g["contact_rmse_BW"].astype(float), g["contact_r2"].astype(float)
            sd = len(g) > 1  # one trial of this variant: no SD
            lines.append(f"| {variant} | {crit} | {g['_trial'].nunique()} | {_fmt(rmse.mean())}"
                         + (f" ± {_fmt(rmse.std())}" if sd else "") + f" | {_fmt(r2.mean())}"
                         + (f" ± {_fmt(r2.std())}" if sd else "") + " |")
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
        lines.append(f"| {r['w']:g} | {_fmt(knee.get('mean_BW'))} | {_fmt(knee.get('peak_BW'))} | "
                     f"{_fmt(r['contact_rmse_BW'])} | {_fmt(r['contact_r2'])} | "
                     f"{_fmt(r.get('gap_p2_muscles_only_pct'))} | {_fmt(emg)} | "
                     f"{_fmt(r.get('kkt_joint_load_max'), 2)} |")
    best = rows.loc[rows["contact_rmse_BW"].idxmin()]
    lines += ["", f"The knee RMSE is least at w = {best['w']:g} ({_fmt(best['contact_rmse_BW'])} BW; w = 0: "
                  f"{_fmt(base['contact_rmse_BW'])} BW). That w is chosen on the same implant data it is scored on: "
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


def studies(out: Path, names: tuple[str, ...] = STUDIES, jobs: int = 2, scheduler: str | None = None,
            problems: list[str] | None = None) -> Path:
    """Run and read the studies (``problems``: only these of each study's problems)."""
    from bench.harness.engine import DaskEngine
    from bench.harness.settings import default_settings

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
            elif name == "emg_criterion":
                lines = read_emg(folder, summary)
            elif name == "knee_contact":
                lines = read_knee(folder, summary)
            else:  # one method at many settings: no profile across methods to draw
                lines = read_z(folder, summary)
            (folder / "reading.md").write_text("\n".join(lines) + "\n")
            index.append(f"- [{name}]({name}/reading.md): {len(summary)} cases, {time.perf_counter() - t0:.0f} s")
    index += ["", f"These: {time.perf_counter() - t_all:.0f} s on {engine.describe()}.", ""]
    readme = out / "README.md"
    if readme.is_file():  # the studies not run now keep their lines
        kept = [ln for ln in readme.read_text().splitlines()
                if ln.startswith("- [") and ln[3:].split("]")[0] in STUDIES and ln[3:].split("]")[0] not in names]
        index[2:2] = kept
    readme.write_text("\n".join(index))
    return out

"""``python -m bench scale``: how every per-frame method's cost grows with the problem.

Three sweeps on random feasible frames built like ours (:mod:`problems.random_frames`):
muscles ``m`` (n = 5), degrees of freedom ``n`` (m = 120), and frames ``F`` (5 x 30, the
batched kernels only, up to 10^6 frames generated and solved in chunks so that memory stays
bounded); a fourth on frames shaped like gait models with reserves (``gait_frames``: unbounded
actuator columns, column scales spread over 1e4, lb != 0) from gait10dof18musc's 10 x 28 to
40 x 120, with each method's time per frame against DAQP's at the same size; a fifth on actuator-heavy
frames (``actuator_frames``: residuals and reserves shaped like the 3-D running model's); plus every real
problem the suite has, at its own size.  Each point is one timed
call of the method's ``solve_frames`` on all its frames *plus our certificate* on the answer
(generation and the solver's setup/compilation excluded; a two-frame warm-up runs first).  A
backend stops at the first size over the time budget, and a point whose time, extrapolated
from the previous one, would exceed three budgets is not started; both are rows saying so.
Log-log slopes are fitted per method and sweep.  Writes ``scale.csv``, ``slopes.csv``,
``summary.md`` and ``time_vs_{m,n,F}.png`` to the output folder.
"""

from __future__ import annotations

import resource
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from problems.random_frames import actuator_frames, gait_frames, random_frames
from solvers.base import certify

#: Batched kernels: the F sweep goes up to 10^6 frames for these.
BATCHED = (("pinv", "numba"), ("qp_bounded", "dual_newton"), ("nlp_p3", "dual_newton"),
           ("pinv", "numpy"), ("qp_bounded", "dual_newton_numpy"), ("nlp_p3", "dual_newton_numpy"))
M_SWEEP = (6, 10, 20, 30, 50, 100, 200, 300)  # n = 5
N_SWEEP = (2, 3, 5, 8, 12, 20, 30, 40)
N_SWEEP_M = 120
F_SWEEP = (100, 1_000, 10_000, 100_000, 1_000_000)
SIZE_FRAMES = 200  # frames per point of the m and n sweeps
#: (n, m) of the gait-shaped sweep: gait10dof18musc's size up to full-body sizes (m counts actuators).
GAIT_SWEEP = ((10, 28), (15, 50), (23, 100), (30, 110), (40, 120))
#: The gait sweep's goal: the exact p = 2 kernel's time per frame against DAQP's at this size.
GAIT_GOAL_SIZE, GAIT_GOAL_RATIO = (23, 100), 0.3
#: (n, m) of the actuator-heavy sweep (``actuator_frames``: residuals and a reserve on every joint, columns
#: 1e2-1e4 apart, unbounded, crossing zero, muscles near capacity); 23 x 121 is the 3-D running model's size.
ACTUATOR_SWEEP = ((10, 44), (23, 121))
#: Its goals at that size (issue 41): exact p = 2 and exact p = 3 against DAQP's p = 2, every frame certified.
ACTUATOR_GOAL_SIZE = (23, 121)
ACTUATOR_GOALS = {"qp_bounded": 0.3, "nlp_p3": 1.0}
CHUNK = 100_000  # frames generated and solved at a time
#: The committed results (``python -m bench scale --update-committed``).
COMMITTED = Path("results/scale")


@dataclass(frozen=True)
class Plan:
    m_sweep: tuple = M_SWEEP
    n_sweep: tuple = N_SWEEP
    f_sweep: tuple = F_SWEEP
    gait_sweep: tuple = GAIT_SWEEP
    actuator_sweep: tuple = ACTUATOR_SWEEP
    size_frames: int = SIZE_FRAMES
    budget_s: float = 10.0


QUICK = Plan(m_sweep=(6, 30), n_sweep=(2, 5), f_sweep=(100, 1000), gait_sweep=((10, 28), (23, 100)),
             actuator_sweep=((23, 121),), size_frames=20, budget_s=5.0)


def per_frame_methods(include_slow: bool = True) -> list[tuple[str, str]]:
    """(method, backend) of every per-frame method but those that run another's solver code
    (``same_kernel_as``: qp_nonneg runs qp_bounded's)."""
    from solvers.method import PerFrameMethod
    from solvers.registry import methods

    out = []
    for name, method in methods().items():
        if not isinstance(method, PerFrameMethod) or method.same_kernel_as:
            continue
        for backend in method.backends:
            if method.unavailable(backend):  # not installed here
                continue
            if include_slow or (name, backend) in BATCHED:
                out.append((name, backend))
    return out


def _solver(name: str, backend: str):
    """(solver or None for DAQP called directly, the method's certificate tolerances)."""
    from bench.harness.cases import make_solver
    from bench.harness.settings import default_settings
    from solvers.base import TOLERANCES
    from solvers.registry import get_method

    if name == "daqp_direct":
        return None, TOLERANCES
    return make_solver(name, backend), get_method(name).tolerances(backend, default_settings())


#: A warm-up (2 frames, after the method's set-up) within this many seconds never stops a sweep, whatever its
#: budget (a tiny budget in a test; loading a cache on first use).
WARM_UP_FLOOR_S = 1.0


class OverBudget(Exception):
    """A point not timed: the method's warm-up alone took longer than the sweep's budget."""


def _time_point(name: str, backend: str, n: int, m: int, frames: int, seed: int, make=random_frames,
                budget_s: float | None = None) -> dict:
    """Solve ``frames`` frames of size n x m from ``make`` (in chunks), certificate included; returns a row.
    :class:`OverBudget` where the warm-up on 2 frames (after the set-up, untimed) took more than ``budget_s`` (a
    backend that hangs on this shape would otherwise hold the sweep for every frame's time limit)."""
    from bench.studies.perf import daqp_direct

    solver, tol = _solver(name, backend)
    warm = make(n, m, 2, seed=seed + 1)
    if solver is not None:
        solver.setup(n, m)  # numba's compiles (20-40 s from a cold cache) are set-up: never against the budget
    t0 = time.perf_counter()
    if solver is not None:
        solver.solve_frames(warm.A, warm.b, warm.lb, warm.ub)
    else:
        daqp_direct(warm.A, warm.b, warm.lb, warm.ub)
    warm_s = time.perf_counter() - t0
    if budget_s is not None and warm_s > max(budget_s, WARM_UP_FLOOR_S):
        raise OverBudget(f"its warm-up on 2 frames took {warm_s:.3g} s > budget "
                         f"{max(budget_s, WARM_UP_FLOOR_S):g} s")
    total, certified = 0.0, 0
    for start in range(0, frames, CHUNK):
        chunk = make(n, m, min(CHUNK, frames - start), seed=seed, start=start)
        t0 = time.perf_counter()
        if solver is not None:
            sigma = solver.solve_frames(chunk.A, chunk.b, chunk.lb, chunk.ub).sigma_Ncm2
        else:
            sigma = daqp_direct(chunk.A, chunk.b, chunk.lb, chunk.ub)
        ok = certify(chunk.A, chunk.b, chunk.lb, chunk.ub, np.nan_to_num(sigma), tol)[2]
        ok &= np.isfinite(sigma).all(axis=1)
        total += time.perf_counter() - t0
        certified += int(ok.sum())
        del chunk
    return {"time_s": total, "time_per_frame_s": total / frames, "frames_certified": certified}


def _sweep(label: str, axis: str, points: list[tuple[int, int, int]], methods: list[tuple[str, str]],
           budget_s: float, progress, make=random_frames) -> list[dict]:
    rows = []
    for name, backend in methods:
        stopped, last = "", None
        for n, m, frames in points:
            x = {"n": n, "m": m, "F": frames}[axis]
            row = {"sweep": label, "axis": axis, "method": name, "backend": backend, "n": n, "m": m,
                   "F": frames, "x": x}
            if stopped:
                rows.append({**row, "status": "not run", "note": stopped})
                continue
            if last is not None:
                growth = max(1.0, (n * m * frames) / (last[1] * last[2] * last[3]))
                estimate = last[0] * growth
                if estimate > 3 * budget_s:
                    stopped = f"estimated {estimate:.3g} s from the previous size > 3 x budget {budget_s:g} s"
                    rows.append({**row, "status": "not run", "note": stopped})
                    continue
            progress(f"{label}: {name}[{backend}] n={n} m={m} F={frames}")
            try:
                result = _time_point(name, backend, n, m, frames, seed=17 + n * 1000 + m, make=make,
                                     budget_s=budget_s)
            except OverBudget as exc:
                stopped = str(exc)
                rows.append({**row, "status": "not run", "note": stopped})
                continue
            except Exception as exc:  # a backend that cannot do a size is a row, not a dead run
                rows.append({**row, "status": "error", "note": f"{type(exc).__name__}: {exc}"[:200]})
                stopped = "an earlier size failed"
                continue
            status = "ok" if result["frames_certified"] == frames else "uncertified frames"
            rows.append({**row, **result, "status": status, "note": ""})
            last = (result["time_s"], n, m, frames)
            if result["time_s"] > budget_s:
                stopped = f"the previous size took {result['time_s']:.3g} s > budget {budget_s:g} s"
    return rows


def _zero_lb_only(name: str, backend: str) -> bool:
    """A method that requires lower bounds 0 (pinv: ``Method.requires``) cannot run the gait-shaped frames (lb =
    1 % of ub)."""
    from problems.protocol import ZERO_LOWER_BOUNDS
    from solvers.registry import get_method

    return name != "daqp_direct" and ZERO_LOWER_BOUNDS in get_method(name).requires("open_loop", backend)


def gait_ratios(df: pd.DataFrame, sweep: str = "gait") -> pd.DataFrame:
    """Per gait-shaped (or ``sweep``'s) size and method: time per frame, certified share and the ratio to DAQP's
    time per frame at the same size (counted on all frames: DAQP certifies them all here)."""
    g = df[(df["sweep"] == sweep) & df["time_per_frame_s"].notna()].copy()
    if g.empty:
        return g
    daqp = g[g["method"] == "daqp_direct"].set_index(["n", "m"])["time_per_frame_s"]
    g["ratio_to_daqp"] = [r.time_per_frame_s / daqp.get((r.n, r.m), np.nan) for r in g.itertuples()]
    g["certified_share"] = g["frames_certified"] / g["F"]
    return g[["n", "m", "method", "backend", "time_per_frame_s", "certified_share", "ratio_to_daqp"]]


def _real_rows(methods: list[tuple[str, str]], progress) -> list[dict]:
    """Every real problem (its desired frames) at its own size, for every method."""
    from bench.harness.cases import Case, skip_reason
    from problems.registry import get_problem, problem_names
    from solvers.registry import get_method

    rows = []
    for pname in problem_names():
        problem = get_problem(pname)
        fs = problem.frames()
        frames, n, m = fs.A.shape
        for name, backend in methods:
            progress(f"real: {pname} {name}[{backend}]")
            solver, tol = _solver(name, backend)
            why = skip_reason(get_method(name), problem, Case(pname, name, backend, "open_loop"))
            if why:  # the harness's one rule, as a case of bench run would be skipped
                rows.append({"sweep": "real", "axis": "problem", "method": name, "backend": backend, "n": n,
                             "m": m, "F": frames, "x": pname, "status": "not run", "note": why})
                continue
            solver.setup(n, m)
            solver.solve_frames(fs.A[:2], fs.b[:2], fs.lb[:2], fs.ub[:2])
            t0 = time.perf_counter()
            sigma = solver.solve_frames(fs.A, fs.b, fs.lb, fs.ub).sigma_Ncm2
            ok = certify(fs.A, fs.b, fs.lb, fs.ub, np.nan_to_num(sigma), tol)[2] & np.isfinite(sigma).all(axis=1)
            total = time.perf_counter() - t0
            rows.append({"sweep": "real", "axis": "problem", "method": name, "backend": backend, "n": n, "m": m,
                         "F": frames, "x": pname, "time_s": total, "time_per_frame_s": total / frames,
                         "frames_certified": int(ok.sum()), "status": "ok" if ok.all() else "uncertified frames",
                         "note": ""})
    return rows


def slopes(df: pd.DataFrame) -> pd.DataFrame:
    """Least-squares slope of log(time) against log(size) per sweep and method (3+ points)."""
    out = []
    timed = df[(df["sweep"] != "real") & df["time_s"].notna()]
    for (sweep, axis, method, backend), g in timed.groupby(["sweep", "axis", "method", "backend"], sort=False):
        g = g[g["time_s"] > 0]
        if len(g) < 3:
            continue
        x = np.log(g["x"].astype(float).to_numpy())
        y = np.log(g["time_s"].to_numpy())
        slope = float(np.polyfit(x, y, 1)[0])
        out.append({"sweep": sweep, "axis": axis, "method": method, "backend": backend, "points": len(g),
                    "slope": slope, "x_min": int(g["x"].min()), "x_max": int(g["x"].max())})
    return pd.DataFrame(out)


#: A batched method's total time should grow about linearly with the frames: the slope's band.
LINEAR_IN_FRAMES = (0.3, 1.7)


def not_linear_in_frames(sl: pd.DataFrame) -> pd.DataFrame:
    """The frames sweep's slopes outside :data:`LINEAR_IN_FRAMES` (the check ``bench scale`` makes
    and exits 1 on; it was a unit test's, which a busy machine made fail)."""
    lo, hi = LINEAR_IN_FRAMES
    if sl.empty:
        return sl
    frames = sl[sl["axis"] == "F"]
    return frames[(frames["slope"] < lo) | (frames["slope"] > hi)]


def plot_sweep(ax, df: pd.DataFrame, axis: str, per_frame: bool = True) -> None:
    """Time (per frame, or total) against one size, one line per method[backend]."""
    col = "time_per_frame_s" if per_frame else "time_s"
    sub = df[(df["axis"] == axis) & df[col].notna()]
    for (method, backend), g in sub.groupby(["method", "backend"], sort=False):
        g = g.sort_values("x")
        ax.plot(g["x"].astype(float), g[col], marker="o", ms=3, lw=1, label=f"{method}[{backend}]")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel({"m": "muscles m (n = 5)", "n": f"DOF n (m = {N_SWEEP_M})", "F": "frames F (5 x 30)"}[axis])
    ax.set_ylabel("time per frame (s), certificate included" if per_frame else "total time (s)")
    ax.grid(True, which="both", lw=0.3, alpha=0.5)
    if len(sub):
        ax.legend(fontsize=6, ncol=2, loc="best")


def scale(out: Path, plan: Plan = Plan(), include_slow: bool = True, verbose: bool = True) -> pd.DataFrame:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    log = (lambda msg: print(msg, flush=True)) if verbose else (lambda msg: None)
    methods = per_frame_methods(include_slow)
    everything = methods + [("daqp_direct", "C library")]
    batched = [mb for mb in everything if mb in BATCHED or mb[0] == "daqp_direct"]
    t0 = time.perf_counter()
    rows = []
    rows += _sweep("muscles", "m", [(5, m, plan.size_frames) for m in plan.m_sweep], everything, plan.budget_s, log)
    rows += _sweep("dof", "n", [(n, max(N_SWEEP_M, 2 * n), plan.size_frames) for n in plan.n_sweep], everything,
                   plan.budget_s, log)
    rows += _sweep("frames", "F", [(5, 30, f) for f in plan.f_sweep], batched, plan.budget_s, log)
    general_lb = [mb for mb in everything if not _zero_lb_only(*mb)]
    rows += _sweep("gait", "m", [(n, m, plan.size_frames) for n, m in plan.gait_sweep], general_lb, plan.budget_s,
                   log, make=gait_frames)
    rows += _sweep("actuators", "m", [(n, m, plan.size_frames) for n, m in plan.actuator_sweep], general_lb,
                   plan.budget_s, log, make=actuator_frames)
    rows += _real_rows(methods, log)
    df = pd.DataFrame(rows)
    df.to_csv(out / "scale.csv", index=False, float_format="%.6g")
    sl = slopes(df)
    sl.to_csv(out / "slopes.csv", index=False, float_format="%.4g")
    for axis in ("m", "n", "F"):
        fig, ax = plt.subplots(figsize=(7, 4.5))
        plot_sweep(ax, df, axis)
        fig.tight_layout()
        fig.savefig(out / f"time_vs_{axis}.png", dpi=130)
        plt.close(fig)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    _write_summary(out, df, sl, time.perf_counter() - t0, peak_mb)
    _write_record(out, time.perf_counter() - t0, peak_mb, plan)
    return df


def _write_record(out: Path, wall_s: float, peak_mb: float, plan) -> None:
    """``record.json``: where, when and from which commit the sweep ran (a page quoting it says so; the run
    folder's own manifest.json is the harness's)."""
    from dataclasses import asdict, is_dataclass

    from bench.harness.provenance import write_record_json

    write_record_json(out / "record.json", {"wall_s": round(wall_s, 1), "peak_rss_mb": round(peak_mb),
                                              "plan": asdict(plan) if is_dataclass(plan) else repr(plan)}, say=False)


def _ratio_table(heading: str, intro: str, ratios: pd.DataFrame) -> list[str]:
    """summary.md's lines for one sweep's :func:`gait_ratios`: per size and method, time per frame, certified
    share and ratio to DAQP."""
    lines = [heading, "", intro, "", "| n | m | method | per frame (us) | certified | / DAQP |",
             "|---|---|---|---|---|---|"]
    for r in ratios.sort_values(["n", "m", "ratio_to_daqp"]).itertuples():
        lines.append(f"| {r.n} | {r.m} | {r.method}[{r.backend}] | {1e6 * r.time_per_frame_s:.3g} | "
                     f"{100 * r.certified_share:.0f} % | {r.ratio_to_daqp:.3g}x |")
    return lines + [""]


def _write_summary(out: Path, df: pd.DataFrame, sl: pd.DataFrame, wall_s: float, peak_mb: float) -> None:
    lines = ["# How each method's cost grows (`python -m bench scale`)", "",
             f"Whole run {wall_s:.0f} s; peak resident memory of the process {peak_mb:.0f} MB "
             f"(frames generated and solved {CHUNK:,} at a time).", ""]
    big = df[(df["axis"] == "F") & (df["F"] == df["F"].max()) & df["time_s"].notna()]
    if len(big):
        lines += [f"## The largest batch: {int(big['F'].iloc[0]):,} frames of 5 x 30, certificate included", "",
                  "| method | total (s) | per frame (us) | certified |", "|---|---|---|---|"]
        for r in big.itertuples():
            lines.append(f"| {r.method}[{r.backend}] | {r.time_s:.3g} | {1e6 * r.time_per_frame_s:.3g} | "
                         f"{int(r.frames_certified):,} / {int(r.F):,} |")
        lines.append("")
    if len(sl):
        lines += ["## Log-log slopes of total time against size", "",
                  "| sweep | method | slope | points | range |", "|---|---|---|---|---|"]
        for r in sl.itertuples():
            lines.append(f"| {r.sweep} ({r.axis}) | {r.method}[{r.backend}] | {r.slope:.2f} | {r.points} | "
                         f"{r.x_min}-{r.x_max} |")
        bad = not_linear_in_frames(sl)
        lo, hi = LINEAR_IN_FRAMES
        lines += ["", f"Linear in frames (slope in [{lo:g}, {hi:g}]): "
                  + ("every batched method" if bad.empty else "**not** "
                     + ", ".join(f"{r.method}[{r.backend}] ({r.slope:.2f})" for r in bad.itertuples())), ""]
    gr = gait_ratios(df)
    if len(gr):
        n0, m0 = GAIT_GOAL_SIZE
        lines += _ratio_table("## Gait-shaped frames (reserves, column scales spread over 1e4, lb != 0)",
                              f"Time per frame, certificate included, and its ratio to DAQP's at the same size (goal "
                              f"for qp_bounded[dual_newton]: <= {GAIT_GOAL_RATIO:g}x at n = {n0}, m = {m0}).", gr)
    ar = gait_ratios(df, "actuators")
    if len(ar):
        n0, m0 = ACTUATOR_GOAL_SIZE
        goals = ", ".join(f"{k} <= {v:g}x" for k, v in ACTUATOR_GOALS.items())
        lines += _ratio_table("## Actuator-heavy frames (residuals and reserves, columns 1e2-1e4 apart, crossing "
                              "zero)", f"Time per frame, certificate included, and its ratio to DAQP's p = 2 at the "
                              f"same size (goals at n = {n0}, m = {m0}: {goals}).", ar)
    stopped = df[df["status"] != "ok"]
    if len(stopped):
        lines += ["## Points not run or not fully certified", "", "| sweep | method | n | m | F | status | note |",
                  "|---|---|---|---|---|---|---|"]
        for r in stopped.itertuples():
            lines.append(f"| {r.sweep} | {r.method}[{r.backend}] | {r.n} | {r.m} | {r.F} | {r.status} | {r.note} |")
        lines.append("")
    lines += ["![time vs m](time_vs_m.png)", "![time vs n](time_vs_n.png)", "![time vs F](time_vs_F.png)", ""]
    (out / "summary.md").write_text("\n".join(lines))


def verdict(df: pd.DataFrame) -> list[tuple[bool, str]]:
    """The study's goals judged on its table, one (met, line) each: the exact p = 2 kernel against DAQP at
    the gait goal's size, each actuator-heavy goal (ACTUATOR_GOALS), and every batched kernel linear in the
    frames (a slope outside LINEAR_IN_FRAMES is a goal missed)."""
    out = []
    gr = gait_ratios(df)
    goal = gr[(gr["n"] == GAIT_GOAL_SIZE[0]) & (gr["m"] == GAIT_GOAL_SIZE[1])
              & (gr["method"] == "qp_bounded") & (gr["backend"] == "dual_newton")] if len(gr) else gr
    for r in goal.itertuples():
        met = r.ratio_to_daqp <= GAIT_GOAL_RATIO and r.certified_share == 1.0
        out.append((met, f"scale: gait-shaped {r.n} x {r.m}: qp_bounded[dual_newton] {1e6 * r.time_per_frame_s:.3g} "
                         f"us a frame, {r.ratio_to_daqp:.3g}x DAQP, {100 * r.certified_share:.0f} % certified (goal <= "
                         f"{GAIT_GOAL_RATIO:g}x and 100 %: {'ok' if met else 'MISSED'})"))
    ar = gait_ratios(df, "actuators")
    for method, limit in ACTUATOR_GOALS.items():
        for r in (ar[(ar["n"] == ACTUATOR_GOAL_SIZE[0]) & (ar["m"] == ACTUATOR_GOAL_SIZE[1]) & (ar["method"] == method)
                     & (ar["backend"] == "dual_newton")].itertuples() if len(ar) else ()):
            met = r.ratio_to_daqp <= limit and r.certified_share == 1.0
            out.append((met, f"scale: actuator-heavy {r.n} x {r.m}: {method}[dual_newton] "
                             f"{1e6 * r.time_per_frame_s:.3g} us a frame, {r.ratio_to_daqp:.3g}x DAQP's p = 2, "
                             f"{100 * r.certified_share:.0f} % certified (goal <= {limit:g}x and 100 %: "
                             f"{'ok' if met else 'MISSED'}; where the time goes: bench perf --phases)"))
    for r in not_linear_in_frames(slopes(df)).itertuples():
        out.append((False, f"scale: {r.method}[{r.backend}] grows with frames at slope {r.slope:.2f}, outside "
                           f"{LINEAR_IN_FRAMES} (a busy machine, or a kernel that stopped being linear)"))
    return out

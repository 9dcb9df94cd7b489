"""``python -m bench perf``: the issues' speed targets, measured in one run.

Each figure is a median over repeats after a warm-up run (JIT compilation, CasADi function
construction and imports are excluded), on the salute's 601 frames unless stated.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from bench.regress import median_time
from problems.frames import motion_frames
from problems.registry import get_problem
from solvers.registry import make_solver
from solvers.tracking import TrackingSettings, track


def _median(fn, repeats: int) -> float:
    fn()  # warm-up: JIT, CasADi maps, imports
    return median_time(fn, repeats)


def _per_frame(solver, fs) -> float:
    solver.setup(5, 30)
    solver.solve_frame(fs.A[0], fs.b[0], fs.lb[0], fs.ub[0])
    times = []
    for k in range(fs.n_frames):
        t0 = time.perf_counter()
        solver.solve_frame(fs.A[k], fs.b[k], fs.lb[k], fs.ub[k])
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def measure(repeats: int = 5, collocation: bool = False) -> list[tuple[str, float, float, str]]:
    """Rows (what, measured seconds, target seconds, unit note)."""
    p = get_problem("salute")
    fs = motion_frames(p.model, p.motion)
    args = (fs.A, fs.b, fs.lb, fs.ub)
    rows = []
    pinv = make_solver("pinv")
    rows.append(("pinv, one 5x30 frame (median over 601)", _per_frame(pinv, fs), 20e-6, "per frame"))
    rows.append(("pinv, 601 frames batched", _median(lambda: pinv.solve_frames(*args), repeats), 5e-3, ""))
    qp = make_solver("qp_bounded", "dual_newton")
    rows.append(("qp_bounded dual Newton, 601 frames", _median(lambda: qp.solve_frames(*args), repeats), 10e-3, ""))
    p3 = make_solver("nlp_p3", "dual_newton")
    rows.append(("nlp_p3 dual Newton, 601 frames", _median(lambda: p3.solve_frames(*args), repeats), 50e-3, ""))
    for mode, target in (("instantaneous", 1.0), ("interval", 3.0)):
        settings = TrackingSettings(accelerations=mode)
        t = _median(lambda: track(p.model, p.motion, make_solver("pinv"), settings), max(1, repeats // 2))
        rows.append((f"tracking loop, pinv, {mode} accelerations, 3 s", t, target, ""))
    if collocation:
        rows += _collocation_rows(max(1, repeats // 2))
    return rows


def _collocation_rows(repeats: int) -> list[tuple[str, float, float, str]]:
    """dc_p2 with activation dynamics on the salute and the load step, 100 and 600 intervals.

    The first call compiles the per-point C code (once per machine, then cached on disk); it
    is its own row, and the timed runs are whole calls of ``solve_collocation`` (setup, which
    loads the cached library and builds the NLP, plus IPOPT's solve)."""
    from solvers.collocation import CollocationSettings, solve_collocation

    settings = CollocationSettings(activation_dynamics=True)
    first = solve_collocation(get_problem("salute").model, get_problem("salute").motion,
                              replace(settings, intervals=2))
    compiled_now = first.info["compile_s"] > 0
    rows = [("dc: compile the per-point C code (once; cached)" if compiled_now
             else "dc: per-point C code from the cache (compiled earlier)",
             first.info["compile_s"] if compiled_now else float("nan"), float("nan"),
             f"{first.info['derivatives']} {first.info.get('library', '')}")]
    for intervals, target in ((100, 5.0), (600, 30.0)):
        for name in ("salute", "salute_load_step"):
            prob = get_problem(name)
            results = []

            def run():
                results.append(solve_collocation(prob.model, prob.motion, replace(settings, intervals=intervals)))

            t = median_time(run, repeats if intervals <= 100 else 1)
            res = results[-1]
            rows.append((f"dc_p2 + activation dynamics, {name}, {intervals} intervals", t, target,
                         f"{res.status}, {res.iterations} it, IPOPT+MUMPS {_ipopt_share(res):.0%}"))
    return rows


def _ipopt_share(res) -> float:
    """Share of the solve spent in IPOPT and MUMPS (not in our function evaluations)."""
    t = res.info.get("timings_s", {})
    evals = sum(v for k, v in t.items() if k.startswith("nlp_"))
    return max(0.0, 1.0 - evals / max(res.time_solve_s, 1e-12))


def perf(repeats: int = 5, collocation: bool = False) -> int:
    rows = measure(repeats, collocation)
    print(f"{'measurement':66s} {'measured':>12s} {'target':>10s}  ")
    missed = []
    for what, value, target, note in rows:
        flag = "" if np.isnan(target) else "ok" if value <= target else "MISSED"
        if flag == "MISSED":
            missed.append(what)
        print(f"{what:66s} {_fmt(value):>12s} {_fmt(target):>10s}  {flag} {note}")
    if missed:
        print(f"{len(missed)} target(s) missed: {'; '.join(missed)}")
        return 1
    return 0


def _fmt(seconds: float) -> str:
    if np.isnan(seconds):
        return "-"
    if seconds < 1e-3:
        return f"{seconds * 1e6:.1f} us"
    if seconds < 1:
        return f"{seconds * 1e3:.2f} ms"
    return f"{seconds:.2f} s"


def backend_table(frames_step: int = 1) -> list[dict]:
    """Every bounded-QP backend, warm-started and cold: per-frame median and p90, total, and
    accuracy (largest relative cost difference to our dual Newton) on the salute's frames."""
    from solvers.qp import QPSolver, backend_names

    p = get_problem("salute")
    fs = motion_frames(p.model, p.motion)
    sl = slice(0, None, frames_step)
    A, b, lb, ub = fs.A[sl], fs.b[sl], fs.lb[sl], fs.ub[sl]
    ref = np.sum(QPSolver(True).solve_frames(A, b, lb, ub).sigma_Ncm2 ** 2, axis=1)
    rows = []
    for backend in backend_names():
        for warm in (True, False):
            if backend in ("dual_newton", "cvxpy") and not warm:
                continue  # no warm start to switch off
            solver = QPSolver(True, backend, warm=warm)
            solver.setup(A.shape[1], A.shape[2])
            t0 = time.perf_counter()
            out = solver.solve_frames(A, b, lb, ub)
            total = time.perf_counter() - t0
            cost = np.sum(out.sigma_Ncm2 ** 2, axis=1)
            rows.append({"backend": backend, "warm": warm, "frames": len(out.status),
                         "solved": sum(s.value == "solved" for s in out.status),
                         "median_us": 1e6 * float(np.median(out.time_frame_s)),
                         "p90_us": 1e6 * float(np.percentile(out.time_frame_s, 90)),
                         "total_ms": 1e3 * total,
                         "max_rel_cost_diff": float(np.nanmax(np.abs(cost - ref) / ref))})
    return rows


def print_backend_table(rows: list[dict]) -> None:
    print(f"{'backend':12s} {'warm':>5s} {'solved':>9s} {'median us':>10s} {'p90 us':>9s} {'total ms':>9s} "
          f"{'max rel cost diff':>18s}")
    for r in rows:
        print(f"{r['backend']:12s} {str(r['warm']):>5s} {r['solved']:>4d}/{r['frames']:<4d} {r['median_us']:10.1f} "
              f"{r['p90_us']:9.1f} {r['total_ms']:9.1f} {r['max_rel_cost_diff']:18.2e}")

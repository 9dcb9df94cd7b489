"""``python -m bench perf``: the issues' speed targets, measured in one run.

Each figure is a median over repeats after a warm-up run (JIT compilation, CasADi function
construction and imports are excluded), on the salute's 601 frames unless stated.
"""

from __future__ import annotations

import time

import numpy as np

from problems.frames import motion_frames
from problems.registry import get_problem
from solvers.registry import make_solver
from solvers.tracking import TrackingSettings, track


def _median(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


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
        from solvers.collocation import CollocationSettings, solve_collocation

        for intervals, target in ((100, 5.0), (600, 30.0)):
            res = solve_collocation(p.model, get_problem("salute_load_step").motion,
                                    CollocationSettings(intervals=intervals, activation_dynamics=True))
            rows.append((f"dc_p2 with activation dynamics, {intervals} intervals ({res.status})",
                         res.time_setup_s + res.time_solve_s, target, "one run"))
    return rows


def perf(repeats: int = 5, collocation: bool = False) -> int:
    rows = measure(repeats, collocation)
    print(f"{'measurement':66s} {'measured':>12s} {'target':>10s}  ")
    for what, value, target, note in rows:
        flag = "ok" if value <= target else "MISSED"
        print(f"{what:66s} {_fmt(value):>12s} {_fmt(target):>10s}  {flag} {note}")
    return 0


def _fmt(seconds: float) -> str:
    if seconds < 1e-3:
        return f"{seconds * 1e6:.1f} us"
    if seconds < 1:
        return f"{seconds * 1e3:.2f} ms"
    return f"{seconds:.2f} s"

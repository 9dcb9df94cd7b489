"""``bench perf --phases``: where the exact kernel's time goes (its phases timed one by one at p = 2 and p = 3 on
the actuator-heavy and gait-shaped frames of ``bench scale``) and where the note's method's goes (its passes,
eliminations and factorisations on the salute, from the compiled kernel's own counts); each against DAQP called
directly in the same run."""

from __future__ import annotations

import time
from contextlib import ExitStack

import numpy as np

from bench.harness.cases import make_solver
from bench.studies.perf import daqp_direct, show
from bench.studies.regress import median_time
from problems.frames import motion_frames
from problems.registry import get_problem
from solvers.arrays import writable

#: The phases of the exact kernel (solvers.kernels.dual_newton.solve_dual) that ``perf --phases`` times: (module,
#: function, what it is).  Each is wrapped in a timer for the measurement only.
PHASES = (("solvers.kernels.presolve", "solve_presolved", "presolve and everything inside it (p != 2)"),
          ("solvers.kernels.dual_newton", "_dual", "dual Newton iterations (compiled)"),
          ("solvers.kernels.dual_newton", "_primal_on", "primal active-set Newton (p > 2)"),
          ("solvers.kernels.dual_newton", "polish_p2", "active-set polish of a frame the dual leaves (p = 2)"),
          ("solvers.kernels.ipm", "solve_ipm", "interior point, on the frames both Newton methods leave"))


def phase_profile(A, b, lb, ub, p: float, repeats: int = 3) -> list[dict]:
    """Where the exact kernel's time goes on these frames at exponent ``p``: per phase of :data:`PHASES`, its
    time (median over ``repeats`` solves after a warm-up), calls and frames handed to it, beside the whole solve
    and DAQP called directly (p = 2's optimum) on the same frames."""
    import importlib
    from unittest import mock

    from solvers.kernels.dual_newton import solve_dual

    A, b, lb, ub = (np.ascontiguousarray(x, dtype=float) for x in (A, b, lb, ub))
    solve_dual(A[:2], b[:2], ub[:2], p, lb[:2])  # warm-up: compiled entries loaded
    totals: dict = {}

    def frames_of(name, args) -> int:  # the frames a call is handed
        if name == "polish_p2":
            return 1
        if name == "_primal_on":
            return len(args[5])
        return int(args[1 if name == "solve_presolved" else 0].shape[0])

    def timed(key, fn):
        def wrapper(*args, **kwargs):
            frames = frames_of(key[1], args)
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                rec = totals.setdefault(key, [0.0, 0, 0])
                rec[0] += time.perf_counter() - t0
                rec[1] += 1
                rec[2] += frames
        return wrapper

    runs, whole = [], []
    for _ in range(repeats):
        totals.clear()
        with ExitStack() as stack:  # solve_dual imports presolve and ipm when called: patched where they live
            for mod, name, _ in PHASES:
                module = importlib.import_module(mod)
                stack.enter_context(mock.patch.object(module, name, timed((mod, name), getattr(module, name))))
            t0 = time.perf_counter()
            _, _, _, conv = solve_dual(A, b, ub, p, lb)
            whole.append(time.perf_counter() - t0)
        runs.append({k: list(v) for k, v in totals.items()})
    t_daqp = median_time(lambda: daqp_direct(A, b, lb, ub), repeats)
    k = int(np.argsort(whole)[len(whole) // 2])
    out = [{"phase": "whole solve", "time_s": whole[k], "calls": 1, "frames": A.shape[0],
            "converged": int(conv.sum())}]
    for mod, name, what in PHASES:
        rec = runs[k].get((mod, name))
        if rec:
            out.append({"phase": f"{name}: {what}", "time_s": rec[0], "calls": rec[1], "frames": rec[2]})
    out.append({"phase": "DAQP called directly (p = 2)", "time_s": t_daqp, "calls": 1, "frames": A.shape[0]})
    return out


def phases(repeats: int = 3) -> int:
    """``perf --phases``: the exact kernel's per-phase profile at p = 2 and p = 3 on the actuator-heavy and the
    gait-shaped frames of ``bench scale`` (23 joints), with each exponent's whole time against DAQP's p = 2."""
    from problems.random_frames import actuator_frames, gait_frames

    shapes = {"actuator-heavy 23 x 121 (92 muscles, 6 residuals, 23 reserves)": actuator_frames(23, 121, 200, seed=5),
              "gait-shaped 23 x 100": gait_frames(23, 100, 200, seed=5)}
    for label, r in shapes.items():
        for p in (2.0, 3.0):
            rows = phase_profile(r.A, r.b, r.lb, r.ub, p, repeats)
            whole, daqp = rows[0]["time_s"], rows[-1]["time_s"]
            print(f"{label}, p = {p:g}: {show(whole / r.A.shape[0])} a frame, {whole / daqp:.3g}x DAQP's p = 2, "
                  f"{rows[0]['converged']}/{r.A.shape[0]} claimed")
            for row in rows[1:-1]:
                print(f"    {row['phase']:72s} {show(row['time_s']):>10s} {100 * row['time_s'] / whole:5.1f} %  "
                      f"{row['calls']} calls, {row['frames']} frames")
    print_pinv_profile(pinv_profile(repeats))
    return 0


def pinv_profile(repeats: int = 3) -> dict:
    """The note's method's work on the salute, from its compiled kernel's own counts: passes (one scan of every
    muscle's stress, then one elimination or the answer), eliminations and factorisations of A_s A_s^T per
    frame, the time per frame and per pass (one thread, as the harness runs it below
    ``solvers.kernels.batching.PARALLEL_FROM_FRAMES``), against DAQP called directly in turn, round after round."""
    from solvers.kernels.pinv_compiled import pinv_frames

    p = get_problem("salute")
    fs = motion_frames(p.model, p.motion)
    solver = make_solver("pinv")
    solver.setup(*fs.A.shape[1:])
    A, b, lb, ub = (writable(x) for x in (fs.A, fs.b, fs.lb, fs.ub))
    args = solver._args()
    _, status, passes, _, _, counts = pinv_frames(A, b, ub, *args, threads=1)  # warm; the counts
    kernel, daqp = [], []
    for _ in range(max(repeats, 3)):
        kernel.append(median_time(lambda: pinv_frames(A, b, ub, *args, threads=1), 1))
        daqp.append(median_time(lambda: daqp_direct(A, b, lb, ub), 1))
    frames = fs.n_frames
    t, t_daqp = float(np.median(kernel)) / frames, float(np.median(daqp)) / frames
    return {"frames": frames, "solved": int((status == 0).sum()), "passes": float(passes.mean()),
            "eliminations": float(counts[:, 0].mean()), "saturations": float(counts[:, 1].mean()),
            "factorisations": float(counts[:, 2].mean()), "n": fs.A.shape[1], "m": fs.A.shape[2],
            "time_frame_s": t, "time_pass_s": t / float(passes.mean()), "daqp_frame_s": t_daqp}


def print_pinv_profile(r: dict, goal: float = 0.3) -> None:
    """``perf --phases``' lines for :func:`pinv_profile`: where pinv's time goes, and what its goal asks."""
    print(f"salute, pinv[numba] ({r['n']} x {r['m']}, {r['frames']} frames, {r['solved']} solved): "
          f"{show(r['time_frame_s'])} a frame, {r['time_frame_s'] / r['daqp_frame_s']:.3g}x DAQP's "
          f"{show(r['daqp_frame_s'])} (goal {goal:g}x: {show(goal * r['daqp_frame_s'])} a frame)")
    print(f"    {r['passes']:.1f} passes a frame ({r['eliminations']:.1f} eliminations, {r['saturations']:.1f} "
          f"saturations, the answer), {r['factorisations']:.2f} factorisations of A_s A_s^T; "
          f"{1e9 * r['time_pass_s']:.0f} ns a pass (A^T y over {r['m']} muscles, the most negative, a rank-one "
          f"update); the goal needs {1e9 * goal * r['daqp_frame_s'] / r['passes']:.0f} ns a pass")

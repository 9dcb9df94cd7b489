"""``python -m bench perf``: the issues' speed targets, measured in one run.

Each figure is a median over repeats after a warm-up run (JIT compilation, CasADi function
construction and imports are excluded), on the salute's 601 frames unless stated.
"""

from __future__ import annotations

import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np

from bench.harness.cases import make_solver
from bench.studies.regress import harness_solve_s, median_time
from problems.frames import motion_frames
from problems.registry import get_problem
from solvers.trajectory.tracking import TrackingSettings, track


def median(fn, repeats: int) -> float:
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


@contextmanager
def busy_loop(enabled: bool = True):
    """One single-threaded busy process (a Python ``while True``) beside the measurement, as
    on a shared CI machine; stopped afterwards."""
    if not enabled:
        yield
        return
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.5)  # let it take its core
        yield
    finally:
        proc.kill()
        proc.wait()


@dataclass(frozen=True)
class Row:
    """One measurement: ``value`` in seconds (or a ratio when ``unit == "x"``) against its
    target (an upper bound, or a lower bound when ``at_least``)."""

    what: str
    value: float
    target: float = float("nan")
    note: str = ""
    unit: str = "s"
    at_least: bool = False

    @property
    def flag(self) -> str:
        if np.isnan(self.target):
            return ""
        if np.isnan(self.value):
            return "MISSED"
        met = self.value >= self.target if self.at_least else self.value <= self.target
        return "ok" if met else "MISSED"


def daqp_direct(A, b, lb, ub):
    """DAQP's C library through its own binding, frame by frame (no qpsolvers, no checks):
    min 1/2 s's, lb <= s <= ub, A s = b.  The reference the exact methods are timed against."""
    import daqp

    frames, n, m = A.shape
    H, f = np.eye(m), np.zeros(m)
    sense = np.concatenate([np.zeros(m), np.full(n, 5)]).astype(np.intc)  # 5: equality rows
    upper = np.ascontiguousarray(np.concatenate([ub, b], axis=1))
    lower = np.ascontiguousarray(np.concatenate([lb, b], axis=1))
    out = np.empty((frames, m))
    for k in range(frames):
        out[k] = daqp.solve(H, f, A[k], upper[k], lower[k], sense)[0]
    return out


def measure(repeats: int = 5, collocation: bool = False, opensim: bool = True) -> list[Row]:
    """The speed targets, every ratio measured in this same run."""
    p = get_problem("salute")
    fs = motion_frames(p.model, p.motion)
    args = (fs.A, fs.b, fs.lb, fs.ub)
    n, m = fs.A.shape[1:]
    rows = []
    pinv = make_solver("pinv")
    rows.append(Row("pinv, one 5x30 frame (median over 601)", _per_frame(pinv, fs), 20e-6, "per frame"))
    t_pinv = median(lambda: pinv.solve_frames(*args), repeats)
    rows.append(Row("pinv, 601 frames batched", t_pinv, 5e-3))
    qp = make_solver("qp_bounded", "dual_newton")
    qp.setup(n, m)
    t_qp = median(lambda: qp.solve_frames(*args), repeats)
    rows.append(Row("qp_bounded dual Newton (compiled), 601 frames", t_qp, 10e-3))
    qp_np = make_solver("qp_bounded", "dual_newton_numpy")
    rows.append(Row("qp_bounded dual Newton (numpy), 601 frames", median(lambda: qp_np.solve_frames(*args), repeats)))
    p3 = make_solver("nlp_p3", "dual_newton")
    p3.setup(n, m)
    t_p3 = median(lambda: p3.solve_frames(*args), repeats)
    rows.append(Row("nlp_p3 dual Newton (compiled), 601 frames", t_p3, 50e-3))
    try:
        t_daqp = median(lambda: daqp_direct(*args), repeats)
    except ImportError:
        t_daqp = float("nan")
    rows.append(Row("DAQP called directly (C library, per frame), 601 frames", t_daqp, note="reference"))
    for what, t, target in (("qp_bounded", t_qp, 0.15), ("pinv", t_pinv, 0.3), ("nlp_p3", t_p3, 1.2)):
        rows.append(Row(f"{what} / DAQP direct (same frames, same run)", t / t_daqp, target, unit="x"))
    if opensim:
        rows += _opensim_rows(p, t_qp / fs.n_frames)
    for mode, target in (("instantaneous", 1.0), ("interval", 3.0)):
        settings = TrackingSettings(accelerations=mode)
        t = median(lambda: track(p.model, p.motion, make_solver("pinv"), settings), max(1, repeats // 2))
        rows.append(Row(f"tracking loop, pinv, {mode} accelerations, 3 s", t, target))
    if collocation:
        rows += _collocation_rows(max(1, repeats // 2))
    return rows


def _opensim_rows(problem, qp_per_frame_s: float) -> list[Row]:
    """OpenSim's Static Optimization on the same model and motion (its own child process;
    its solve time per frame), against the exact QP per frame."""
    import tempfile
    from pathlib import Path

    from bench.harness.cases import why_not
    from bench.harness.settings import default_settings
    from solvers.registry import get_method

    method = get_method("opensim_so")
    reason = why_not(problem, "opensim_so", "physiology_off")  # the harness's one rule
    if reason:
        return [Row(f"OpenSim SO: skipped ({reason})", float("nan"))]
    with tempfile.TemporaryDirectory() as tmp:
        run = method.run(problem, "physiology_off", "open_loop", default_settings(), Path(tmp))
    so_per_frame = run.answer.time_solve_s / run.n_frames
    return [Row("OpenSim SO (physiology off), time per frame", so_per_frame, note="its own solve time"),
            Row("OpenSim SO per frame / qp_bounded per frame", so_per_frame / qp_per_frame_s, 5000.0,
                unit="x", at_least=True)]


def _collocation_rows(repeats: int) -> list[Row]:
    """dc_p2 with activation dynamics on the salute and the load step, 100 and 600 intervals.

    The first call compiles the per-point C code (once per machine, then cached on disk); it
    is its own row, and the timed runs are whole calls of ``solve_collocation`` (setup, which
    loads the cached library and builds the NLP, plus IPOPT's solve)."""
    from solvers.trajectory.collocation import solve_collocation
    from solvers.trajectory.collocation_settings import CollocationSettings

    settings = CollocationSettings()  # the harness default: 100 intervals, activation dynamics
    first = solve_collocation(get_problem("salute").model, get_problem("salute").motion,
                              replace(settings, intervals=2))
    compiled_now = first.info["compile_s"] > 0
    rows = [Row("dc: compile the per-point C code (once; cached)" if compiled_now
                else "dc: per-point C code from the cache (compiled earlier)",
                first.info["compile_s"] if compiled_now else float("nan"),
                note=f"{first.info['derivatives']} {first.info.get('library', '')}")]
    for intervals, target in ((100, 5.0), (600, 30.0)):
        for name in ("salute", "salute_load_step"):
            prob = get_problem(name)
            results = []

            def run():
                results.append(solve_collocation(prob.model, prob.motion, replace(settings, intervals=intervals)))

            t = median_time(run, repeats if intervals <= 100 else 1)
            res = results[-1]
            rows.append(Row(f"dc_p2 + activation dynamics, {name}, {intervals} intervals", t, target,
                            f"{res.status}, {res.iterations} it, IPOPT+MUMPS {_ipopt_share(res):.0%}"))
    return rows


def _ipopt_share(res) -> float:
    """Share of the solve spent in IPOPT and MUMPS (not in our function evaluations)."""
    t = res.info.get("timings_s", {})
    evals = sum(v for k, v in t.items() if k.startswith("nlp_"))
    return max(0.0, 1.0 - evals / max(res.time_solve_s, 1e-12))


def perf(repeats: int = 5, collocation: bool = False, busy: bool = False, record: str | None = None,
         backends: bool = False) -> int:
    with busy_loop(busy):
        rows = measure(repeats, collocation)
    table = backend_table() if backends else []  # after the busy process, as before --record
    if record:
        write_record(record, rows, busy, repeats, backends=[{k: clean(v) for k, v in r.items()} for r in table])
    if busy:
        print("(measured beside one busy single-threaded process)")
    print(f"{'measurement':66s} {'measured':>12s} {'target':>12s}  ")
    for r in rows:
        target = ("" if np.isnan(r.target) else (">= " if r.at_least else "<= ") + show(r.target, r.unit))
        print(f"{r.what:66s} {show(r.value, r.unit):>12s} {target:>12s}  {r.flag} {r.note}")
    if table:
        print()
        print_backend_table(table)
    missed = [r.what for r in rows if r.flag == "MISSED"]
    if missed:
        print(f"{len(missed)} target(s) missed: {'; '.join(missed)}")
        return 1
    return 0


def clean(v):
    """A JSON value: NaN as null, numpy scalars as Python's."""
    if isinstance(v, (np.floating, float)):
        return None if np.isnan(v) else float(v)
    if isinstance(v, (np.integer, np.bool_)):
        return v.item()
    return v


def write_record(path: str, rows: list[Row], busy: bool, repeats: int, **more) -> None:
    """The measurements as JSON (``bench perf --record``), with the machine, the date and the commit, so
    that a page quoting them is generated from the record (``scripts/run_figures.py``), not typed."""
    from dataclasses import asdict

    from bench.harness.provenance import write_record_json

    write_record_json(path, {"busy": busy, "repeats": repeats,
                      "rows": [{k: clean(v) for k, v in asdict(r).items()} | {"flag": r.flag} for r in rows],
                      **more})


def show(value: float, unit: str = "s") -> str:
    if np.isnan(value):
        return "-"
    if unit == "x":
        return f"{value:.3g}x"
    if value < 1e-3:
        return f"{value * 1e6:.1f} us"
    if value < 1:
        return f"{value * 1e3:.2f} ms"
    return f"{value:.2f} s"


def backend_table(frames_step: int = 1, frames=None) -> list[dict]:
    """Every bounded-QP backend, warm-started and cold: per-frame median and p90, total, frames our
    certificate passes, accuracy (largest relative cost difference to our dual Newton, on frames both
    solve) and, where a backend leaves frames, the first one's message (what it lacks).  ``frames``:
    (A, b, lb, ub) of any problem; the salute's by default."""
    from solvers.kernels.qp import QPSOLVERS_OPTIONS, QPSolver, backend_names

    if frames is None:
        p = get_problem("salute")
        fs = motion_frames(p.model, p.motion)
        frames = (fs.A, fs.b, fs.lb, fs.ub)
    sl = slice(0, None, frames_step)
    A, b, lb, ub = (np.asarray(x)[sl] for x in frames)
    ref_out = QPSolver(True).solve_frames(A, b, lb, ub)
    ref_ok = np.array([s.value == "solved" for s in ref_out.status])
    ref = np.sum(ref_out.sigma_Ncm2 ** 2, axis=1)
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
            ok = np.array([s.value == "solved" for s in out.status])
            cost = np.sum(out.sigma_Ncm2 ** 2, axis=1)
            both = ok & ref_ok
            failed = [f"frame {f}: {out.messages[f]}" for f in np.flatnonzero(~ok)]
            rows.append({"backend": backend, "warm": warm, "frames": len(out.status), "solved": int(ok.sum()),
                         "median_us": 1e6 * float(np.median(out.time_frame_s)),
                         "p90_us": 1e6 * float(np.percentile(out.time_frame_s, 90)),
                         "total_ms": 1e3 * total,
                         "max_rel_cost_diff": float(np.max(np.abs(cost[both] - ref[both]) / ref[both]))
                         if both.any() else float("nan"),
                         "options": QPSOLVERS_OPTIONS.get(backend, "ours"),
                         "note": failed[0][:160] if failed else ""})
    return rows


def print_backend_table(rows: list[dict]) -> None:
    print(f"{'backend':12s} {'warm':>5s} {'solved':>9s} {'median us':>10s} {'p90 us':>9s} {'total ms':>9s} "
          f"{'max rel cost diff':>18s}  first frame not solved")
    for r in rows:
        print(f"{r['backend']:12s} {str(r['warm']):>5s} {r['solved']:>4d}/{r['frames']:<4d} {r['median_us']:10.1f} "
              f"{r['p90_us']:9.1f} {r['total_ms']:9.1f} {r['max_rel_cost_diff']:18.2e}  {r.get('note', '')}")


#: ``perf --first-call``: the largest ratio allowed between a case's solve time run alone (as
#: ``bench run`` runs it: a fresh worker process) and run after other cases (as ``bench all``).
FIRST_CALL_FACTOR = 1.5


def first_call(repeats: int = 3, case_id: str = "salute/qp_bounded[dual_newton]/open_loop") -> int:
    """One per-frame case run the way ``bench run`` runs it (alone, in a fresh case worker: its
    first call in a process) and the way ``bench all`` runs it (in a worker that has run other
    cases first), ``repeats`` times each, in this one invocation; prints both ``time_solve_s``
    medians and their ratio, and returns 1 when it exceeds :data:`FIRST_CALL_FACTOR` (one-time
    costs, compile, cache loading, thread pools, landing in the solve time), else 0."""
    import tempfile
    from pathlib import Path

    from bench.harness.cases import Case
    from bench.harness.run import run_cases
    from bench.harness.settings import default_settings

    case = Case.parse(case_id)
    before = [Case(case.problem, "pinv", "numpy", "open_loop"), Case(case.problem, "qp_nonneg", "dual_newton",
                                                                     "open_loop")]
    alone, after = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(repeats):
            df = run_cases([case], Path(tmp) / f"alone{k}", default_settings(), resume=False, write_stresses=False,
                           progress=False)
            alone.append(float(df["time_solve_s"].iloc[-1]))
            df = run_cases(before + [case], Path(tmp) / f"after{k}", default_settings(), resume=False,
                           write_stresses=False, progress=False)
            after.append(float(df[df["case_id"] == case.id]["time_solve_s"].iloc[0]))
    a, b = float(np.median(alone)), float(np.median(after))
    ratio = a / b
    print(f"{case.id}: time_solve_s alone (as bench run) {a * 1e3:.3f} ms, after other cases (as bench all) "
          f"{b * 1e3:.3f} ms; ratio {ratio:.2f} (limit {FIRST_CALL_FACTOR:g}); every run: alone "
          + ", ".join(f"{x * 1e3:.3f}" for x in alone) + " ms; after " + ", ".join(f"{x * 1e3:.3f}" for x in after)
          + " ms")
    return 1 if ratio > FIRST_CALL_FACTOR or 1 / ratio > FIRST_CALL_FACTOR else 0


#: ``perf --harness``: each per-frame case's ``time_solve_s`` run alone through the harness (as ``bench run``), at
#: most this multiple of DAQP called directly on the same frames in the same invocation (issue 41).
HARNESS_GOALS = {"salute/qp_bounded[dual_newton]/open_loop": 0.15, "salute/pinv[numba]/open_loop": 0.3,
                 "salute/nlp_p3[dual_newton]/open_loop": 1.2}


def harness_against_daqp(repeats: int = 5) -> int:
    """What a user sees: each case of :data:`HARNESS_GOALS` run alone through the harness, its ``time_solve_s``
    against DAQP called directly on the same frames and against the method's own kernel timed directly, all in
    this one invocation; exit 1 where a ratio to DAQP misses its goal.  The three are timed in turn, round after
    round (``repeats`` rounds; medians), so that a machine whose speed drifts (a shared VM) drifts under all
    three alike."""
    from bench.harness.cases import Case

    p = get_problem("salute")
    fs = motion_frames(p.model, p.motion)
    args = (fs.A, fs.b, fs.lb, fs.ub)
    n, m = fs.A.shape[1:]
    daqp_direct(*args)  # warm-up
    print(f"on the salute's {fs.n_frames} frames, {repeats} rounds of DAQP called directly, the kernel, the case")
    print(f"{'case, run alone through the harness':44s} {'time_solve_s':>13s} {'kernel':>10s} {'DAQP':>10s} "
          f"{'harness/kernel':>15s} {'/ DAQP':>8s} {'goal':>7s}")
    missed = []
    for case_id, goal in HARNESS_GOALS.items():
        case = Case.parse(case_id)
        kernel = make_solver(case.solver, case.backend)
        kernel.setup(n, m)
        kernel.solve_frames(*args)  # warm-up
        daqp, kern, runs = [], [], []
        for _ in range(repeats):
            daqp.append(median_time(lambda: daqp_direct(*args), 1))
            kern.append(median_time(lambda kernel=kernel: kernel.solve_frames(*args), 1))
            runs += harness_solve_s(case, 1)
        t, t_kernel, t_daqp = (float(np.median(x)) for x in (runs, kern, daqp))
        ratio = t / t_daqp
        flag = "ok" if ratio <= goal else "MISSED"
        if flag == "MISSED":
            missed.append(case_id)
        print(f"{case_id:44s} {show(t):>13s} {show(t_kernel):>10s} {show(t_daqp):>10s} {t / t_kernel:14.2f}x "
              f"{ratio:7.3f}x {goal:6.2f}x  {flag}  (kernel / DAQP {t_kernel / t_daqp:.3f}x; every run: "
              f"{', '.join(show(x) for x in runs)})")
    if missed:
        print(f"{len(missed)} goal(s) missed: {', '.join(missed)}")
        return 1
    return 0

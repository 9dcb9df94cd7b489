"""Speed regression: time a fixed quick set and compare with ``results/baseline.json``.

Each timing is divided by a reference computation timed in the same run (a fixed numpy
workload: batched 5x5 solves and matrix products shaped like the frame problems), so the
ratios carry across machines; a solver fails when its ratio exceeds the baseline's by more
than ``factor``.  Medians over ``repeats``.  The ``harness/<case>`` entries are what a user sees:
the case's ``time_solve_s`` run alone through the harness, as a ratio to its kernel's time in the
same job (``of``), so that one-time costs landing in the solve time are caught.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from bench.harness.cases import make_solver
from problems.errors import UsageError
from problems.frames import motion_frames
from problems.registry import get_problem


def _reference_workload() -> None:
    rng = np.random.default_rng(0)
    a = rng.standard_normal((601, 5, 30))
    for _ in range(20):
        g = a @ a.transpose(0, 2, 1)
        np.linalg.solve(g, a[:, :, :1])


def median_time(fn, repeats: int) -> float:
    """Median wall time (s) of ``repeats`` calls of ``fn``."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def harness_rows(case, repeats: int, settings=None) -> list[dict]:
    """The summary rows of ``case`` run alone through the harness ``repeats`` times, each as ``bench run`` runs it
    (a fresh run folder, a fresh case worker: its first call in a process); ``settings``: the harness's (default:
    its defaults; a problem file's problems in them)."""
    import tempfile
    from pathlib import Path

    from bench.harness.run import run_cases
    from bench.harness.settings import default_settings

    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(repeats):
            df = run_cases([case], Path(tmp) / f"alone{k}", settings or default_settings(), resume=False,
                           write_stresses=False, progress=False)
            row = df[df["case_id"] == case.id].iloc[0]
            if row["status"] != "ok":
                raise RuntimeError(f"{case.id}: {row['status']} ({row.get('message', '')})")
            out.append(row.to_dict())
    return out


def harness_solve_s(case, repeats: int) -> list[float]:
    """``time_solve_s`` of ``case`` run alone through the harness ``repeats`` times (:func:`harness_rows`)."""
    return [float(row["time_solve_s"]) for row in harness_rows(case, repeats)]


def measure(repeats: int = 7) -> dict:
    """Per-solver median seconds and their ratio to the reference workload."""
    p = get_problem("salute")
    fs = motion_frames(p.model, p.motion)
    sub = slice(0, 601, 10)
    jobs = {
        "pinv/numba/601": (make_solver("pinv", "numba"), slice(None)),
        "pinv/numpy/601": (make_solver("pinv", "numpy"), slice(None)),
        "qp_bounded/dual_newton/601": (make_solver("qp_bounded", "dual_newton"), slice(None)),
        "nlp_p3/dual_newton/601": (make_solver("nlp_p3", "dual_newton"), slice(None)),
        "qp_bounded/daqp/61": (make_solver("qp_bounded", "daqp"), sub),
        "qp_bounded/osqp_warm/61": (make_solver("qp_bounded", "osqp_warm"), sub),
    }
    runs = {}
    for name, (solver, sl) in jobs.items():
        solver.setup(5, 30)
        args = (fs.A[sl], fs.b[sl], fs.lb[sl], fs.ub[sl])
        runs[name] = (lambda solver=solver, args=args: solver.solve_frames(*args))
    runs["dc_p2/trapezoidal/salute-30"] = _collocation_job(p)
    ref = median_time(_reference_workload, repeats)
    out = {"reference_s": ref, "solvers": {}}
    for name, run in runs.items():
        run()  # warm-up (imports, caches, compiled code)
        t = median_time(run, repeats)
        out["solvers"][name] = {"median_s": t, "ratio": t / ref}
    out["solvers"].update(harness_entries(out["solvers"], repeats))
    return out


def harness_entries(kernels: dict, repeats: int) -> dict:
    """What a user sees: each case of :data:`HARNESS_CASES` run alone through the harness (as ``bench run``), its
    ``time_solve_s`` over its kernel's median time on the same frames in this job (``kernels``: the entries
    measured above), so that a first-call cost creeping back into the solve time is caught whatever the
    machine's speed."""
    from bench.harness.cases import Case

    out = {}
    for case_id, kernel in HARNESS_CASES.items():
        t = float(np.median(harness_solve_s(Case.parse(case_id), repeats)))
        out[f"harness/{case_id}"] = {"median_s": t, "ratio": t / kernels[kernel]["median_s"], "of": kernel}
    return out


#: Cases whose harness ``time_solve_s`` (run alone) is guarded, each as a ratio to its kernel's entry above.
HARNESS_CASES = {"salute/qp_bounded[dual_newton]/open_loop": "qp_bounded/dual_newton/601",
                 "salute/pinv[numba]/open_loop": "pinv/numba/601"}


def _collocation_job(problem):
    """Whole ``solve_collocation`` calls (setup and IPOPT) of dc_p2 with activation dynamics,
    30 intervals on the salute: catches a slower transcription, derivative path or IPOPT setup."""
    from solvers.trajectory.collocation import solve_collocation
    from solvers.trajectory.collocation_settings import CollocationSettings

    settings = CollocationSettings(intervals=30)

    def run():
        res = solve_collocation(problem.model, problem.motion, settings)
        if not res.success:
            raise RuntimeError(f"regress collocation job failed: IPOPT {res.status}")
    return run


DEFAULT_FACTOR = 3.0  # what CI uses: these 2-core machines are noisy


def read_baseline(path: Path) -> dict:
    """A baseline file, checked: an error names the file and what is wrong with it."""
    if not path.exists():
        raise UsageError(f"baseline {path} not found (write one with `python -m bench regress "
                         f"--baseline {path} --update`)")
    if path.is_dir():
        raise UsageError(f"baseline {path} is a folder; give the baseline's .json file")
    from bench.harness.output import read_json_object

    base = read_json_object(path, f"baseline {path}")
    ref = base.get("reference_s")
    if not isinstance(ref, (int, float)) or isinstance(ref, bool) or not ref > 0:
        raise UsageError(f"baseline {path}: 'reference_s' must be a number > 0, got {ref!r}")
    solvers = base.get("solvers")
    if not isinstance(solvers, dict) or not solvers:
        raise UsageError(f"baseline {path}: 'solvers' must be a non-empty object of timings")
    for name, entry in solvers.items():
        ratio = entry.get("ratio") if isinstance(entry, dict) else None
        if not isinstance(ratio, (int, float)) or isinstance(ratio, bool) or not ratio > 0:
            raise UsageError(f"baseline {path}: solver '{name}' needs a 'ratio' > 0, got {ratio!r}")
    return base


def regress(baseline: Path, update: bool = False, factor: float = DEFAULT_FACTOR, repeats: int = 7) -> int:
    """Exit status: 0 when no solver is slower than the baseline by more than ``factor``, 1
    when one is or when a baseline solver was not measured; a missing or malformed baseline is
    an error (only ``update`` writes one)."""
    base = None if update else read_baseline(baseline)
    now = measure(repeats)
    if update and baseline.is_dir():
        raise UsageError(f"baseline {baseline} is a folder; give the .json file to write")
    if update:
        baseline.parent.mkdir(parents=True, exist_ok=True)
        baseline.write_text(json.dumps({**now, "factor": factor}, indent=1) + "\n")
        print(f"wrote baseline {baseline}")
        return 0
    failed = []
    print(f"reference workload: {now['reference_s'] * 1e3:.2f} ms (baseline "
          f"{base['reference_s'] * 1e3:.2f} ms)")
    w = max(32, *(len(n) for n in now["solvers"]))
    print(f"{'solver':{w}s} {'median ms':>10s} {'ratio':>8s} {'baseline':>9s} {'x slower':>9s}")
    for name, cur in now["solvers"].items():
        old = base["solvers"].get(name)
        of = f"  (ratio to {cur['of']})" if "of" in cur else ""
        if old is None:
            print(f"{name:{w}s} {cur['median_s'] * 1e3:10.3f} {cur['ratio']:8.3f}   (new){of}")
            continue
        slow = cur["ratio"] / old["ratio"]
        flag = "  FAIL" if slow > factor else ""
        print(f"{name:{w}s} {cur['median_s'] * 1e3:10.3f} {cur['ratio']:8.3f} {old['ratio']:9.3f} "
              f"{slow:9.2f}{flag}{of}")
        if slow > factor:
            failed.append(name)
    missing = [n for n in base["solvers"] if n not in now["solvers"]]
    if missing:
        print(f"in the baseline but not measured: {', '.join(missing)}")
    if failed:
        print(f"slower than baseline by more than {factor}x: {', '.join(failed)}")
    if failed or missing:
        return 1
    print(f"no solver slower than {factor}x its baseline ratio")
    return 0

"""``bench perf`` on a user's problem files (``--problem-file``): the exact kernels against DAQP called directly
on every problem of the file (``exact_on_files``), the frames' build against OpenSim SO (``frame_build``, with
``--frames``), and each exact case run alone through the harness against its kernel (``harness_on_files``, with
``--harness``).  Every ratio is measured in one run, in turn round after round."""

from __future__ import annotations

import time

import numpy as np

from bench.harness.cases import make_solver, why_not
from bench.studies.perf import backend_table, clean, daqp_direct, median, print_backend_table, show
from bench.studies.regress import harness_rows, median_time
from problems.registry import get_problem

#: ``perf --harness --problem-file``: a case run alone through the harness against its kernel timed directly on
#: the same frames in the same invocation: its ``time_solve_s`` and its per-frame median at most this multiple
#: (issue 41: first-call costs belong to set-up).
HARNESS_KERNEL_FACTOR = 1.5
#: The cases of ``perf --harness --problem-file``, on each problem of the file.
FILE_CASES = (("qp_bounded", "dual_newton"), ("nlp_p3", "dual_newton"))


def harness_on_files(problem_file: str, names: list[str] | None = None, repeats: int = 5) -> int:
    """What a user sees on problems of their own: each case of :data:`FILE_CASES` on each problem of the file run
    alone through the harness (as ``bench run --problem-file``: its first call in a fresh worker), its
    ``time_solve_s`` and its per-frame median (``time_frame_median_s``) against the ``time_solve_s`` the kernel
    reports when called directly on the same frames, warm, in turn round after round; and against DAQP called
    directly.  Exit 1 where a ratio to the kernel exceeds
    :data:`HARNESS_KERNEL_FACTOR`."""
    from pathlib import Path

    from bench.harness.cases import Case
    from bench.harness.settings import default_settings
    from problems.files import problem_file as pf
    from problems.registry import problem_names

    files = pf.read(Path(problem_file), skip_absent=True, reserved=problem_names())
    settings = default_settings().with_overrides({"problem_files": files})
    chosen = [n for n in files if not names or n in names]
    if not chosen:
        print(f"{problem_file}: no problem here (its files are absent)")
        return 0
    print(f"{repeats} rounds of DAQP called directly, the kernel, the case run alone through the harness; the "
          f"harness's time_solve_s and per-frame median against the kernel's (goal <= {HARNESS_KERNEL_FACTOR:g}x)")
    missed = []
    for name in chosen:
        fs = get_problem(name, files=files).frames()
        args = (fs.A, fs.b, fs.lb, fs.ub)
        daqp_direct(*args)  # warm-up
        for solver, backend in FILE_CASES:
            case = Case.make(name, solver, backend, "open_loop", {})
            kernel = make_solver(solver, backend)
            kernel.setup(*fs.A.shape[1:])
            kernel.solve_frames(*args)  # warm-up
            daqp, kern, kern_median, runs, medians = [], [], [], [], []
            for _ in range(repeats):
                daqp.append(median_time(lambda: daqp_direct(*args), 1))
                warm = kernel.solve_frames(*args)  # as a warm batch reports it
                kern.append(warm.time_solve_s)
                kern_median.append(float(np.median(warm.time_frame_s)))
                row = harness_rows(case, 1, settings)[0]  # both times from one run
                runs.append(float(row["time_solve_s"]))
                medians.append(float(row["time_frame_median_s"]))
            t, t_kernel, t_daqp, t_median, per_frame = (float(np.median(x))
                                                         for x in (runs, kern, daqp, medians, kern_median))
            ratios = (t / t_kernel, t_median / per_frame)
            flag = "ok" if max(ratios) <= HARNESS_KERNEL_FACTOR else "MISSED"
            if flag == "MISSED":
                missed.append(case.id)
            print(f"{case.id} ({fs.n_frames} frames): time_solve_s {show(t)} against the kernel's warm "
                  f"{show(t_kernel)} ({ratios[0]:.2f}x); per-frame median {show(t_median)} against {show(per_frame)} "
                  f"({ratios[1]:.2f}x); {flag}; / DAQP {t / t_daqp:.3f}x (the kernel {t_kernel / t_daqp:.3f}x)")
    if missed:
        print(f"{len(missed)} goal(s) missed: {', '.join(missed)}")
        return 1
    return 0


#: Frame building against OpenSim SO's own time per frame on the same model: the goal.
FRAME_BUILD_GOAL = 0.3


def frame_build(problem_file: str, names: list[str] | None = None) -> int:
    """Per OpenSim problem of a problem file: the frames built afresh (no cache; the builder's own
    time per frame, OpenSim's evaluations only, and the child process's wall time per frame) and
    OpenSim SO's solve time per frame on the same files; exit 1 where building takes more than
    ``FRAME_BUILD_GOAL`` of SO's time (both measured here, in this run)."""
    import tempfile
    from pathlib import Path

    from bench.harness.settings import default_settings
    from problems.files import problem_file as pf
    from problems.opensim.problem import build_terms
    from problems.registry import get_problem, problem_names, source_of
    from solvers.registry import get_method

    files = pf.read(Path(problem_file), skip_absent=True, reserved=problem_names())
    chosen = [n for n in files if not names or n in names]
    status = 0
    for name in chosen:
        if source_of(files[name]).kind != "osim":
            continue  # OpenSim's frame builder is what this times
        problem = get_problem(name, files=files)
        start = time.perf_counter()
        terms = build_terms(problem.source, use_cache=False)
        wall = time.perf_counter() - start
        frames = int(terms["t"].size)
        method = get_method("opensim_so")
        # the backend that follows the problem (physiology_on where its muscles' physiology is on), as bench run
        backend = method.default_backend(files.get(name) or {}) or next(iter(method.backends))
        reason = why_not(problem, "opensim_so", backend)  # the harness's one rule
        if reason:
            print(f"{name}: SO skipped ({reason})")
            continue
        with tempfile.TemporaryDirectory() as tmp:
            run = method.run(problem, backend, "open_loop", default_settings(), Path(tmp))
        so = run.answer.time_solve_s / run.n_frames
        build = float(terms["build_s_per_frame"])
        ratio = build / so
        ok = ratio <= FRAME_BUILD_GOAL
        status |= 0 if ok else 1
        print(f"{name}: {frames} frames, {terms['muscles'].size} muscles, {terms['dofs'].size} coordinates; "
              f"frames built in {show(build)}/frame (child process {show(wall / frames)}/frame with model loading "
              f"and splines); OpenSim SO[{backend}] {show(so)}/frame; build / SO = {ratio:.3f}x "
              f"(goal <= {FRAME_BUILD_GOAL}x) {'ok' if ok else 'ABOVE GOAL'}")
    if not chosen:
        print(f"{problem_file}: no problem here (its files are absent)")
    return status


#: Goals of ``perf --problem-file`` (issue "Exact on the models people bring"): per frame, over the
#: frames both certify, the exact p = 2 against DAQP, the exact p = 3 against DAQP's p = 2, and
#: OpenSim SO (at its default tolerance) against the exact p = 2.
EXACT_P2_GOAL, EXACT_P3_GOAL, SO_FACTOR_GOAL = 0.3, 1.0, 1000.0


def exact_on_files(problem_file: str, names: list[str] | None = None, repeats: int = 5,
                   opensim: bool = True, backends: bool = False, record: str | None = None) -> int:
    """Per problem of a problem file: the exact kernels (qp_bounded and nlp_p3, backend
    dual_newton: Newton on the dual, then the interior point for the frames it leaves) against DAQP
    called directly, each timed on the frames both it and DAQP certify, in this run; and OpenSim
    SO's solve time per frame on the same files at its default tolerance and at 1e-8.  Prints each
    ratio against its goal; exit 1 where one is missed."""
    import tempfile
    from pathlib import Path

    from bench.harness.settings import default_settings
    from problems.files import problem_file as pf
    from problems.registry import problem_names
    from solvers.base import TOLERANCES, certify
    from solvers.registry import get_method

    files = pf.read(Path(problem_file), skip_absent=True, reserved=problem_names())
    chosen = [n for n in files if not names or n in names]
    status = 0
    kept = []
    for name in chosen:
        problem = get_problem(name, files=files)
        fs = problem.frames()
        A, b, lb, ub = fs.A, fs.b, fs.lb, fs.ub
        p2 = make_solver("qp_bounded", "dual_newton")
        p3 = make_solver("nlp_p3", "dual_newton")
        p2.setup(*A.shape[1:])
        p3.setup(*A.shape[1:])

        def certified(sigma):
            return certify(A, b, lb, ub, np.nan_to_num(sigma), TOLERANCES)[2] & np.isfinite(sigma).all(axis=1)
        ok_daqp = certified(daqp_direct(A, b, lb, ub))
        ok_p2 = certified(p2.solve_frames(A, b, lb, ub).sigma_Ncm2)
        ok_p3 = certified(p3.solve_frames(A, b, lb, ub).sigma_Ncm2)
        print(f"{name}: {fs.n_frames} frames, {fs.n_muscles} muscles, {len(fs.actuators)} actuators; certified: "
              f"DAQP {ok_daqp.sum()}, exact p = 2 {ok_p2.sum()}, exact p = 3 {ok_p3.sum()}")
        lines = []
        for what, solver, ok, goal in (("exact p = 2 / DAQP (p = 2)", p2, ok_p2, EXACT_P2_GOAL),
                                       ("exact p = 3 / DAQP (p = 2)", p3, ok_p3, EXACT_P3_GOAL)):
            both = np.flatnonzero(ok & ok_daqp)
            if not both.size:
                lines.append((what, float("nan"), goal, "no frame both certify"))
                continue
            sub = (A[both], b[both], lb[both], ub[both])
            t = median(lambda: solver.solve_frames(*sub), repeats) / both.size
            t_daqp = median(lambda: daqp_direct(*sub), repeats) / both.size
            lines.append((what, t / t_daqp, goal, f"{show(t)} against {show(t_daqp)} a frame, {both.size} frames"))
        if opensim:
            method = get_method("opensim_so")
            # the backend that follows the problem (physiology_on where its muscles' physiology is on), as bench run
            backend = method.default_backend(files.get(name) or {}) or next(iter(method.backends))
            reason = why_not(problem, "opensim_so", backend)  # the harness's one rule
            t2 = median(lambda: p2.solve_frames(A, b, lb, ub), repeats) / fs.n_frames
            for tol in (default_settings().opensim.so_tolerance, 1e-8):
                if reason:
                    lines.append((f"OpenSim SO (tolerance {tol:g}) / exact p = 2", float("nan"), SO_FACTOR_GOAL,
                                  f"skipped: {reason}"))
                    continue
                settings = default_settings().with_overrides({"opensim.so_tolerance": tol})
                with tempfile.TemporaryDirectory() as tmp:
                    run = method.run(problem, backend, "open_loop", settings, Path(tmp))
                so = run.answer.time_solve_s / run.n_frames
                lines.append((f"OpenSim SO (tolerance {tol:g}) / exact p = 2", so / t2, SO_FACTOR_GOAL,
                              f"{show(so)} against {show(t2)} a frame (opensim_so[{backend}])"))
        entry = {"problem": name, "frames": fs.n_frames, "muscles": fs.n_muscles, "actuators": len(fs.actuators),
                 "certified": {"daqp": int(ok_daqp.sum()), "exact_p2": int(ok_p2.sum()), "exact_p3": int(ok_p3.sum())},
                 "ratios": []}
        for what, ratio, goal, note in lines:
            at_least = what.startswith("OpenSim")
            met = (ratio >= goal) if at_least else (ratio <= goal)
            flag = "ok" if met else "MISSED"
            status |= 0 if met or np.isnan(ratio) and "skipped" in note else 1
            print(f"  {what:44s} {show(ratio, 'x'):>9s}  goal {'>=' if at_least else '<='} {goal:g}x  {flag}  {note}")
            entry["ratios"].append({"what": what, "ratio": clean(ratio), "goal": goal, "at_least": at_least,
                                    "flag": flag, "note": note})
        kept.append(entry)
        if backends:  # every QP backend on this problem's frames, with the options it ran with
            print(f"  every qp_bounded backend on {name}'s frames (options: solvers.kernels.qp.QPSOLVERS_OPTIONS):")
            print_backend_table(backend_table(frames=(A, b, lb, ub)))
    if not chosen:
        print(f"{problem_file}: no problem here (its files are absent)")
    if record:
        from bench.harness.provenance import write_record_json

        write_record_json(record, {"problem_file": str(problem_file), "repeats": repeats, "problems": kept})
    return status

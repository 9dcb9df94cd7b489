"""The numba kernels compiled ahead of any case, once per machine (the harness calls
:func:`compile_kernels` before its first case, so that neither a case's time nor the progress bar's
estimate holds the compile)."""

from __future__ import annotations

from solvers.jit_cache import cache_files

#: The compiled kernels, by module: what a case needs them for.
KERNELS = {"solvers.kernels.pinv_compiled": "pinv[numba]",
           "solvers.kernels.dual_newton_compiled":
               "the dual Newton (exact QP and p = 3 backends, and scoring's exact optimum)",
           "solvers.kernels.primal_newton": "the primal Newton (exact p > 2 with reserves)"}


def uncompiled() -> list[str]:
    """The kernel modules numba has no cache for here yet (a new machine or a new numba)."""
    import importlib

    out = []
    for name in KERNELS:
        module = importlib.import_module(name)
        if not cache_files(module):
            out.append(name)
    return out


def _every_entry() -> None:
    """The dual Newton reached the ways the cases reach it (a batch and one frame, by the QP and p = 3
    methods and by scoring's exact optimum, with and without lower bounds): numba compiles a kernel once
    per call site's argument types (a literal flag passed from another kernel is a type of its own), and a
    fresh machine had compiled three more of them inside its first tracking case (45 s, unannounced)."""
    from solvers.kernels.dual_newton import solve_dual, warm_frames
    from solvers.kernels.qp import QPSolver

    A, b, lb, ub = warm_frames(5, 30)
    for p in (2.0, 3.0):
        for k in (len(A), 1):
            solve_dual(A[:k], b[:k], ub[:k], p=p, lb=lb[:k])
            solve_dual(A[:k], b[:k], ub[:k], p=p)
    from solvers.kernels.nlp import NLPSolver

    for solver in (QPSolver(bounded=True), QPSolver(bounded=False), NLPSolver(p=3.0)):
        solver.setup(5, 30)
        solver.solve_frame(A[0], b[0], lb[0], ub[0])
        solver.solve_frames(A, b, lb, ub)


def compile_kernels(needed: tuple[str, ...] = tuple(KERNELS), log=print) -> dict[str, float]:
    """Compile (into numba's cache) each ``needed`` kernel that has none yet, saying what and how
    long: once per machine; later processes load them in well under a second."""
    import time

    from solvers.kernels.dual_newton_compiled import warm_up
    from solvers.kernels.pinv import PinvSolver

    todo = [name for name in uncompiled() if name in needed]
    took = {}
    for name in todo:
        log(f"compiling {KERNELS[name]} ({name}) for this machine, once; this takes about a minute ...")
        t0 = time.perf_counter()
        if name == "solvers.kernels.pinv_compiled":
            PinvSolver(backend="numba").setup(2, 4)
        elif name == "solvers.kernels.primal_newton":
            from solvers.kernels.primal_newton import warm_up as warm_up_primal

            warm_up_primal(2, 4, 3.0)
        else:
            for p in (2.0, 3.0):
                warm_up(2, 4, p)
            _every_entry()
        took[name] = time.perf_counter() - t0
        log(f"  compiled in {took[name]:.0f} s (cached; not counted in any case's time)")
    name = "solvers.kernels.dual_newton_compiled"
    if name in needed and name not in todo:  # cached, maybe not every entry (an earlier version, the tests)
        t0 = time.perf_counter()
        _every_entry()  # loaded from the cache in about a second; what is missing is compiled, here
        if time.perf_counter() - t0 > 5.0:
            took[f"{name}:entries"] = time.perf_counter() - t0
            log(f"compiled the dual Newton's other entries for this machine in {took[f'{name}:entries']:.0f} s "
                "(cached; not counted in any case's time)")
    return took

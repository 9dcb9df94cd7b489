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
        took[name] = time.perf_counter() - t0
        log(f"  compiled in {took[name]:.0f} s (cached; not counted in any case's time)")
    return took

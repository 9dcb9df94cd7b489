"""The numba kernels compiled ahead of any case, once per machine (the harness calls
:func:`compile_kernels` before its first case, so that neither a case's time nor the progress bar's
estimate holds the compile).

A method says which kernels its backends need (``Method.kernels(backend)``, :class:`Kernel` objects);
the harness compiles those and the one its scoring needs (:data:`SCORING`), and knows no kernel by
name.  A plugin's kernel is a :class:`Kernel` of its own: its module (numba's cache is looked for
beside it) and a function that compiles every entry its cases reach."""

from __future__ import annotations

import importlib
from dataclasses import dataclass

from solvers.jit_cache import cache_files


@dataclass(frozen=True)
class Kernel:
    """A compiled kernel: ``module`` holds its numba functions (``cache=True``), ``what`` says in a
    line what a case needs it for, ``warm`` (``"module:function"``, called without arguments) compiles
    every entry the cases reach.  ``check_entries``: run ``warm`` even when the module has a cache (a
    cache from an earlier version may lack entries; it loads in about a second)."""

    module: str
    what: str
    warm: str
    check_entries: bool = False

    def compile(self) -> None:
        mod, _, fn = self.warm.partition(":")
        getattr(importlib.import_module(mod), fn)()

    def cached(self) -> bool:
        return bool(cache_files(importlib.import_module(self.module)))


def _warm_pinv() -> None:
    from solvers.kernels.pinv import PinvSolver

    PinvSolver(backend="numba").setup(2, 4)


def _warm_primal() -> None:
    from solvers.kernels.primal_newton import warm_up

    warm_up(2, 4, 3.0)


def _warm_dual() -> None:
    """The dual Newton reached the ways the cases reach it (a batch and one frame, by the QP and p = 3
    methods and by scoring's exact optimum, with and without lower bounds): numba compiles a kernel once
    per call site's argument types (a literal flag passed from another kernel is a type of its own), and a
    fresh machine had compiled three more of them inside its first tracking case (45 s, unannounced)."""
    from solvers.kernels.dual_newton import solve_dual, warm_frames
    from solvers.kernels.dual_newton_compiled import warm_up
    from solvers.kernels.nlp import NLPSolver
    from solvers.kernels.qp import QPSolver

    for p in (2.0, 3.0):
        warm_up(2, 4, p)
    A, b, lb, ub = warm_frames(5, 30)
    for p in (2.0, 3.0):
        for k in (len(A), 1):
            solve_dual(A[:k], b[:k], ub[:k], p=p, lb=lb[:k])
            solve_dual(A[:k], b[:k], ub[:k], p=p)
    for solver in (QPSolver(bounded=True), QPSolver(bounded=False), NLPSolver(p=3.0)):
        solver.setup(5, 30)
        solver.solve_frame(A[0], b[0], lb[0], ub[0])
        solver.solve_frames(A, b, lb, ub)


PINV = Kernel("solvers.kernels.pinv_compiled", "pinv[numba]", "solvers.kernels.precompile:_warm_pinv")
DUAL_NEWTON = Kernel("solvers.kernels.dual_newton_compiled",
                     "the dual Newton (exact QP and p = 3 backends, and scoring's exact optimum)",
                     "solvers.kernels.precompile:_warm_dual", check_entries=True)
PRIMAL_NEWTON = Kernel("solvers.kernels.primal_newton", "the primal Newton (exact p > 2 with reserves)",
                       "solvers.kernels.precompile:_warm_primal")
#: The suite's own kernels.
KERNELS = {k.module: k for k in (PINV, DUAL_NEWTON, PRIMAL_NEWTON)}
#: What the harness's scoring needs for every case (the exact optimum of every row's frames).
SCORING = (DUAL_NEWTON,)


def uncompiled(kernels=None) -> list[str]:
    """The modules of ``kernels`` (default: the suite's own) numba has no cache for here yet (a new machine
    or a new numba)."""
    return [k.module for k in (KERNELS.values() if kernels is None else kernels) if not k.cached()]


def compile_kernels(needed=None, log=print) -> dict[str, float]:
    """Compile (into numba's cache) each ``needed`` :class:`Kernel` (default: the suite's own) that has none
    yet, saying what and how long: once per machine; later processes load them in well under a second.  Returns each
    compile's time (s) by module."""
    import time

    needed = list({k.module: k for k in (KERNELS.values() if needed is None else needed)}.values())
    todo = set(uncompiled(needed))
    took = {}
    for kernel in needed:
        name = kernel.module
        if name in todo:
            log(f"compiling {kernel.what} ({name}) for this machine, once; this takes about a minute ...")
            t0 = time.perf_counter()
            kernel.compile()
            took[name] = time.perf_counter() - t0
            log(f"  compiled in {took[name]:.0f} s (cached; not counted in any case's time)")
        elif kernel.check_entries:  # cached, maybe not every entry (an earlier version, the tests)
            t0 = time.perf_counter()
            kernel.compile()  # loaded from the cache in about a second; what is missing is compiled, here
            if time.perf_counter() - t0 > 5.0:
                took[f"{name}:entries"] = time.perf_counter() - t0
                log(f"compiled {kernel.what}'s other entries for this machine in {took[f'{name}:entries']:.0f} s "
                    "(cached; not counted in any case's time)")
    return took

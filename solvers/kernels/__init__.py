"""Per-frame kernels: one frame problem ``A sigma = b, lb <= sigma <= ub`` in, stresses out.  The note's
pseudoinverse (:mod:`~solvers.kernels.pinv`), the exact QPs (:mod:`~solvers.kernels.qp`) and p-norm
criteria (:mod:`~solvers.kernels.nlp`) with their backends, and our own exact kernels: the dual Newton
(:mod:`~solvers.kernels.dual_newton`), the primal Newton for p > 2, the presolve, the interior point,
the compiled QR; feasibility and reserves; compiling them ahead of any case
(:mod:`~solvers.kernels.precompile`).

They may import ``problems`` and the contract at ``solvers``' top (:mod:`solvers.base`,
:mod:`solvers.arrays`, :mod:`solvers.jit_cache`); never a whole-motion method or ``bench``.
"""

"""Whole-motion methods on our own CasADi model: forward-dynamic tracking driven by any per-frame kernel
(:mod:`~solvers.trajectory.tracking`) and direct collocation over the whole motion
(:mod:`~solvers.trajectory.collocation`, as Methods in :mod:`~solvers.trajectory.collocation_method`),
with the CasADi functions they compile to machine code once (:mod:`~solvers.trajectory.compiled`).

They may import ``problems``, the kernels and the contract at ``solvers``' top; never ``bench``.
"""

"""Whole-motion methods: forward-dynamic tracking driven by any per-frame kernel on our own CasADi model
(:mod:`~solvers.trajectory.tracking`), direct collocation over the whole motion on it
(:mod:`~solvers.trajectory.collocation`, as Methods in :mod:`~solvers.trajectory.collocation_method`),
with the CasADi functions they compile to machine code once (:mod:`~solvers.trajectory.compiled`), and
direct collocation on a problem's own frames with the motion prescribed (OpenSim files:
:mod:`~solvers.trajectory.frames_collocation`).

They may import ``problems``, the kernels and the contract at ``solvers``' top; never ``solvers.opensim``
or ``bench``.
"""

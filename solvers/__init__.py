"""Per-frame solvers and whole-motion methods behind one Method contract.  Here at the top: the contract
(:mod:`solvers.method`: a Method, its Run and Answer; :mod:`solvers.base`: what a per-frame solver
returns and the certificate), the one registry (:mod:`solvers.registry`), the per-frame methods
(:mod:`solvers.static_methods`), and the compiled kernels' array and cache helpers.  Below:
``solvers.kernels`` (per-frame kernels), ``solvers.trajectory`` (whole-motion methods on our model) and
``solvers.opensim`` (OpenSim's own tools).

It may import ``problems``, never ``bench`` (``tests/test_layout.py``)."""

import problems  # noqa: F401  (thread caps before numpy loads)

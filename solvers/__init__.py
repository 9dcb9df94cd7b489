"""Per-frame solvers and whole-motion methods behind one Method contract."""

import problems  # noqa: F401  (thread caps before numpy loads)

"""The benchmark harness: cases, store, scoring, reports, speed checks."""

import problems  # noqa: F401  (thread caps before numpy loads)

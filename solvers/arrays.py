"""Arrays as the compiled kernels take them (no import of the rest of ``solvers``: the presolve,
which the certificate in :mod:`solvers.base` uses, needs this too)."""

from __future__ import annotations

import numpy as np


def writable(x) -> np.ndarray:
    """``x`` as a C-contiguous float64 array that is writable: numba compiles a read-only array (a
    problem's cached frames) as another type, so every mix of read-only inputs would be compiled
    again on a new machine; a copy of a read-only input costs microseconds."""
    x = np.ascontiguousarray(x, dtype=float)
    return x if x.flags.writeable else x.copy()

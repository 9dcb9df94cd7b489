"""Feasibility of a frame and reserve actuators.

* :func:`min_residual` is the smallest ``||A sigma - b||_inf`` any ``lb <= sigma <= ub`` can
  reach (an LP, HiGHS through scipy): 0 for a feasible frame, the shortfall otherwise.
* :func:`with_reserves` appends acceleration reserves (rad/s^2) as nonnegative pairs
  ``r = (s+ - s-) / sqrt(w)``, so that a reserve acceleration ``r`` costs ``w r^2`` in the
  p = 2 criterion and every solver sees an ordinary problem with ``lb = 0``.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linprog


def min_residual(A: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> float:
    """Smallest reachable ``||A sigma - b||_inf`` for one frame (A (n, m), b (n,))."""
    n, m = A.shape
    cost = np.zeros(m + 1)
    cost[-1] = 1.0
    ones = np.ones((n, 1))
    a_ub = np.block([[A, -ones], [-A, -ones]])
    b_ub = np.concatenate([b, -b])
    bounds = [(float(lo), None if not np.isfinite(hi) else float(hi)) for lo, hi in zip(lb, ub)]
    res = linprog(cost, A_ub=a_ub, b_ub=b_ub, bounds=bounds + [(0, None)], method="highs")
    if res.status != 0:
        return float("nan")
    return float(res.x[-1])


def with_reserves(A: np.ndarray, ub: np.ndarray, weight: float) -> tuple[np.ndarray, np.ndarray]:
    """Append 2n reserve columns to stacked A (F, n, m) and ub (F, m); returns the new pair."""
    if not weight > 0:
        raise ValueError(f"reserve weight must be > 0, got {weight}")
    frames, n, _ = A.shape
    eye = np.eye(n) / np.sqrt(weight)
    cols = np.broadcast_to(np.concatenate([eye, -eye], axis=1), (frames, n, 2 * n))
    return (np.concatenate([A, cols], axis=2),
            np.concatenate([ub, np.full((frames, 2 * n), np.inf)], axis=1))


def reserve_accelerations(sigma_aug: np.ndarray, m: int, weight: float) -> np.ndarray:
    """Reserve accelerations (F, n) rad/s^2 from an augmented solution (F, m + 2n)."""
    extra = sigma_aug[:, m:]
    n = extra.shape[1] // 2
    return (extra[:, :n] - extra[:, n:]) / np.sqrt(weight)

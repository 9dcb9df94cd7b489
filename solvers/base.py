"""What every per-frame solver returns, and the certificate our own code computes for it.

A frame counts as *solved* when our residual checks pass (:data:`TOLERANCES`), whatever
the solver's own status said; failure is a value (:class:`Status`), never an exception.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from problems.errors import UsageError


class UnknownBackendError(UsageError):
    """A backend name a solver does not have (the message lists the valid ones)."""


class Status(str, Enum):
    SOLVED = "solved"  # our certificate passed
    INACCURATE = "inaccurate"  # the solver returned a point, our certificate failed
    INFEASIBLE = "infeasible"  # no sigma in the bounds gives A sigma = b
    RANK_DEFICIENT = "rank_deficient"  # A A^T singular: the pseudoinverse is undefined
    FAILED = "failed"  # the solver gave up or raised
    INVALID_INPUT = "invalid_input"


@dataclass(frozen=True)
class Tolerances:
    """The one place where 'solved' is defined (units in the names)."""

    residual_rel: float = 1e-6  # ||A s - b||_inf <= residual_rel * max(1, ||b||_inf)
    bound_Ncm2: float = 1e-6  # max violation of lb <= s <= ub
    active_Ncm2: float = 1e-7  # |s - bound| below this counts as on the bound


TOLERANCES = Tolerances()


@dataclass
class Solution:
    """One frame's answer.  ``sigma_Ncm2`` (m,); ``info`` holds solver-specific extras."""

    sigma_Ncm2: np.ndarray
    status: Status
    iterations: int = 0
    solve_time_s: float = 0.0
    message: str = ""
    info: dict = field(default_factory=dict)


@dataclass
class BatchSolution:
    """Answers for F frames: ``sigma_Ncm2`` (F, m), per-frame status, iterations and times."""

    sigma_Ncm2: np.ndarray
    status: list[Status]
    iterations: np.ndarray  # (F,)
    time_frame_s: np.ndarray  # (F,) wall time per frame (batched solvers: total / F)
    time_setup_s: float
    time_solve_s: float
    messages: list[str]
    info: list[dict]

    @classmethod
    def empty(cls, m: int) -> "BatchSolution":
        """The answer to an empty batch (0 frames of m muscles)."""
        return cls(np.zeros((0, m)), [], np.zeros(0, dtype=int), np.zeros(0), 0.0, 0.0, [], [])

    @classmethod
    def from_solutions(cls, sols: list[Solution], setup_s: float, solve_s: float) -> "BatchSolution":
        return cls(np.array([s.sigma_Ncm2 for s in sols]), [s.status for s in sols],
                   np.array([s.iterations for s in sols]), np.array([s.solve_time_s for s in sols]),
                   setup_s, solve_s, [s.message for s in sols], [s.info for s in sols])


def per_frame_times(elapsed_s: float, frames: int) -> np.ndarray:
    """A batched solve's time spread over its frames (an empty batch has none)."""
    return np.full(frames, elapsed_s / max(frames, 1))


def residual_inf(A: np.ndarray, sigma: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``||A sigma - b||_inf`` per frame; A (F, n, m), sigma (F, m), b (F, n) -> (F,)."""
    return np.max(np.abs(np.einsum("fnm,fm->fn", A, sigma) - b), axis=1)


def bound_violation(sigma: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
    """Largest violation of ``lb <= sigma <= ub`` per frame (N/cm^2), (F,)."""
    return np.max(np.maximum(np.maximum(lb - sigma, sigma - ub), 0.0), axis=1)


def kkt_residual(A, sigma, lb, ub, grad, tol: Tolerances = TOLERANCES, fixed=None) -> np.ndarray:
    """Stationarity residual of ``min f(sigma) s.t. A sigma = b, lb <= sigma <= ub``.

    ``grad`` (F, m) is the cost gradient at ``sigma``.  The multiplier ``lam`` (F, n) is the
    least-squares fit of ``grad = A^T lam`` on the muscles strictly inside their bounds; the
    residual is the largest of the free muscles' misfit and the sign violations of the
    bound multipliers (``grad - A^T lam`` must be >= 0 at lb and <= 0 at ub), relative to
    ``max(1, ||grad||_inf)``.  Returns (F,).

    Variables that the equations alone fix (:mod:`solvers.kernels.presolve`: a gait model's pelvis
    residuals) take no part: their stationarity always holds (``e_j = A^T v_j``: a multiplier
    takes any gradient there), and their gradients, orders of magnitude above the muscles' at
    p >= 3, would otherwise set the scale and let any muscle stresses pass.  ``fixed`` (F, m): those
    variables, where the caller has them already (:func:`solvers.kernels.presolve.fixed_by_equations`).
    """
    from solvers.kernels.presolve import fixed_by_equations

    A, sigma, grad = np.asarray(A), np.asarray(sigma), np.asarray(grad)
    if fixed is None:
        fixed = fixed_by_equations(A)[0] if A.shape[0] else np.zeros(sigma.shape, dtype=bool)
    at_lb = (sigma <= lb + tol.active_Ncm2) & ~fixed
    at_ub = (sigma >= ub - tol.active_Ncm2) & ~at_lb & ~fixed
    free = ~(at_lb | at_ub | fixed)
    out = np.empty(A.shape[0])
    for f in range(A.shape[0]):
        af = A[f][:, free[f]]
        if af.shape[1]:
            lam, *_ = np.linalg.lstsq(af.T, grad[f, free[f]], rcond=None)
        else:
            lam = np.zeros(A.shape[1])
        reduced = grad[f] - A[f].T @ lam
        worst = np.concatenate([np.abs(reduced[free[f]]), np.maximum(-reduced[at_lb[f]], 0.0),
                                np.maximum(reduced[at_ub[f]], 0.0), [0.0]])
        out[f] = worst.max() / max(1.0, np.abs(grad[f, ~fixed[f]]).max(initial=0.0))
    return out


def certify(A, b, lb, ub, sigma, tol: Tolerances = TOLERANCES):
    """Our own acceptance test per frame: (residual (F,), violation (F,), passed (F,) bool)."""
    res = residual_inf(A, sigma, b)
    viol = bound_violation(sigma, lb, ub)
    scale = np.maximum(1.0, np.max(np.abs(b), axis=1))
    ok = np.isfinite(res) & (res <= tol.residual_rel * scale) & (viol <= tol.bound_Ncm2)
    return res, viol, ok

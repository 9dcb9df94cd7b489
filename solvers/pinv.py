"""The note's pseudoinverse method with serial elimination (Yamaguchi, Moran and Si 1995).

Per frame, ``x = A+ b`` with ``A+ = A^T (A A^T)^-1`` (eq. 12), solved through the n x n
system ``(A A^T) y = b``, ``x = A^T y``.  Then, serially:

1. *Negative stresses* (the note): while some muscle's physical stress is below ``xi``
   (default -0.01 N/cm^2), the muscle with the most negative stress has its column of A
   divided by ``Z`` (default 1000) and the system is solved again.  A scaled muscle stays
   scaled; the physical stress of a muscle whose column was divided by Z is ``x_k / Z``.
   If an already scaled muscle is again the most negative below ``xi`` it is divided by Z
   once more (recorded again).  ``Z = inf`` removes the column outright (hard removal).
2. *Saturation* ("a similar iterative algorithm ... greater strength than a given muscle
   can deliver"), our reading: when no stress is below ``xi`` but some exceed ``ub`` by
   more than ``saturation_tol``, the muscle with the largest excess is fixed at ``ub``, its
   contribution ``A_k ub_k`` is moved into ``b``, and step 1 resumes on the rest.

Everything is batched over frames (stacked numpy, no Python loop per frame): each pass
solves every frame still iterating at once.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from solvers.base import BatchSolution, Solution, Status

#: Smallest eigenvalue ratio of A A^T accepted as full rank.
RANK_RTOL = 1e-13


@dataclass(frozen=True)
class PinvSettings:
    xi_Ncm2: float = -0.01
    Z: float = 1000.0
    saturation: bool = True
    saturation_tol_Ncm2: float = 1e-9
    max_iterations: int = 200


class PinvSolver:
    """``pinv``: the note's method.  ``solve_frames`` is batched; ``solve_frame`` is F = 1."""

    name = "pinv"
    description = "pseudoinverse A+ = A^T (A A^T)^-1 with the note's serial elimination (Z, xi)"

    def __init__(self, settings: PinvSettings | None = None, **overrides):
        base = settings or PinvSettings()
        self.settings = PinvSettings(**{**base.__dict__, **overrides})
        if not self.settings.Z > 1:
            raise ValueError(f"pinv: Z must be > 1 (got {self.settings.Z})")

    def setup(self, n: int, m: int) -> None:
        """Nothing to build: the method is closed form."""

    def solve_frame(self, A, b, lb, ub) -> Solution:
        out = self.solve_frames(A[None], b[None], lb[None], ub[None])
        return Solution(out.sigma_Ncm2[0], out.status[0], int(out.iterations[0]),
                        out.time_solve_s, out.messages[0], out.info[0])

    def solve_frames(self, A, b, lb, ub) -> BatchSolution:
        """Solve F stacked frames: A (F, n, m), b (F, n), lb/ub (F, m) -> BatchSolution."""
        start = time.perf_counter()
        s = self.settings
        A = np.asarray(A, dtype=float)
        b = np.asarray(b, dtype=float)
        ub = np.asarray(ub, dtype=float)
        frames, n, m = A.shape
        scale = np.ones((frames, m))
        fixed = np.zeros((frames, m), dtype=bool)
        fixed_val = np.zeros((frames, m))
        sigma = np.zeros((frames, m))
        iterations = np.zeros(frames, dtype=int)
        status = [Status.SOLVED] * frames
        eliminated: list[list[int]] = [[] for _ in range(frames)]
        saturated: list[list[int]] = [[] for _ in range(frames)]
        active = np.arange(frames)
        bad_input = ~(np.isfinite(A).all(axis=(1, 2)) & np.isfinite(b).all(axis=1))
        for f in np.flatnonzero(bad_input):
            status[f] = Status.INVALID_INPUT
        sigma[bad_input] = np.nan
        active = active[~bad_input]
        for _ in range(s.max_iterations):
            if active.size == 0:
                break
            col = np.where(fixed[active], 0.0, scale[active])
            a_s = A[active] * col[:, None, :]
            rhs = b[active] - np.einsum("fnm,fm->fn", A[active], fixed_val[active])
            gram = a_s @ a_s.transpose(0, 2, 1)
            eig = np.linalg.eigvalsh(gram)
            singular = eig[:, 0] <= RANK_RTOL * np.maximum(eig[:, -1], 1e-300)
            if singular.any():
                lost = active[singular]
                for f in lost:
                    status[f] = Status.INFEASIBLE if fixed[f].any() else Status.RANK_DEFICIENT
                sigma[lost] = np.nan
                keep = ~singular
                active, a_s, rhs, gram, col = active[keep], a_s[keep], rhs[keep], gram[keep], col[keep]
                if active.size == 0:
                    break
            y = np.linalg.solve(gram, rhs[:, :, None])[:, :, 0]
            x = np.einsum("fnm,fn->fm", a_s, y)
            phys = np.where(fixed[active], fixed_val[active], x * col)
            sigma[active] = phys
            iterations[active] += 1
            candidates = np.where(fixed[active], np.inf, phys)
            k_neg = np.argmin(candidates, axis=1)
            has_neg = candidates[np.arange(active.size), k_neg] < s.xi_Ncm2
            excess = np.where(fixed[active], -np.inf, phys - ub[active])
            k_sat = np.argmax(excess, axis=1)
            has_sat = (~has_neg & s.saturation
                       & (excess[np.arange(active.size), k_sat] > s.saturation_tol_Ncm2))
            for f, k in zip(active[has_neg], k_neg[has_neg]):
                scale[f, k] /= s.Z
                eliminated[f].append(int(k))
            for f, k in zip(active[has_sat], k_sat[has_sat]):
                fixed[f, k] = True
                fixed_val[f, k] = ub[f, k]
                saturated[f].append(int(k))
            active = active[has_neg | has_sat]
        for f in active:
            status[f] = Status.FAILED
        elapsed = time.perf_counter() - start
        messages = []
        for f in range(frames):
            msg = ""
            if status[f] is Status.RANK_DEFICIENT:
                msg = f"frame {f}: A A^T is singular (rank < {n}); the pseudoinverse is undefined"
            elif status[f] is Status.INFEASIBLE:
                msg = f"frame {f}: the unsaturated muscles cannot span the DOF after saturation"
            elif status[f] is Status.INVALID_INPUT:
                msg = f"frame {f}: A or b contains NaN or inf"
            elif status[f] is Status.FAILED:
                msg = f"frame {f}: no convergence in {s.max_iterations} iterations"
            messages.append(msg)
        info = [{"eliminated": eliminated[f], "saturated": saturated[f],
                 "scaled": np.flatnonzero(scale[f] < 1).tolist()} for f in range(frames)]
        return BatchSolution(sigma, status, iterations, np.full(frames, elapsed / frames),
                             0.0, elapsed, messages, info)

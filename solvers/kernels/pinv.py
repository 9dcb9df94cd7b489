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
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from problems.errors import UsageError
from problems.frames import FrameError, check_problem_arrays
from problems.schema import within
from solvers.arrays import writable
from solvers.base import BatchSolution, Solution, Status, UnknownBackendError, per_frame_times

#: A A^T counts as singular when a (squared) Cholesky pivot falls below this times its
#: largest diagonal entry; the compiled backend applies the same rule.
RANK_RTOL = 1e-13


def _singular(gram: np.ndarray) -> np.ndarray:
    """Per frame: is any squared Cholesky pivot of ``gram`` (F, n, n) <= RANK_RTOL * max diag?

    The squared pivots are ratios of leading principal minors, ``d_k = D_k / D_(k-1)``.
    """
    n = gram.shape[1]
    minors = np.stack([np.linalg.det(gram[:, :k, :k]) for k in range(1, n + 1)], axis=1)
    prev = np.concatenate([np.ones((gram.shape[0], 1)), minors[:, :-1]], axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        pivots = np.where(prev > 0, minors / prev, -np.inf)
    biggest = np.max(np.diagonal(gram, axis1=1, axis2=2), axis=1)
    return ~np.all(pivots > RANK_RTOL * biggest[:, None], axis=1)


BACKENDS = {"numba": "compiled loops over frames (numba; one thread below 50,000 frames, chunks in parallel above); "
                     "the fast path",
            "numpy": "stacked numpy over all frames at once; the independent reference"}
_STATUS = {0: Status.SOLVED, 1: Status.RANK_DEFICIENT, 2: Status.INFEASIBLE, 3: Status.FAILED,
           4: Status.INVALID_INPUT}


#: The most negative elimination threshold accepted: pinv's answer may hold stresses down to
#: xi (its certificate's bound tolerance), so a larger |xi| would pass negative muscle forces.
XI_MIN_NCM2 = -1.0


@dataclass(frozen=True)
class PinvSettings:
    xi_Ncm2: float = field(default=-0.01, metadata=within(XI_MIN_NCM2, 0.0))
    Z: float = field(default=1000.0, metadata=within(1.0, low_open=True))
    saturation: bool = True
    saturation_tol_Ncm2: float = field(default=1e-7, metadata=within(0.0, 1e3))
    max_iterations: int = field(default=200, metadata=within(1, 1_000_000))


class _FrameInfo(Sequence):
    """Per-frame records of the compiled kernel (eliminated and saturated muscles in order,
    scaled columns), kept as the kernel's arrays and turned into dicts when read: a batched
    solve of 601 frames does not spend a third of its time building dicts nobody asked for."""

    def __init__(self, elim: np.ndarray, sat: np.ndarray, counts: np.ndarray):
        self._elim, self._sat, self._counts = elim, sat, counts

    def __len__(self) -> int:
        return len(self._counts)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self[f] for f in range(*index.indices(len(self)))]
        f = range(len(self))[index]
        ne, ns = int(self._counts[f, 0]), int(self._counts[f, 1])
        e = self._elim[f, :ne].tolist()
        return {"eliminated": e, "saturated": self._sat[f, :ns].tolist(), "scaled": sorted(set(e))}


class PinvSolver:
    """``pinv``: the note's method.  ``solve_frames`` is batched; ``solve_frame`` is F = 1."""

    name = "pinv"
    description = "pseudoinverse A+ = A^T (A A^T)^-1 with the note's serial elimination (Z, xi)"

    def __init__(self, settings: PinvSettings | None = None, backend: str = "numba", **overrides):
        base = settings or PinvSettings()
        unknown = set(overrides) - set(base.__dict__)
        if unknown:
            raise UsageError(f"pinv: unknown setting(s) {', '.join(sorted(unknown))} "
                             f"(valid: {', '.join(base.__dict__)})")
        self.settings = s = PinvSettings(**{**base.__dict__, **overrides})
        for name in ("Z", "xi_Ncm2", "saturation_tol_Ncm2"):
            value = getattr(s, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or np.isnan(value):
                raise UsageError(f"pinv: {name} must be a number (got {value!r})")
        if not s.Z > 1:  # Z = inf is hard removal, the limit the note's Z approximates
            raise UsageError(f"pinv: Z must be > 1 (got {s.Z})")
        if not XI_MIN_NCM2 <= s.xi_Ncm2 <= 0:
            raise UsageError(f"pinv: xi_Ncm2 must be in [{XI_MIN_NCM2:g}, 0] N/cm^2 (got {s.xi_Ncm2}): "
                             "stresses down to xi are accepted as the method's answer")
        if not s.saturation_tol_Ncm2 >= 0:
            raise UsageError(f"pinv: saturation_tol_Ncm2 must be >= 0 (got {s.saturation_tol_Ncm2})")
        if isinstance(s.max_iterations, bool) or not isinstance(s.max_iterations, int) or s.max_iterations < 1:
            raise UsageError(f"pinv: max_iterations must be an integer >= 1 (got {s.max_iterations!r})")
        if not isinstance(s.saturation, bool):
            raise UsageError(f"pinv: saturation must be true or false (got {s.saturation!r})")
        if backend not in BACKENDS:
            raise UnknownBackendError(f"pinv: unknown backend '{backend}' (valid: {', '.join(BACKENDS)})")
        self.backend = backend

    def setup(self, n: int, m: int) -> None:
        """The method is closed form; for the compiled backend this loads (or JIT-compiles)
        the kernel on a tiny frame and solves a few random frames of the case's size, so that compilation and
        whatever a first batch costs count as setup, not as solve time."""
        if self.backend == "numba":
            from solvers.jit_cache import healed
            from solvers.kernels import pinv_compiled
            from solvers.kernels.pinv_compiled import pinv_frames, pinv_one

            a = np.eye(n, m) + 0.1

            def warm() -> None:
                pinv_one(a, np.ones(n), np.full(m, 30.0), *self._args())
                pinv_frames(a[None], np.ones((1, n)), np.full((1, m), 30.0), *self._args(), threads=1)
                pinv_frames(a[None], np.ones((1, n)), np.full((1, m), 30.0), *self._args(), threads=2)

            healed(pinv_compiled, warm)  # a damaged cache is rebuilt, not an error row
            from solvers.kernels.dual_newton import warm_frames

            frames = warm_frames(n, m)
            if frames is not None:
                # a batch of real-looking frames through the whole path (eliminations, Sherman-Morrison steps,
                # refactorisations, the records): on the salute a first batch after a warm-up on one easy frame
                # still took ~1.3 ms more than the next (bench perf --harness: 1.29x its kernel's time)
                A, b, _, ub = frames
                self.solve_frames(A, b, np.zeros_like(ub), ub)

    def _args(self):
        s = self.settings
        return (float(s.xi_Ncm2), float(s.Z), bool(s.saturation), float(s.saturation_tol_Ncm2),
                int(s.max_iterations))

    def solve_frame(self, A, b, lb, ub) -> Solution:
        """One frame (the tracking loop's call): the same checks as ``solve_frames``, in the
        few numpy calls a single frame can afford."""
        A, b, lb, ub = (writable(x) for x in (A, b, lb, ub))  # one type for numba
        if A.ndim != 2 or b.shape != A.shape[:1] or lb.shape != A.shape[1:] or ub.shape != A.shape[1:]:
            check_problem_arrays(A[None], b[None], lb[None], ub[None], "pinv", finite=False)  # names it
            raise FrameError(f"pinv: A must be (n, m) with b (n,), lb and ub (m,); got {A.shape}, {b.shape}, "
                             f"{lb.shape}, {ub.shape}")
        if lb.any():
            raise FrameError(f"pinv: lb must be 0 (the note's method only removes negative stresses); "
                             f"got {lb[lb != 0][0]}")
        if not (ub >= 0).all():  # lb = 0: ub >= lb, and no NaN
            check_problem_arrays(A[None], b[None], lb[None], ub[None], "pinv", finite=False)
        if self.backend == "numba":
            from solvers.kernels.pinv_compiled import pinv_one

            start = time.perf_counter()
            sigma, st, it, elim, sat = pinv_one(A, b, ub, *self._args())
            elapsed = time.perf_counter() - start
            status = _STATUS[int(st)]
            return Solution(sigma, status, int(it), elapsed, _message(status, 0, A.shape[0], self.settings),
                            _info(elim, sat))
        out = self.solve_frames(A[None], b[None], lb[None], ub[None])
        return Solution(out.sigma_Ncm2[0], out.status[0], int(out.iterations[0]),
                        out.time_solve_s, out.messages[0], out.info[0])

    def solve_frames(self, A, b, lb, ub) -> BatchSolution:
        """Solve F stacked frames: A (F, n, m), b (F, n), lb/ub (F, m) -> BatchSolution.
        Shapes are checked and ``lb`` must be 0 (the note's method only removes negative
        stresses); a frame with NaN or inf in A or b gets the status ``invalid_input``."""
        A, b, lb, ub = (writable(x) for x in (A, b, lb, ub))  # one type for numba
        check_problem_arrays(A, b, lb, ub, "pinv", finite=False)
        if np.any(lb != 0):
            f, j = (int(v) for v in np.argwhere(lb != 0)[0])
            raise FrameError(f"pinv: lb must be 0 (the note's method only removes negative stresses); "
                             f"lb = {lb[f, j]} at frame {f}, muscle {j}")
        if A.shape[0] == 0:
            return BatchSolution.empty(A.shape[2])
        if self.backend == "numba":
            return self._solve_frames_compiled(A, b, ub)
        return self._solve_frames_numpy(A, b, ub)

    def _solve_frames_compiled(self, A, b, ub) -> BatchSolution:
        from solvers.kernels.pinv_compiled import pinv_frames

        start = time.perf_counter()
        sigma, st, it, elim, sat, counts = pinv_frames(A, b, ub, *self._args())  # writable C arrays (solve_frames)
        frames, n = A.shape[:2]
        codes = st.tolist()
        status = [_STATUS[v] for v in codes]
        messages = [_message(status[f], f, n, self.settings) if codes[f] else "" for f in range(frames)]
        info = _FrameInfo(elim, sat, counts)
        elapsed = time.perf_counter() - start
        return BatchSolution(sigma, status, it, per_frame_times(elapsed, frames), 0.0, elapsed,
                             messages, info)

    def _solve_frames_numpy(self, A, b, ub) -> BatchSolution:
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
            singular = _singular(gram)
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
        messages = [_message(status[f], f, n, s) for f in range(frames)]
        info = [{"eliminated": eliminated[f], "saturated": saturated[f],
                 "scaled": np.flatnonzero(scale[f] < 1).tolist()} for f in range(frames)]
        return BatchSolution(sigma, status, iterations, per_frame_times(elapsed, frames),
                             0.0, elapsed, messages, info)


def _message(status: Status, f: int, n: int, s: PinvSettings) -> str:
    if status is Status.RANK_DEFICIENT:
        return f"frame {f}: A A^T is singular (rank < {n}); the pseudoinverse is undefined"
    if status is Status.INFEASIBLE:
        return f"frame {f}: the unsaturated muscles cannot span the DOF after saturation"
    if status is Status.INVALID_INPUT:
        return f"frame {f}: A or b contains NaN or inf"
    if status is Status.FAILED:
        return f"frame {f}: no convergence in {s.max_iterations} iterations"
    return ""


def _info(elim: np.ndarray, sat: np.ndarray) -> dict:
    """Per-frame record from the compiled kernel's index arrays (in elimination order)."""
    eliminated = elim.tolist()
    return {"eliminated": eliminated, "saturated": sat.tolist(), "scaled": sorted(set(eliminated))}

"""Exact static optimisation, p = 2: ``min sum sigma^2  s.t.  A sigma = b, 0 <= sigma (<= ub)``.

``qp_nonneg`` drops the upper bound (the problem the note's heuristic approximates);
``qp_bounded`` keeps ``sigma <= ub``.  Backends: our batched dual Newton (``dual_newton``,
the default and fastest), every qpsolvers backend installed, OSQP with a persistent
warm-started solver object (``osqp_warm``), and cvxpy with a parameterised (DPP) problem
built once (``cvxpy``).  Each answer is judged by our own certificate (``solvers.base``).
"""

from __future__ import annotations

import time
import warnings

import numpy as np

from problems.errors import UsageError
from problems.frames import check_problem_arrays
from solvers.base import TOLERANCES, BatchSolution, Solution, Status, UnknownBackendError, certify, per_frame_times
from solvers.kernels.dual_newton import solve_dual
from solvers.kernels.feasibility import min_residual, reserve_accelerations, with_reserves

#: A frame HiGHS has not solved in this many seconds is a failed frame: its QP solver never ends on some frames
#: with unbounded reserves 1e2-1e4 below the muscles (bench scale's actuator-heavy 23 x 121: still running after
#: 20 s and after 10 minutes, where DAQP takes 0.2 ms).
HIGHS_TIME_LIMIT_S = 5.0
#: Tight options per qpsolvers backend, so that every backend is exact to ~1e-9.
QPSOLVERS_OPTIONS = {
    "daqp": {},
    "quadprog": {},
    "proxqp": {"eps_abs": 1e-10, "eps_rel": 0.0},
    "osqp": {"eps_abs": 1e-10, "eps_rel": 1e-10, "polishing": True, "max_iter": 200000,
             "verbose": False, "raise_error": False},
    "clarabel": {"tol_gap_abs": 1e-11, "tol_gap_rel": 1e-11, "tol_feas": 1e-11},
    "highs": {"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10,
              "output_flag": False, "time_limit": HIGHS_TIME_LIMIT_S},
    "piqp": {"eps_abs": 1e-10, "eps_rel": 1e-12},
    "scs": {"eps_abs": 1e-9, "eps_rel": 1e-9, "max_iters": 200000},
}
OWN_BACKENDS = {
    "dual_newton": "our batched semismooth Newton on the n x n dual (exact; compiled, numba)",
    "dual_newton_numpy": "the same iteration in numpy (the independent reference for the compiled one)",
    "osqp_warm": "OSQP solver object kept across frames, warm-started unless warm=False (eps 1e-10, polish)",
    "cvxpy": "cvxpy DPP problem built once, parameters updated per frame (Clarabel)",
}


def qpsolvers_backends() -> list[str]:
    import qpsolvers

    return [b for b in QPSOLVERS_OPTIONS if b in qpsolvers.available_solvers]


def backend_names() -> list[str]:
    """The backends that run here: ours and the qpsolvers ones installed."""
    return list(OWN_BACKENDS) + qpsolvers_backends()


def known_backend_names() -> list[str]:
    """Every backend the suite knows, installed or not (one not installed gives a skipped row saying what to
    install: :func:`backend_unavailable`)."""
    return list(OWN_BACKENDS) + list(QPSOLVERS_OPTIONS)


def backend_unavailable(backend: str) -> str | None:
    """Why a known backend cannot run here (its package is not installed), or None."""
    if backend in QPSOLVERS_OPTIONS and backend not in qpsolvers_backends():
        # qpsolvers names an extra after each solver it wraps
        return f"qpsolvers finds no '{backend}' here: pip install 'qpsolvers[{backend}]'"
    return None


def judge(A, b, lb, ub, sigma, solver_ok: np.ndarray, first_frame: int = 0,
          converged: np.ndarray | None = None) -> tuple[list[Status], list[str]]:
    """Per-frame status from our certificate; a failed frame is checked for feasibility.
    Messages number the frames from ``first_frame`` (a per-frame call passes its index).
    ``converged``: frames whose own test is stricter than the certificate (the dual Newton
    stops at ||A s - b||_inf <= 1e-12 max(1, ||b||_inf) with s clipped into [lb, ub]); only the
    others are checked here (the harness certifies every frame again)."""
    todo = np.arange(A.shape[0]) if converged is None else np.flatnonzero(~converged)
    ok = np.ones(A.shape[0], dtype=bool)
    res = np.zeros(A.shape[0])
    viol = np.zeros(A.shape[0])
    if todo.size:
        sub = np.where(np.isfinite(sigma[todo]), sigma[todo], np.nan)
        res[todo], viol[todo], ok[todo] = certify(A[todo], b[todo], lb[todo], ub[todo], np.nan_to_num(sub, nan=0.0))
        ok[todo] &= np.isfinite(sub).all(axis=1)
    statuses = [Status.SOLVED] * len(ok)
    messages = [""] * len(ok)
    for f in np.flatnonzero(~ok):  # only the frames that failed: an LP each
        shortfall = min_residual(A[f], b[f], lb[f], ub[f])
        scale = max(1.0, float(np.abs(b[f]).max()))
        if shortfall > TOLERANCES.residual_rel * scale:
            statuses[f] = Status.INFEASIBLE
            messages[f] = (f"frame {first_frame + f}: infeasible; smallest reachable ||A s - b||_inf = "
                           f"{shortfall:.3g} rad/s^2")
        else:
            statuses[f] = Status.INACCURATE if solver_ok[f] else Status.FAILED
            messages[f] = f"frame {first_frame + f}: residual {res[f]:.3g}, bound violation {viol[f]:.3g}"
    return statuses, messages


#: OSQP's own infinity (OSQP_INFTY): bounds at or beyond it are no bounds.
OSQP_INFINITY = 1e30
#: A cvxpy Parameter cannot hold inf: an absent bound stands in as this stress, far beyond any
#: a muscle or declared actuator reaches in these problems.
CVXPY_UNBOUNDED_NCM2 = 1e6

class QPSolver:
    """Per-frame exact QP.  ``solve_frames`` works on stacked frames (F, n, m)."""

    def __init__(self, bounded: bool = True, backend: str = "dual_newton", warm: bool = True,
                 reserve_weight: float | None = None):
        names = backend_names()
        if backend not in names:
            why = backend_unavailable(backend)
            raise UnknownBackendError(f"QP backend '{backend}': {why}" if why else
                                      f"unknown QP backend '{backend}' (valid: {', '.join(names)})")
        self.bounded = bounded
        self.backend = backend
        self.warm = warm
        self.name = "qp_bounded" if bounded else "qp_nonneg"
        self.description = ("exact QP: min sum s^2, A s = b, 0 <= s <= ub" if bounded
                            else "exact QP: min sum s^2, A s = b, s >= 0")
        self._impl = None
        self._last: np.ndarray | None = None
        #: With a weight w, acceleration reserves r (rad/s^2) join the problem at cost w r^2 so
        #: that a frame the muscles cannot produce still gets an answer; ``info`` reports them.
        self.reserve_weight = reserve_weight
        if reserve_weight is not None and not (np.isfinite(reserve_weight) and reserve_weight > 0):
            raise UsageError(f"reserve_weight must be finite and > 0, got {reserve_weight}")

    # -- interface ---------------------------------------------------------------------
    def setup(self, n: int, m: int) -> None:
        """Build persistent solver objects (timed as setup by the harness)."""
        if self.backend == "dual_newton":
            from solvers.kernels.dual_newton_compiled import warm_up

            warm_up(n, m, 2.0)
        if self.backend == "osqp_warm":
            self._impl = _OsqpWarm(n, m, warm=self.warm)
        elif self.backend == "cvxpy":
            self._impl = _CvxpyDpp(n, m, bounded=self.bounded, p=2)
        self._last = None
        if self.backend in ("dual_newton", "dual_newton_numpy"):
            from solvers.kernels.dual_newton import warm_frames

            frames = warm_frames(n, m)
            if frames is not None:  # the whole path a batch takes, loaded here: set-up, not solve time
                self.solve_frames(*frames)
            self._last = None  # nothing of the warm frames carries into the case's

    def _bounds(self, ub: np.ndarray) -> np.ndarray:
        return ub if self.bounded else np.full_like(ub, np.inf)

    def problem_bounds(self, lb: np.ndarray, ub: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The bounds of the problem this solver solves (``qp_nonneg``: no upper bound), which
        the harness certifies against; a stress above ``ub`` shows as activation over 1."""
        return lb, self._bounds(np.asarray(ub, dtype=float))

    def solve_frames(self, A, b, lb, ub) -> BatchSolution:
        A, b, lb = (np.asarray(x, dtype=float) for x in (A, b, lb))
        check_problem_arrays(A, b, lb, np.asarray(ub, dtype=float), self.name)
        if A.shape[0] == 0:
            return BatchSolution.empty(A.shape[2])
        if self.reserve_weight is None:
            return self._solve_frames(A, b, lb, ub)
        m = A.shape[2]
        a_aug, ub_aug = with_reserves(A, self._bounds(np.asarray(ub, dtype=float)), self.reserve_weight)
        lb_aug = np.concatenate([lb, np.zeros((lb.shape[0], ub_aug.shape[1] - m))], axis=1)
        out = self._solve_frames(a_aug, b, lb_aug, ub_aug, augmented=True)
        reserves = reserve_accelerations(out.sigma_Ncm2, m, self.reserve_weight)
        out.sigma_Ncm2 = out.sigma_Ncm2[:, :m]
        out.info = [{**i, "reserve_rad_s2": r.tolist()} for i, r in zip(out.info, reserves)]
        return out

    def _solve_frames(self, A, b, lb, ub, augmented: bool = False) -> BatchSolution:
        ub = np.asarray(ub, dtype=float) if augmented else self._bounds(np.asarray(ub, dtype=float))
        t0 = time.perf_counter()
        if self.backend in ("dual_newton", "dual_newton_numpy"):
            sigma, _, iters, conv = solve_dual(A, b, ub, p=2, lb=lb, compiled=self.backend == "dual_newton")
            elapsed = time.perf_counter() - t0
            statuses, messages = judge(A, b, lb, ub, sigma, conv, converged=conv)
            return BatchSolution(sigma, statuses, iters, per_frame_times(elapsed, A.shape[0]),
                                 0.0, elapsed, messages, [{} for _ in statuses])
        if self.backend in ("osqp_warm", "cvxpy") and (self._impl is None or self._impl.shape != A.shape[1:]):
            self.setup(A.shape[1], A.shape[2])
        sols = [self._solve_one(A[f], b[f], lb[f], ub[f], frame=f) for f in range(A.shape[0])]
        return BatchSolution.from_solutions(sols, 0.0, time.perf_counter() - t0)

    def solve_frame(self, A, b, lb, ub) -> Solution:
        check_problem_arrays(np.asarray(A, dtype=float)[None], np.asarray(b, dtype=float)[None],
                             np.asarray(lb, dtype=float)[None], np.asarray(ub, dtype=float)[None], self.name)
        if self.reserve_weight is not None:
            out = self.solve_frames(A[None], b[None], lb[None], ub[None])
            return Solution(out.sigma_Ncm2[0], out.status[0], int(out.iterations[0]), out.time_solve_s,
                            out.messages[0], out.info[0])
        return self._solve_one(A, b, lb, self._bounds(np.asarray(ub, dtype=float)))

    def _solve_one(self, A, b, lb, ub, frame: int = 0) -> Solution:
        t0 = time.perf_counter()
        try:
            if self.backend in ("dual_newton", "dual_newton_numpy"):
                sigma, _, iters, conv = solve_dual(A[None], b[None], ub[None], p=2, lb=lb[None],
                                                   compiled=self.backend == "dual_newton")
                sigma, iters, ok = sigma[0], int(iters[0]), bool(conv[0])
            elif self.backend in ("osqp_warm", "cvxpy"):
                if self._impl is None:
                    self.setup(*A.shape)
                sigma, iters, ok = self._impl.solve(A, b, ub, lb)
            else:
                sigma, iters, ok = self._qpsolvers(A, b, lb, ub)
            message = ""
        except Exception as exc:  # a backend's crash is a failed frame, not a dead run
            sigma, iters, ok, message = np.full(A.shape[1], np.nan), 0, False, repr(exc)
        elapsed = time.perf_counter() - t0
        if sigma is None:
            sigma = np.full(A.shape[1], np.nan)
        statuses, messages = judge(A[None], b[None], lb[None], ub[None], sigma[None],
                                   np.array([ok]), first_frame=frame)
        if self.warm and statuses[0] is Status.SOLVED:
            self._last = sigma
        return Solution(sigma, statuses[0], iters, elapsed, message or messages[0])

    def _qpsolvers(self, A, b, lb, ub):
        import qpsolvers

        m = A.shape[1]
        # Infinite bounds go to qpsolvers as they are (unbounded actuators): a large finite stand-in
        # (1e20) made PIQP return a feasible, far from optimal point that it called solved.
        ub_q = None if not np.isfinite(ub).any() else ub
        lb_q = None if not np.isfinite(lb).any() else lb
        problem = qpsolvers.Problem(2.0 * np.eye(m), np.zeros(m), None, None, A, b, lb_q, ub_q)
        init = self._last if (self.warm and self._last is not None) else None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # qpsolvers' sparse-conversion and warm-start notes
            sol = qpsolvers.solve_problem(problem, solver=self.backend, initvals=init,
                                          **QPSOLVERS_OPTIONS[self.backend])
        return sol.x, _iterations(sol.extras), bool(sol.found)


def _iterations(extras) -> int:
    """Iteration count from a qpsolvers ``extras`` dict, whatever the backend calls it."""
    if not isinstance(extras, dict):
        return 0
    for key in ("iter", "iterations", "num_iter", "iter_count"):
        if key in extras:
            value = np.asarray(extras[key]).ravel()
            return int(value[0]) if value.size else 0
    info = extras.get("info")
    return int(getattr(info, "iter", 0) or 0)


class _OsqpWarm:
    """One OSQP object for all frames; A's values and the bounds are updated per frame."""

    def __init__(self, n: int, m: int, warm: bool = True):
        import osqp
        from scipy import sparse

        self.n, self.m = n, m
        self.shape = (n, m)
        p_mat = sparse.triu(2.0 * sparse.eye(m), format="csc")
        dense = np.vstack([np.ones((n, m)), np.eye(m)])
        self.c_mat = sparse.csc_matrix(dense)
        self.solver = osqp.OSQP()
        self.solver.setup(p_mat, np.zeros(m), self.c_mat, np.zeros(n + m), np.ones(n + m),
                          eps_abs=1e-10, eps_rel=1e-10, polishing=True, max_iter=200000,
                          verbose=False, warm_starting=warm)
        # Column-major positions of A's entries inside the stacked constraint matrix.
        self._rows = self.c_mat.indices
        self._mask = self._rows < n

    def solve(self, A, b, ub, lb):
        values = np.empty(self.c_mat.nnz)
        cols = np.repeat(np.arange(self.m), np.diff(self.c_mat.indptr))
        values[self._mask] = A[self._rows[self._mask], cols[self._mask]]
        values[~self._mask] = 1.0
        lower = np.concatenate([b, np.where(np.isfinite(lb), lb, -OSQP_INFINITY)])
        upper = np.concatenate([b, np.where(np.isfinite(ub), ub, OSQP_INFINITY)])
        self.solver.update(Ax=values, l=lower, u=upper)
        res = self.solver.solve(raise_error=False)  # a failure is a status, as before (no warning)
        ok = res.info.status_val in (1, 2)  # solved, solved inaccurate
        return res.x, int(res.info.iter), ok


class _CvxpyDpp:
    """cvxpy problem with Parameters A, b, ub (and lb where a frame has lb != 0): canonicalised
    once per variant, re-solved per frame."""

    def __init__(self, n: int, m: int, bounded: bool, p: float):
        self.n, self.m, self.p = n, m, p
        self.bounded = bounded
        self.shape = (n, m)
        self._variants: dict[bool, tuple] = {}

    def _variant(self, general_lb: bool):
        import cvxpy as cp

        if general_lb not in self._variants:
            n, m, p = self.n, self.m, self.p
            # With lb = 0 the variable is declared nonnegative; with a general lb (negative
            # for declared actuators) it is bounded by a parameter and costs |sigma|^p.
            sigma = cp.Variable(m) if general_lb else cp.Variable(m, nonneg=True)
            a, b, ub = cp.Parameter((n, m)), cp.Parameter(n), cp.Parameter(m, nonneg=True)
            lb = cp.Parameter(m) if general_lb else None
            cons = [a @ sigma == b]
            if general_lb:
                cons.append(sigma >= lb)
            if self.bounded:
                cons.append(sigma <= ub)
            body = cp.abs(sigma) if general_lb else sigma
            cost = cp.sum_squares(sigma) if p == 2 else cp.sum(cp.power(body, p))
            self._variants[general_lb] = (cp.Problem(cp.Minimize(cost), cons), sigma, a, b, ub, lb)
        return self._variants[general_lb]

    def solve(self, A, b, ub, lb):
        import cvxpy as cp

        general = bool(np.any(lb != 0))
        problem, sigma, a_par, b_par, ub_par, lb_par = self._variant(general)
        a_par.value, b_par.value = A, b
        ub_par.value = np.where(np.isfinite(ub), np.maximum(ub, 0.0), CVXPY_UNBOUNDED_NCM2)
        if general:
            lb_par.value = np.where(np.isfinite(lb), lb, -CVXPY_UNBOUNDED_NCM2)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # cvxpy's "may be inaccurate": our certificate judges
            problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11)
        ok = problem.status in ("optimal", "optimal_inaccurate")
        iters = int(problem.solver_stats.num_iters or 0)
        return sigma.value, iters, ok

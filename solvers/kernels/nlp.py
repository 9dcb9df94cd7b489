"""Nonlinear criterion: ``min sum |sigma|^p  s.t.  A sigma = b, lb <= sigma <= ub`` (eq. 1).

``nlp_p3`` is p = 3, the criterion Crowninshield and Brand preferred.  Backends:

* ``dual_newton``: our batched exact dual Newton (``solvers.kernels.dual_newton``), general p > 1;
* ``casadi``: CasADi + IPOPT (exact Hessian), built once, warm-started from the last frame;
* ``cvxpy``: cvxpy DPP problem with ``power(sigma, p)`` (a power cone), Clarabel.

``p = 1`` and ``p = inf`` (min/max stress) are linear programs (:func:`solve_lp`).
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import linprog

from problems.frames import check_problem_arrays
from solvers.base import BatchSolution, Solution, per_frame_times
from solvers.kernels.dual_newton import solve_dual
from solvers.kernels.qp import UnknownBackendError, _CvxpyDpp, judge

NLP_BACKENDS = {
    "dual_newton": "our batched dual Newton, exact, any p > 1 (compiled for p <= 4)",
    "dual_newton_numpy": "the same iteration in numpy (the independent reference)",
    "casadi": "CasADi + IPOPT (exact Hessian, tol 1e-14, bounds not relaxed), built once, warm-started",
    "cvxpy": "cvxpy DPP problem with a power cone (Clarabel)",
}


class NLPSolver:
    def __init__(self, p: float = 3.0, backend: str = "dual_newton", warm: bool = True):
        if backend not in NLP_BACKENDS:
            raise UnknownBackendError(f"unknown NLP backend '{backend}' "
                                      f"(valid: {', '.join(NLP_BACKENDS)})")
        if not p > 1:
            raise ValueError(f"NLPSolver needs p > 1 (got {p}); use solve_lp for p = 1 or inf")
        self.p, self.backend, self.warm = float(p), backend, warm
        self.name = "nlp_p3" if p == 3 else f"nlp_p{p:g}"
        self.description = f"exact min sum |s|^{p:g}, A s = b, lb <= s <= ub"
        self._impl = None
        self._last = None

    def setup(self, n: int, m: int) -> None:
        if self.backend == "dual_newton" and self.p <= 4.0:
            from solvers.kernels.dual_newton_compiled import warm_up

            warm_up(n, m, self.p)
        if self.backend == "dual_newton" and self.p > 2.0:
            from solvers.kernels.primal_newton import warm_up as warm_up_primal

            warm_up_primal(n, m, self.p)
        if self.p != 2.0 and self.backend in ("dual_newton", "dual_newton_numpy") or self.backend == "casadi":
            from solvers.kernels.presolve import warm_up as warm_up_presolve

            warm_up_presolve()
        if self.backend in ("dual_newton", "dual_newton_numpy"):
            from solvers.kernels.dual_newton import warm_frames

            frames = warm_frames(n, m)
            if frames is not None:  # the whole path a batch takes, loaded here: set-up, not solve time
                self.solve_frames(*frames)
        if self.backend == "casadi":
            self._impl = _CasadiNlp(n, m, self.p)
        elif self.backend == "cvxpy":
            self._impl = _CvxpyDpp(n, m, bounded=True, p=self.p)
        self._last = None

    def solve_frames(self, A, b, lb, ub) -> BatchSolution:
        A, b, lb, ub = (np.asarray(x, dtype=float) for x in (A, b, lb, ub))
        check_problem_arrays(A, b, lb, ub, self.name)
        if A.shape[0] == 0:
            return BatchSolution.empty(A.shape[2])
        t0 = time.perf_counter()
        if self.backend in ("dual_newton", "dual_newton_numpy"):
            sigma, _, iters, conv = solve_dual(A, b, ub, p=self.p, lb=lb, compiled=self.backend == "dual_newton")
            elapsed = time.perf_counter() - t0
            statuses, messages = judge(A, b, lb, ub, sigma, conv, converged=conv)
            return BatchSolution(sigma, statuses, iters, per_frame_times(elapsed, A.shape[0]),
                                 0.0, elapsed, messages, [{} for _ in statuses])
        if self._impl is None:
            self.setup(A.shape[1], A.shape[2])
        sols = [self.solve_frame(A[f], b[f], lb[f], ub[f]) for f in range(A.shape[0])]
        return BatchSolution.from_solutions(sols, 0.0, time.perf_counter() - t0)

    def solve_frame(self, A, b, lb, ub) -> Solution:
        A, b, lb, ub = (np.asarray(x, dtype=float) for x in (A, b, lb, ub))
        check_problem_arrays(A[None], b[None], lb[None], ub[None], self.name)
        t0 = time.perf_counter()
        message = ""
        try:
            if self.backend in ("dual_newton", "dual_newton_numpy"):
                sigma, _, iters, conv = solve_dual(A[None], b[None], ub[None], p=self.p, lb=lb[None],
                                                   compiled=self.backend == "dual_newton")
                sigma, iters, ok = sigma[0], int(iters[0]), bool(conv[0])
            else:
                if self._impl is None:
                    self.setup(*A.shape)
                if isinstance(self._impl, _CasadiNlp):
                    sigma, iters, ok, message = self._impl.solve(A, b, lb, ub, self._last)
                else:
                    sigma, iters, ok = self._impl.solve(A, b, ub, lb)
        except Exception as exc:  # a backend crash is a failed frame
            sigma, iters, ok, message = None, 0, False, repr(exc)
        if sigma is None:
            sigma = np.full(A.shape[1], np.nan)
        elapsed = time.perf_counter() - t0
        statuses, messages = judge(A[None], b[None], lb[None], ub[None], sigma[None], np.array([ok]))
        if self.warm and np.isfinite(sigma).all():
            self._last = sigma
        return Solution(sigma, statuses[0], iters, elapsed, messages[0] or message)


#: IPOPT as a referee of the exact kernel: bounds not relaxed (its default relaxes them by 1e-8 of
#: their size: violations of ~7e-6 N/cm²), its own gradient-based scaling off (the variables and the cost
#: are scaled here already; on top, it left 4e-4 of the largest stress at p = 10 on gait10dof18musc),
#: a tolerance at rounding's level and no early "acceptable" stop: at p = 10 the small stresses are set
#: by stationarity only at the last digits of the cost's gradient (with tol 1e-12: 1.6e-3 of the largest
#: stress from the dual Newton's answer, whose KKT residual is 1e-13; with these: 3e-5).  IPOPT then
#: often ends on "search direction becomes too small" at the optimum: the certificate judges the point.
IPOPT_REFEREE = {"ipopt.tol": 1e-14, "ipopt.acceptable_iter": 0, "ipopt.bound_relax_factor": 0.0,
                 "ipopt.nlp_scaling_method": "none"}


class _CasadiNlp:
    """IPOPT on parameters (A, b, per-variable scales), built once; ``x0`` warm start from the
    previous frame.  An independent referee of the dual Newton, so built to be exact on gait
    problems too:

    * each variable in its own scale, ``sigma_j = s_j u_j`` with ``s_j = ub_j`` where the bound is
      finite (a muscle: u in [lb/ub, 1]) and the minimum-norm answer's size elsewhere (a reserve or
      residual actuator, whose forces may be 10^4 times a muscle's), the objective divided by its
      value at the minimum-norm answer;
    * a variable that may be negative (a two-sided actuator) split into its positive and negative
      parts, ``u = u+ - u-`` with both >= 0 and ``|u|^p = u+^p + u-^p`` at the optimum: smooth where
      the variable crosses 0, where ``|u|^p`` is not twice differentiable for p < 2;
    * ``bound_relax_factor = 0``: IPOPT's default relaxes every bound by 1e-8 of its size, which in
      one shared scale became bound violations of ~7e-6 N/cm²."""

    def __init__(self, n: int, m: int, p: float):
        self.n, self.m, self.p = n, m, p
        self._solvers: dict[tuple, object] = {}

    def _solver(self, n: int, m: int, free: tuple[int, ...]):
        """The NLP of this size for this set of two-sided variables (built once: a problem's actuators
        are the same on every frame).  Only those get a negative part, so that no power is ever
        evaluated at a fixed 0, where its second derivative is infinite for p < 2."""
        if (n, m, free) in self._solvers:
            return self._solvers[n, m, free]
        import casadi as ca

        p, k = self.p, len(free)
        u = ca.MX.sym("u", m)  # the variables (their positive parts, where two-sided)
        v = ca.MX.sym("v", k)  # the negative parts of the two-sided ones
        par = ca.MX.sym("par", n * m + n + 2 * m)
        a_mat = ca.reshape(par[: n * m], n, m)
        b = par[n * m:n * m + n]
        scale = par[n * m + n:n * m + n + m]
        weight = par[n * m + n + m:]  # per variable, the objective's own units folded in
        scatter = ca.DM(m, k)
        for col, j in enumerate(free):
            scatter[j, col] = 1.0
        # u, v > 0 in the interior point iterates: their powers are smooth there, for every p > 1
        cost = ca.dot(weight, u**p) + (ca.dot(ca.mtimes(scatter.T, weight), v**p) if k else 0)
        sigma_scaled = u - ca.mtimes(scatter, v) if k else u
        nlp = {"x": ca.vertcat(u, v), "p": par, "f": cost, "g": a_mat @ (scale * sigma_scaled) - b}
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": 3000,
                "ipopt.warm_start_init_point": "yes", "ipopt.mu_strategy": "adaptive", **IPOPT_REFEREE}
        self._solvers[n, m, free] = ca.nlpsol("nlp_p", "ipopt", nlp, opts)
        return self._solvers[n, m, free]

    def solve(self, A, b, lb, ub, x0):
        """(sigma, iterations, IPOPT's success, its status) for one frame, on the problem with the
        variables the equations alone fix taken out (:mod:`solvers.kernels.presolve`), as the dual Newton's."""
        from solvers.kernels.presolve import solve_presolved

        said = []

        def one(a, b_, lo, hi, start=None):
            sigma, iters, ok, status = self._solve(a[0], b_[0], lo[0], hi[0], None if start is None else start[0])
            said.append(status)
            return sigma[None], np.full((1, a.shape[1]), np.nan), np.array([iters]), np.array([ok])

        start = None if x0 is None else np.asarray(x0, dtype=float)[None]
        sigma, _, iters, ok = solve_presolved(one, A[None], b[None], lb[None], ub[None], start=start)
        return sigma[0], int(iters[0]), bool(ok[0]), said[0] if said else "fixed by the equations alone"

    def _solve(self, A, b, lb, ub, x0):
        m, p = A.shape[1], self.p
        x_min_norm = A.T @ np.linalg.solve(A @ A.T, b)
        size = max(float(np.abs(x_min_norm).max()), 1e-9)
        bounded = np.isfinite(ub) & (ub > 0)
        with np.errstate(invalid="ignore"):
            scale = np.where(bounded, ub, np.maximum(np.abs(x_min_norm), 1e-3 * size))
        f0 = float(np.sum(np.abs(x_min_norm) ** p)) or 1.0
        weight = scale**p / f0
        par = np.concatenate([A.reshape(-1, order="F"), b, scale, weight])
        lo, hi = lb / scale, ub / scale
        free = tuple(int(j) for j in np.flatnonzero(lo < 0))
        solver = self._solver(A.shape[0], m, free)
        lbx = np.concatenate([np.maximum(lo, 0.0), np.zeros(len(free))])
        ubx = np.concatenate([np.maximum(hi, 0.0), -lo[list(free)]])
        start = np.clip((x_min_norm if x0 is None else x0) / scale, lo, hi)
        x_start = np.concatenate([np.maximum(start, 0.0), np.maximum(-start[list(free)], 0.0)])
        res = solver(x0=np.clip(x_start, lbx, ubx), p=par, lbx=lbx, ubx=ubx, lbg=0.0, ubg=0.0)
        stats = solver.stats()
        xs = np.asarray(res["x"]).ravel()
        sigma = scale * xs[:m]
        sigma[list(free)] -= scale[list(free)] * xs[m:]
        return (sigma, int(stats.get("iter_count", 0)),
                bool(stats.get("success", False)), str(stats.get("return_status", "")))


def solve_lp(A: np.ndarray, b: np.ndarray, ub: np.ndarray, p: float) -> np.ndarray | None:
    """p = 1 (min sum sigma) or p = inf (min max sigma) for one frame; None if infeasible."""
    n, m = A.shape
    if p == 1:
        res = linprog(np.ones(m), A_eq=A, b_eq=b, bounds=list(zip(np.zeros(m), ub)), method="highs")
        return res.x if res.status == 0 else None
    if np.isinf(p):
        cost = np.r_[np.zeros(m), 1.0]
        a_ub = np.hstack([np.eye(m), -np.ones((m, 1))])
        res = linprog(cost, A_ub=a_ub, b_ub=np.zeros(m), A_eq=np.hstack([A, np.zeros((n, 1))]),
                      b_eq=b, bounds=list(zip(np.zeros(m), ub)) + [(0, None)], method="highs")
        return res.x[:m] if res.status == 0 else None
    raise ValueError(f"solve_lp handles p = 1 and p = inf only (got {p})")

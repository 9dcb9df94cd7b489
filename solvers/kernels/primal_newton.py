"""An active-set Newton method on the primal, compiled with numba: the exact kernel for p > 2 on
frames with free variables (reserve and residual actuators, whose interval holds 0 inside).

    min  sum_j |x_j|^p   s.t.  A x = b,  lb <= x <= ub        (p > 2)

Newton's method on the dual breaks there: the dual Hessian ``dx/dz`` is infinite where a free
variable crosses 0 (``x = sign(z) |z|^(1/(p-1))``).  On the primal the trouble is milder: the
Hessian ``p (p-1) |x|^(p-2)`` vanishes at 0, and is floored at ``HESS_FLOOR`` of its largest entry,
a modified Newton step that the line search keeps honest.

Each frame starts from the previous frame's answer and active set (frames of a motion are close),
or from its own p = 2 optimum (feasible: the dual Newton's exact answer) where that fails.  A step
solves the equality-constrained Newton problem on the free variables in the scaled variables
``e = H^(1/2) d``: with ``B = A_F H^-1/2`` and ``B^T = QR`` (Householder, :mod:`solvers.kernels.qr_compiled`),
``e = -Q [R^-T r; (Q^T c)_tail]`` for ``c = H^-1/2 g`` and the equations' residual ``r``, and the
multipliers ``nu`` solve ``R nu = (Q^T c)_head``.  Up to p = NE_MAX_P the same step comes from the normal
equations ``B B^T nu = B c`` (Cholesky, each part refined once against its own residual) wherever a bound
on their condition number allows (NE_MAX_COND): n^2 k / 2 multiplications for B B^T against the QR's 2 n^2 k;
the QR takes the rest (and the rest of a frame once they refuse it).  The step goes to the first bound it meets (that
variable joins the active set), backtracking on the cost (Armijo) while the equations hold.  Once
the free variables are nearly stationary, the bound variable whose multiplier has the most wrong sign is freed.

A frame is claimed when the equations hold to ``tol_rel`` max(1, |b|), the KKT conditions hold
to ``STAT_REL`` max(1, |g|) and, since that test is weak at large p (the largest gradients dwarf the
small variables'), every free variable's Newton step, less the step that rounding alone makes (the
error bound of ``g_j - a_j^T nu`` over its Hessian, at most ``NOISE_CAP_REL`` of the largest
variable), is within ``STEP_REL`` of the largest variable, or within ``RELEASE_REL`` once
``STALL_STEPS`` steps in a row have not halved it (rounding's floor); and every free variable lies
within ``RELEASE_REL`` of its own stationary point ``sign(t) (|t|/p)^(1/(p-1))``, ``t = a_j^T nu``,
beyond the band that rounding of ``t`` spans.  Rounding's error bound also decides which bound
multipliers are noise.  Frames not claimed go on to the dual Newton and the interior point
(:mod:`solvers.kernels.ipm`).  How close the claims are to the optimum itself, at 50 digits:
``scripts/referee_50_digits.py``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from solvers.arrays import writable
from solvers.kernels.dual_newton_compiled import _frame as _dual_frame
from solvers.kernels.normal_equations import NE_MAX_P, normal_step
from solvers.kernels.qr_compiled import FAST, apply_q, apply_qt, householder, solve_r, solve_rt

#: A claim: every free variable's Newton step within STEP_REL of max(1, |x|) (rounding leaves about
#: 1e-7 of a small stress on gait10dof18musc, where the projected gradient is the reserves'),
#: stationarity and no bound multiplier of the wrong sign beyond STAT_REL max(1, |g|) (the scale of
#: the KKT test, solvers.base.kkt_residual).
STEP_REL = 1e-8
STAT_REL = 1e-10
#: Newton steps (relative, as STEP_REL) below which the bound multipliers are trusted to free a variable,
#: and below which a frame is also claimed once STALL_STEPS steps in a row have not halved the smallest
#: step on its active set: rounding's floor.  At p = 10 on gait10dof18musc the stationarity of a small
#: free variable is (A^T nu)_j, computed from multipliers at the largest gradients' scale, 1e14 times
#: its own; the steps then wander at 1e-7-5e-6 of the largest variable, never below STEP_REL.
RELEASE_REL = 1e-5
STALL_STEPS = 5
#: A bound variable is also freed where its own stationary point is this far inside its bound (relative
#: to the largest variable), unless its multiplier is within the rounding error bound of g_j - a_j^T nu,
#: (n + 2) eps sum |terms|.  (A fixed 1e-13 of the largest gradient, the first rule, held stresses of
#: 3 % of the largest at 0 on the salute at p = 10: their multipliers are (0.03)^9 ~ 2e-14 of it.)
RELEASE_X_REL = 1e-6
#: How often one variable may be freed by its stationary point in a frame: a variable whose multiplier
#: is barely above the rounding bound can go back to its bound at once (salute, p = 10, frame 414: a cycle).
MAX_ROOT_RELEASES = 4
#: Floor of the Hessian's diagonal, relative to its largest entry (free variables near 0, p > 2).  At
#: p = 10 on the salute a floor of 1e-12 (the first one) made the steps of small free stresses a
#: gradient method's, a few per cent closer a step: 592 of 601 frames claimed, 598 with this floor.
HESS_FLOOR = 1e-20
EPS = np.finfo(np.float64).eps
#: The step discounted as rounding's (the claim, above) is never more than this of the largest variable:
#: the error bound is a worst case, and a step of 6e-3 of the largest stress discounted whole
#: (salute_loaded, p = 10) ended 2e-2 from the 50-digit optimum.
NOISE_CAP_REL = 1e-3
MAX_ITERATIONS = 200
#: Newton steps a warm start (the previous frame's answer) gets before the frame's own start.
WARM_ITERATIONS = 30


@njit(cache=True, fastmath=FAST, inline="always")
def _cost(x, p):
    total = 0.0
    for j in range(x.shape[0]):
        xa = abs(x[j])
        total += xa * xa * xa if p == 3.0 else xa ** p
    return total


@njit(cache=True, fastmath=FAST, inline="always")
def _root(t, p):
    """``(t / p)^(1 / (p - 1))`` for t >= 0: the size of the stationary point of |x|^p where its gradient is t (a
    square root at p = 3, a power's cost saved in every claim test)."""
    return np.sqrt(t / 3.0) if p == 3.0 else (t / p) ** (1.0 / (p - 1.0))


@njit(cache=True, fastmath=FAST)
def _frame(A, b, lb, ub, p, tol_rel, max_iterations, x, at, g, h, dinv, free, M, head, vtv, y, r, wv, nu, e, d,
           trial, At, K, t2):
    """One frame from ``x`` (feasible) and its active set ``at`` (-1 at lb, +1 at ub, 0 free), both
    updated in place; returns (iterations, claimed).  ``At`` (m, n): scratch for A's columns, contiguous; ``K``
    (n, n), ``t2`` (n,): the normal equations' scratch."""
    n, m = A.shape
    for i in range(n):
        for j in range(m):
            At[j, i] = A[i, j]
    bmax = 1.0
    for i in range(n):
        bmax = max(bmax, abs(b[i]))
    tol = tol_rel * bmax
    best = np.inf  # the smallest step so far on this active set, and the steps since it halved
    stalled = 0
    freed = np.zeros(m, dtype=np.int64)  # times each variable was freed by its stationary point
    refused = False  # the normal equations refused once in this frame
    for it in range(max_iterations + 1):
        hmax = 0.0
        xmax = 0.0
        for j in range(m):
            xa = abs(x[j])
            xmax = max(xmax, xa)
            pw = xa if p == 3.0 else xa ** (p - 2.0)  # |x|^(p-2)
            g[j] = p * pw * x[j]
            h[j] = p * (p - 1.0) * pw
            hmax = max(hmax, h[j])
        floor = HESS_FLOOR * max(hmax, 1e-300)
        k = 0
        for j in range(m):
            if at[j] == 0:
                free[k] = j
                dinv[k] = 1.0 / np.sqrt(max(h[j], floor))
                k += 1
        if k < n:
            return it, False
        res = 0.0
        for i in range(n):
            t = -b[i]
            for j in range(m):
                t += A[i, j] * x[j]
            r[i] = t
            res = max(res, abs(t))
        # the step's optimality part -(c - B^T nu) (in e) and its correction of the equations' residual
        # -B^T (B B^T)^-1 r (in trial), apart.  How far from stationary a point is (its largest step beside
        # its largest variable) is the first: the projected gradient.  Up to NE_MAX_P from the normal
        # equations with a step of refinement (when K = B B^T is well conditioned: a quarter of the QR's
        # multiplications), else, or when they are not, from the QR, where the projected gradient comes
        # without cancellation.
        normal = False
        if p <= NE_MAX_P and not refused:
            for i in range(n):
                row = M[i]
                for q in range(k):
                    row[q] = A[i, free[q]] * dinv[q]
            for q in range(k):
                y[q] = dinv[q] * g[free[q]]
            normal = normal_step(M, k, n, K, y, r, nu, e, trial, wv, t2)
            refused = not normal  # this frame's K is as ill-conditioned on its next steps: the QR from here on
        if not normal:
            # rows of B^T by decreasing norm (insertion sort; Householder QR of a matrix whose rows differ
            # by many orders, as the reserves' scaled columns do at large p, is accurate in that order)
            for q in range(k):
                t = 0.0
                for i in range(n):
                    t += At[free[q], i] * At[free[q], i]
                y[q] = t * dinv[q] * dinv[q]
            for q in range(1, k):
                key, jf, dq = y[q], free[q], dinv[q]
                c = q - 1
                while c >= 0 and y[c] < key:
                    y[c + 1] = y[c]
                    free[c + 1] = free[c]
                    dinv[c + 1] = dinv[c]
                    c -= 1
                y[c + 1] = key
                free[c + 1] = jf
                dinv[c + 1] = dq
            for i in range(n):
                for q in range(k):
                    M[i, q] = A[i, free[q]] * dinv[q]
            if not householder(M, k, n, head, vtv):
                return it, False
            for q in range(k):  # y = Q^T c (all k entries), c = H^-1/2 g on the free variables
                y[q] = dinv[q] * g[free[q]]
            apply_qt(M, k, n, head, vtv, y)
            solve_r(M, n, y, nu)  # R nu = y_head
            solve_rt(M, n, r, wv)  # the step's correction of the residual: -Q [R^-T r; 0]
            # -Q [0; y_tail] and -Q [R^-T r; 0]: the projected gradient y_tail has no cancellation (the
            # multipliers have it: they are large where reserve columns are small), and rounding's residual
            # needs corrections that are large beside small stresses there
            for q in range(k):
                e[q] = 0.0 if q < n else -y[q]
                trial[q] = -wv[q] if q < n else 0.0
            apply_q(M, k, n, head, vtv, e)
            apply_q(M, k, n, head, vtv, trial)
        for j in range(m):
            d[j] = 0.0
        far = 0.0
        for q in range(k):
            j = free[q]
            step_opt = dinv[q] * e[q]
            d[j] = step_opt + dinv[q] * trial[q]
            # the step that rounding alone makes: the error bound of g_j - a_j^T nu, (n + 2) eps
            # sum |terms|, over the Hessian.  At large p a small free variable's Hessian is so small
            # that this is its whole step (salute, p = 10: 1e-4-1e-3 of the largest stress)
            s = abs(g[j])
            for i in range(n):
                s += abs(At[j, i] * nu[i])
            noise = min((n + 2.0) * EPS * s * dinv[q] * dinv[q], NOISE_CAP_REL * max(1.0, xmax))
            far = max(far, abs(step_opt) - noise)
        far = max(far, 0.0) / max(1.0, xmax)
        gmax = 1.0
        for j in range(m):
            gmax = max(gmax, abs(g[j]))
        if far < 0.5 * best:
            best = far
            stalled = 0
        else:
            stalled += 1
        if far <= RELEASE_REL:
            # bound multipliers mu_j = g_j - a_j^T nu: >= 0 at lb, <= 0 at ub; the worst is freed
            pick = -1
            most = STAT_REL * gmax
            for j in range(m):
                if at[j] == 0 or lb[j] == ub[j]:
                    continue
                s = g[j]
                for i in range(n):
                    s -= At[j, i] * nu[i]
                bad = -s if at[j] < 0 else s
                if bad > most:
                    most = bad
                    pick = j
            if pick < 0:
                # at large p a multiplier far below the gradients' scale still moves a variable far:
                # its own stationary point x = sign(t) (|t|/p)^(1/(p-1)), t = a_j^T nu, lies
                # RELEASE_X_REL of the largest variable inside its bound (salute, p = 10: a stress of
                # 0.3 N/cm2 beside 5 held at 0 with a multiplier 1e-11 of the largest gradient)
                most = RELEASE_X_REL * max(1.0, xmax)
                for j in range(m):
                    if at[j] == 0 or lb[j] == ub[j] or freed[j] >= MAX_ROOT_RELEASES:
                        continue
                    t = 0.0
                    size = abs(g[j])
                    for i in range(n):
                        t += At[j, i] * nu[i]
                        size += abs(At[j, i] * nu[i])
                    s = g[j] - t
                    if (s >= 0.0 if at[j] < 0 else s <= 0.0) or abs(s) <= (n + 2.0) * EPS * size:
                        continue  # the right sign, or within the rounding error bound of g_j - a_j^T nu
                    root = _root(abs(t), p)
                    root = root if t > 0.0 else -root
                    excess = root - lb[j] if at[j] < 0 else ub[j] - root
                    if excess > most:
                        most = excess
                        pick = j
                        start = root
                if pick >= 0:  # from its own stationary point: from its bound, where its Hessian is 0,
                    # Newton's steps on |x|^p close in on it only by the factor (p - 2)/(p - 1) each
                    x[pick] = min(max(start, lb[pick]), ub[pick])
                    freed[pick] += 1
            if pick >= 0:
                at[pick] = 0
                best = np.inf
                stalled = 0
                continue
            if (far <= STEP_REL or stalled >= STALL_STEPS) and res <= tol:
                worst = 0.0
                off = 0.0  # how far a free variable is from its own stationary point, beyond rounding's band
                for q in range(k):
                    j = free[q]
                    t = 0.0
                    size = abs(g[j])
                    for i in range(n):
                        t += At[j, i] * nu[i]
                        size += abs(At[j, i] * nu[i])
                    worst = max(worst, abs(g[j] - t))
                    band = (n + 2.0) * EPS * size
                    root = _root(abs(t), p)
                    high = _root(abs(t) + band, p)
                    low = _root(max(abs(t) - band, 0.0), p)
                    root = root if t > 0.0 else -root
                    off = max(off, abs(x[j] - root) - (high - low))
                if worst <= STAT_REL * gmax and off <= RELEASE_REL * max(1.0, xmax):
                    # the last step too (its error is the square of this one's, Newton's rate), as far
                    # as the bounds let it: clipped, it would break the equations (a step discounted as
                    # rounding's may reach a bound)
                    alpha = 1.0
                    for q in range(k):
                        j = free[q]
                        if x[j] + d[j] < lb[j]:
                            alpha = min(alpha, (lb[j] - x[j]) / d[j])
                        elif x[j] + d[j] > ub[j]:
                            alpha = min(alpha, (ub[j] - x[j]) / d[j])
                    alpha = max(alpha, 0.0)
                    for q in range(k):
                        j = free[q]
                        x[j] = min(max(x[j] + alpha * d[j], lb[j]), ub[j])
                    return it, True
        if it == max_iterations:
            break
        alpha = 1.0
        block = -1
        for q in range(k):
            j = free[q]
            if d[j] < 0.0 and lb[j] > -np.inf:
                a = (lb[j] - x[j]) / d[j]
                if a < alpha:
                    alpha = a
                    block = j
            elif d[j] > 0.0 and ub[j] < np.inf:
                a = (ub[j] - x[j]) / d[j]
                if a < alpha:
                    alpha = a
                    block = j
        alpha = max(alpha, 0.0)
        f0 = _cost(x, p)
        slope = 0.0
        for j in range(m):
            slope += g[j] * d[j]
        if res <= 1e-9 * bmax and -slope > 1e-12 * f0:  # on the equations: Armijo on the cost
            for _ in range(40):
                for j in range(m):
                    trial[j] = x[j] + alpha * d[j]
                if _cost(trial, p) <= f0 + 1e-4 * alpha * slope:
                    break
                alpha *= 0.5
                block = -1
        for j in range(m):
            x[j] += alpha * d[j]
        if block >= 0:
            best = np.inf
            stalled = 0
            if d[block] < 0.0:
                x[block] = lb[block]
                at[block] = -1
            else:
                x[block] = ub[block]
                at[block] = 1
        for j in range(m):  # rounding may leave a free variable a hair outside
            if at[j] == 0:
                x[j] = min(max(x[j], lb[j]), ub[j])
    return max_iterations, False


@njit(cache=True)
def _serial(A, b, lb, ub, p, tol_rel, max_iterations, warm, x, iters, conv):
    """Frames in order.  With ``warm`` a frame starts from the previous frame's answer and active set
    when that frame was claimed (consecutive frames of a motion are close), within WARM_ITERATIONS;
    otherwise, or when that fails, from its own p = 2 optimum (the dual Newton's compiled frame)."""
    frames, n, m = A.shape
    at = np.zeros(m, dtype=np.int8)
    g = np.empty(m)
    h = np.empty(m)
    dinv = np.empty(m)
    free = np.empty(m, dtype=np.int64)
    M = np.empty((n, m))  # B^T, transposed (solvers.kernels.qr_compiled)
    head = np.empty(n)
    vtv = np.empty(n)
    y = np.empty(m)
    r = np.empty(n)
    wv = np.empty(n)
    nu = np.empty(n)
    e = np.empty(m)
    d = np.empty(m)
    trial = np.empty(m)
    At = np.empty((m, n))
    K = np.empty((n, n))
    t2 = np.empty(n)
    # the p = 2 start's scratch (solvers.kernels.dual_newton_compiled._frame)
    lam = np.empty(n)
    z = np.empty(m)
    slope = np.empty(m)
    grad = np.empty(n)
    H = np.empty((n, n))
    step = np.empty(n)
    trial_n = np.empty(n)
    ones = np.ones(m)
    wt = np.empty(n)
    u = np.empty(m)
    xs = np.empty(m)
    prev = np.empty(m)
    skip = np.zeros(1, dtype=np.int64)
    two, dual_iterations, cold = np.float64(2.0), np.int64(100), frames < 0
    warm_iterations = np.int64(WARM_ITERATIONS)
    for f in range(frames):
        it = 0
        ok = False
        if warm and f > 0 and conv[f - 1]:
            for j in range(m):  # the previous answer, its active set moved to this frame's bounds
                if at[j] < 0:
                    x[f, j] = lb[f, j]
                elif at[j] > 0:
                    x[f, j] = ub[f, j]
                else:
                    x[f, j] = min(max(x[f - 1, j], lb[f, j]), ub[f, j])
            it, ok = _frame(A[f], b[f], lb[f], ub[f], p, tol_rel, warm_iterations, x[f], at, g, h, dinv, free, M,
                            head, vtv, y, r, wv, nu, e, d, trial, At, K, t2)
        if not ok:
            # (the p = 2 start: arguments as variables, so numba compiles the dual's frame once for
            # every caller rather than once more for these constants' literal types)
            it2, ok2 = _dual_frame(A[f], b[f], lb[f], ub[f], two, tol_rel, dual_iterations, lam, z, x[f], slope,
                                   grad, H, step, trial_n, ones, cold, free, M, head, vtv, r, wv, wt, u, xs, prev,
                                   skip)
            it += it2
            if ok2:
                for j in range(m):
                    if x[f, j] <= lb[f, j]:
                        x[f, j] = lb[f, j]
                        at[j] = -1
                    elif x[f, j] >= ub[f, j]:
                        x[f, j] = ub[f, j]
                        at[j] = 1
                    else:
                        at[j] = 0
                it2, ok = _frame(A[f], b[f], lb[f], ub[f], p, tol_rel, max_iterations, x[f], at, g, h, dinv, free,
                                 M, head, vtv, y, r, wv, nu, e, d, trial, At, K, t2)
                it += it2
        iters[f] = it
        conv[f] = ok


def primal_newton(A, b, lb, ub, p: float, tol_rel: float = 1e-12, max_iterations: int = MAX_ITERATIONS,
                  warm: bool = True):
    """(x (F, m), iterations (F,), claimed (F,)); p > 2.  Each frame starts from the previous one's
    answer (``warm``) or from its own p = 2 optimum."""
    if not p > 2.0:
        raise ValueError(f"primal_newton is for p > 2, got p = {p}")
    A, b, lb, ub = (writable(v) for v in (A, b, lb, ub))
    frames, _, m = A.shape
    x = np.zeros((frames, m))
    iters = np.zeros(frames, dtype=np.int64)
    conv = np.zeros(frames, dtype=np.bool_)
    if frames:
        _serial(A, b, lb, ub, float(p), float(tol_rel), int(max_iterations), bool(warm), x, iters, conv)
    return x, iters, conv


def warm_up(n: int, m: int, p: float = 3.0) -> None:
    """Compile (or load from numba's cache) the kernel, so that it counts as setup."""
    import sys

    from solvers.jit_cache import healed

    a = np.eye(n, m) + 0.1
    args = (a[None], (a @ np.full(m, 0.5))[None], np.zeros((1, m)), np.full((1, m), 30.0))
    healed(sys.modules[__name__], lambda: primal_newton(*args, p=p))

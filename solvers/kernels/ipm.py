"""A primal-dual interior point for the p-norm criteria on batches of frames:

    min  sum_j w_j |x_j|^p   s.t.  A x = b,  lb <= x <= ub      (p > 1, w_j > 0)

with bounds that may be infinite (reserve and residual actuators) and columns whose scales
differ by 1e4 and more.  It is the exact kernel for the frames the dual Newton leaves
(:func:`solvers.kernels.dual_newton.solve_dual` hands them here for p != 2), where the p-norm breaks
Newton's method on the dual: for p > 2 the dual Hessian blows up where a variable crosses 0, for
p < 2 it vanishes there.  Here no variable crosses 0: every variable whose interval holds 0 is
split, x = x+ - x- with x+, x- >= 0 (exact at the optimum, where one of them is 0), so that each
part lives on one side of 0, where |x|^p is smooth; each part is scaled by its size in an estimate
of the p-norm optimum without bounds (:func:`estimate_sizes`), at most its bound, so that the scaled
optimum is O(1) at every p (scaled by its bound instead, a stress of 0.2 of it has a gradient 2e-7 of
its bound's at p = 10, below every tolerance), and the cost by its largest weight.

Mehrotra's predictor-corrector on the batch (each frame its own step lengths; the second-order term
only after a predictor step of at least ``AFF_MIN``: after a blocked one it throws the iterates out),
the normal equations A D^-1 A^T (n x n per frame) by Cholesky.  A frame is converged when, in the
scaled problem, the equations hold to ``EQ_TOL`` relative, stationarity to ``DUAL_TOL`` and the
complementarity gap is below ``GAP_TOL``; its answer is then projected back onto A x = b over
its variables strictly inside their bounds.  The certificate judges it as every answer.
"""

from __future__ import annotations

import numpy as np

#: Convergence, in the scaled problem: ||A x - b|| / max(1, ||b||), ||grad - A^T y - z||, mean gap.
EQ_TOL, DUAL_TOL, GAP_TOL = 1e-10, 1e-8, 1e-14
MAX_ITER = 200
#: Fraction of the way to the boundary a step may go.
TO_BOUNDARY = 0.995
AFF_MIN = 0.1


def _split(lb: np.ndarray, ub: np.ndarray):
    """Bounds of the positive and negative parts (F, 2m) and which parts are used (F, 2m)."""
    lo_p, hi_p = np.maximum(lb, 0.0), np.maximum(ub, 0.0)
    lo_n, hi_n = np.maximum(-ub, 0.0), np.maximum(-lb, 0.0)
    lo, hi = np.concatenate([lo_p, lo_n], axis=1), np.concatenate([hi_p, hi_n], axis=1)
    used = hi > lo  # an empty interval (a part on the wrong side of 0, or a fixed variable) is unused
    return lo, hi, used


def estimate_sizes(A, b, w, p):
    """|x| (F, m) of an estimate of min sum w |x|^p s.t. A x = b without bounds, for scaling.

    Its stationarity gives x_j = sign(a_j^T lam) |a_j^T lam / (p w_j)|^(1/(p-1)): a column's size
    goes as its scale to the power 1/(p-1), not 1 as in the minimum-norm answer A+ b (at p = 6 a
    column 1e-4 of the others has an optimum 0.16 of theirs, not 1e-4; scaled by A+ b such a part
    sat 100 times its scale with a cost weight 1e-18 of the others, and the iteration stalled on
    rounding).  The direction of lam is the p = 2 one, (A W^-1 A^T) lam = b, and its length is the
    one whose x best fits A x = b; where that fit fails (b . A x <= 0) the minimum-norm answer."""
    F, n, m = A.shape
    out = np.zeros((F, m))
    e = 1.0 / (p - 1.0)
    for f in range(F):
        Af, bf, wf = A[f], b[f], w[f]
        out[f] = np.nan_to_num(np.abs(_lstsq(Af, bf)), nan=1.0)
        lam = _lstsq((Af / wf) @ Af.T, bf)
        c = Af.T @ lam
        x1 = np.sign(c) * np.abs(c / (p * wf)) ** e
        fit = bf @ (Af @ x1)
        if np.isfinite(fit) and fit > 0 and np.isfinite(x1).all():
            # x(t lam) = t^e x1; t^e = |b|^2 / (b . A x1) is the least-squares fit of A x = b
            out[f] = np.abs(x1) * (bf @ bf) / fit
    return out


def solve_ipm(A, b, lb, ub, p: float, weights=None, x0=None):
    """(x (F, m), converged (F,), iterations (F,)) for the batch; see the module's docstring.
    ``x0``: an answer to start near (e.g. the dual Newton's), or None.  A frame whose iteration
    runs into overflow is not claimed (the KKT check of its answer fails)."""
    with np.errstate(all="ignore"):
        return _solve_ipm(A, b, lb, ub, p, weights, x0)


def _solve_ipm(A, b, lb, ub, p, weights, x0):
    A, b = np.asarray(A, dtype=float), np.asarray(b, dtype=float)
    F, n, m = A.shape
    lb = np.broadcast_to(np.asarray(lb, dtype=float), (F, m))
    ub = np.broadcast_to(np.asarray(ub, dtype=float), (F, m))
    w = np.ones((F, m)) if weights is None else np.broadcast_to(np.asarray(weights, dtype=float), (F, m))
    # fixed variables (lb == ub) go to b
    fixed = np.isfinite(lb) & (ub - lb <= 1e-14 * np.maximum(1.0, np.abs(lb)))
    b_eff = b - np.einsum("fnm,fm->fn", A, np.where(fixed, lb, 0.0))
    lo, hi, used = _split(np.where(fixed, 0.0, lb), np.where(fixed, 0.0, ub))
    used &= ~np.concatenate([fixed, fixed], axis=1)
    AA = np.concatenate([A, -A], axis=2) * used[:, None, :]
    ww = np.concatenate([w, w], axis=1)
    # scales: a part's bound where finite, else its size in the p-norm optimum without bounds
    # (estimate_sizes), at least 1e-3 of that answer's largest entry
    bnorm = np.maximum(np.abs(b_eff).max(axis=1, keepdims=True), 1.0)
    x_est = estimate_sizes(A, b_eff, w, p)
    x_est = np.concatenate([x_est, x_est], axis=1)
    floor = 1e-3 * np.maximum(x_est.max(axis=1, keepdims=True), 1e-300)
    size = np.maximum(x_est, floor)
    size = np.where(np.isfinite(hi), np.minimum(np.maximum(hi, np.abs(lo)), size), size)
    size = np.where(used & (size > 0), size, 1.0)
    At = AA * size[:, None, :]
    lo_s, hi_s = lo / size, hi / size
    wt = ww * size ** p
    wt = np.where(used, wt, 0.0)
    wt /= np.maximum(wt.max(axis=1, keepdims=True), 1e-300)  # the cost's scale
    scale_b = bnorm[:, 0]
    bt = b_eff / scale_b[:, None]
    At = At / scale_b[:, None, None]  # rows scaled with b: A x = b keeps its meaning
    N = 2 * m
    # unused parts: a dummy in [0, 1] with no cost and no column, held at its centre by its barrier
    lo_s = np.where(used, lo_s, 0.0)
    hi_s = np.where(used, hi_s, 1.0)
    has_hi = np.isfinite(hi_s)
    # start: strictly inside, near x0 where given
    width = np.where(has_hi, hi_s - lo_s, np.inf)
    margin = np.where(has_hi, 0.1 * width, 0.1)
    if x0 is not None:
        x0 = np.asarray(x0, dtype=float)
        start = np.concatenate([np.maximum(x0, 0.0), np.maximum(-x0, 0.0)], axis=1) / size
    else:
        start = np.where(has_hi, lo_s + 0.5 * np.where(has_hi, width, 0.0), lo_s + 1.0)
    x = np.clip(start, lo_s + margin, np.where(has_hi, hi_s - margin, np.inf))
    x = np.where(used, x, 0.5)
    y = np.zeros((F, n))
    mu0 = 1.0
    # slacks kept as variables of their own (x - lo computed would lose them to rounding near lo)
    s_lo = x - lo_s
    s_hi = np.where(has_hi, hi_s - x, 1.0)
    zl = mu0 / s_lo
    zu = np.where(has_hi, mu0 / s_hi, 0.0)
    conv = np.zeros(F, dtype=bool)
    iters = np.zeros(F, dtype=int)
    active = np.ones(F, dtype=bool)
    nb = np.maximum(1, N + has_hi.sum(axis=1))  # complementarity pairs per frame

    def grad_hess(x, wf):
        pos = np.maximum(x, 1e-300)
        g = wf * p * pos ** (p - 1.0)
        h = wf * p * (p - 1.0) * pos ** (p - 2.0)
        return g, h

    for _it in range(MAX_ITER):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        Af, bf = At[idx], bt[idx]
        xf, yf, zlf, zuf = x[idx], y[idx], zl[idx], zu[idx]
        l, u, hu = lo_s[idx], hi_s[idx], has_hi[idx]
        sl, su = s_lo[idx], s_hi[idx]
        g, h = grad_hess(np.where(l == 0.0, sl, xf), wt[idx])  # a part at 0 from its slack: no rounding
        rd = g - np.einsum("fnm,fn->fm", Af, yf) - zlf + zuf
        rp = np.einsum("fnm,fm->fn", Af, xf) - bf
        mu = ((sl * zlf).sum(axis=1) + (np.where(hu, su * zuf, 0.0)).sum(axis=1)) / nb[idx]
        dual_scale = np.maximum(1.0, np.abs(g).max(axis=1))
        done = ((np.abs(rp).max(axis=1) <= EQ_TOL) & (np.abs(rd).max(axis=1) <= DUAL_TOL * dual_scale)
                & (mu <= GAP_TOL))
        # a frame run into overflow stops here (the polish and the KKT check do not claim it)
        done |= ~(np.isfinite(rd).all(axis=1) & np.isfinite(rp).all(axis=1) & np.isfinite(h).all(axis=1)
                  & np.isfinite(mu))
        active[idx[done]] = False  # near enough: the polish below finishes it and decides the claim
        keep = ~done
        if not keep.any():
            break
        idx, Af, bf = idx[keep], Af[keep], bf[keep]
        xf, yf, zlf, zuf, l, u, hu = xf[keep], yf[keep], zlf[keep], zuf[keep], l[keep], u[keep], hu[keep]
        g, h, sl, su, rd, rp, mu = g[keep], h[keep], sl[keep], su[keep], rd[keep], rp[keep], mu[keep]
        iters[idx] += 1
        sigma_mat = h + zlf / sl + np.where(hu, zuf / su, 0.0)
        sigma_mat = np.maximum(sigma_mat, 1e-300)
        M = np.einsum("fnm,fm,fkm->fnk", Af, 1.0 / sigma_mat, Af)
        try:
            chol = np.linalg.cholesky(M)
        except np.linalg.LinAlgError:
            chol = None

        def solve(rcl, rcu):
            r = -rd + rcl / sl - np.where(hu, rcu / su, 0.0)
            rhs = -rp - np.einsum("fnm,fm->fn", Af, r / sigma_mat)
            if chol is not None:
                tmp = np.linalg.solve(chol, rhs[:, :, None])
                dy = np.linalg.solve(np.swapaxes(chol, 1, 2), tmp)[:, :, 0]
            else:
                dy = np.stack([_lstsq(M[k], rhs[k]) for k in range(M.shape[0])])
            dx = (r + np.einsum("fnm,fn->fm", Af, dy)) / sigma_mat
            dzl = (rcl - zlf * dx) / sl
            dzu = np.where(hu, (rcu + zuf * dx) / su, 0.0)
            return dx, dy, dzl, dzu

        def step_to_boundary(dx, dzl, dzu):
            with np.errstate(divide="ignore", invalid="ignore"):
                a = np.ones(dx.shape[0])
                for v, dv, mask in ((sl, dx, np.ones_like(hu)), (su, -dx, hu), (zlf, dzl, np.ones_like(hu)),
                                    (zuf, dzu, hu)):
                    ratio = np.where(mask & (dv < 0), -v / dv, np.inf)
                    a = np.minimum(a, ratio.min(axis=1))
            return a

        # predictor (affine scaling)
        dx_a, dy_a, dzl_a, dzu_a = solve(-sl * zlf, np.where(hu, -su * zuf, 0.0))
        a_aff = step_to_boundary(dx_a, dzl_a, dzu_a)
        sl_a = sl + a_aff[:, None] * dx_a
        su_a = su - a_aff[:, None] * dx_a
        mu_aff = ((sl_a * (zlf + a_aff[:, None] * dzl_a)).sum(axis=1)
                  + np.where(hu, su_a * (zuf + a_aff[:, None] * dzu_a), 0.0).sum(axis=1)) / nb[idx]
        sig = np.clip((mu_aff / np.maximum(mu, 1e-300)) ** 3, 0.0, 1.0)
        target = (sig * mu)[:, None]
        # corrector
        second = (a_aff >= AFF_MIN)[:, None]  # Mehrotra's second-order term only after a real predictor step
        rcl = target - sl * zlf - np.where(second, dx_a * dzl_a, 0.0)
        rcu = np.where(hu, target - su * zuf + np.where(second, dx_a * dzu_a, 0.0), 0.0)
        dx, dy, dzl, dzu = solve(rcl, rcu)
        a = np.minimum(1.0, TO_BOUNDARY * step_to_boundary(dx, dzl, dzu))
        x[idx] = xf + a[:, None] * dx
        s_lo[idx] = sl + a[:, None] * dx
        s_hi[idx] = np.where(hu, su - a[:, None] * dx, 1.0)
        y[idx] = yf + a[:, None] * dy
        zl[idx] = np.maximum(zlf + a[:, None] * dzl, 1e-300)
        zu[idx] = np.where(hu, np.maximum(zuf + a[:, None] * dzu, 1e-300), 0.0)
    x = np.where(lo_s == 0.0, s_lo, x)
    for f in range(F):  # every frame finished by Newton's method on its active set, claimed only on KKT
        x[f], conv[f] = _polish(At[f], bt[f], wt[f], p, lo_s[f], hi_s[f], used[f], x[f], s_lo[f], s_hi[f],
                                zl[f], zu[f], y[f], size[f])
    parts = np.where(used, x * size, 0.0)
    out = parts[:, :m] - parts[:, m:] + np.where(fixed, lb, 0.0)
    # claimed only where the KKT conditions of the problem as posed hold (the suite's kkt measure)
    from solvers.base import kkt_residual

    if conv.any():
        grad = w * p * np.sign(out) * np.abs(out) ** (p - 1.0)
        conv[conv] = kkt_residual(A[conv], out[conv], lb[conv], ub[conv], grad[conv]) <= KKT_CLAIM
    return out, conv, iters


#: A frame is claimed where the KKT residual (solvers.base.kkt_residual) is at most this.
KKT_CLAIM = 1e-9


#: Newton's method on the active set: at most this many steps, to these tolerances (scaled).
#: Newton goes on while stationarity improves (to POLISH_TIGHT), and a frame is claimed at POLISH_DUAL.
POLISH_STEPS, POLISH_EQ, POLISH_TIGHT, POLISH_DUAL, POLISH_SIGN = 40, 1e-13, 1e-14, 1e-10, 1e-10


def _polish(A, b, w, p, lo, hi, used, x, s_lo, s_hi, zl, zu, y, size):
    """One frame (scaled, split): the parts whose slack is below their multiplier are put on their
    bound, the others solved by Newton's method on the KKT equations of the smooth problem that
    remains, as a primal active-set method (a part that a step would take past its bound joins the
    bound; a bound whose multiplier has the wrong sign lets its part go); (x, whether the KKT
    conditions then hold: equations, stationarity of the free parts, signs of the multipliers)."""
    x = x.copy()
    at_lo = used & (s_lo <= zl)
    at_hi = used & np.isfinite(hi) & (s_hi <= zu) & ~at_lo
    x[at_lo], x[at_hi] = lo[at_lo], hi[at_hi]
    if not np.isfinite(x[used]).all():
        return x, False
    scale_b = max(1.0, np.abs(b).max())
    last = np.inf
    for _ in range(POLISH_STEPS):
        free = used & ~at_lo & ~at_hi
        Aw = A[:, free]
        xw = x[free]
        pos = np.maximum(xw, 1e-300)
        g = w[free] * p * pos ** (p - 1.0)
        h = w[free] * p * (p - 1.0) * pos ** (p - 2.0)
        rd = g - Aw.T @ y
        rp = A[:, used] @ x[used] - b
        # in the problem's own units (each part's scale undone), as the KKT measure reads it
        sw = size[free]
        dual = np.abs(rd / sw).max(initial=0.0) / max(1.0, np.abs(g / sw).max(initial=0.0))
        feasible = np.abs(rp).max(initial=0.0) <= POLISH_EQ * scale_b
        stalled = feasible and dual > 0.5 * last  # rounding: Newton cannot do better here
        last = dual if feasible else np.inf
        if feasible and (dual <= POLISH_TIGHT or (stalled and dual <= POLISH_DUAL)):
            g_all = w * p * np.maximum(x, 0.0) ** (p - 1.0)
            reduced = g_all - A.T @ y
            tol = POLISH_SIGN * max(1.0, np.abs(g_all[used]).max(initial=0.0))
            wrong_lo = at_lo & (reduced < -tol)
            wrong_hi = at_hi & (reduced > tol)
            if not (wrong_lo.any() or wrong_hi.any()):
                return x, True
            worst = np.argmax(np.where(wrong_lo, -reduced, 0.0) + np.where(wrong_hi, reduced, 0.0))
            at_lo[worst] = at_hi[worst] = False  # its bound holds it with the wrong sign: let it go
            last = np.inf
            continue
        k = xw.size
        if not (np.isfinite(h).all() and np.isfinite(rd).all() and np.isfinite(rp).all()):
            return x, False
        if p > 2:
            dx, dy = _newton_step(Aw, h, rd, rp)
        else:  # the Hessian grows near 0: the whole KKT matrix is the better conditioned
            kkt = np.block([[np.diag(h), -Aw.T], [Aw, np.zeros((Aw.shape[0], Aw.shape[0]))]])
            step = _lstsq(kkt, -np.concatenate([rd, rp]))
            dx, dy = step[:k], step[k:]
        if not (np.isfinite(dx).all() and np.isfinite(dy).all()):
            return x, False
        with np.errstate(divide="ignore", invalid="ignore"):
            down = np.where(dx < 0, (lo[free] - xw) / dx, np.inf)
            up = np.where(dx > 0, (hi[free] - xw) / dx, np.inf)
        reach = np.minimum(down, up)
        alpha = 1.0
        if k and reach.min() < 1.0:  # a part reaches its bound first: it joins the bound there
            j = int(np.argmin(reach))
            alpha = max(reach[j], 0.0)
            where = np.flatnonzero(free)[j]
            (at_lo if down[j] <= up[j] else at_hi)[where] = True
            last = np.inf
        x[free] = xw + alpha * dx
        y = y + alpha * dy
        x[at_lo], x[at_hi] = lo[at_lo], hi[at_hi]
    return x, False


#: Floor of the polish's Hessian diagonal, relative to its largest entry (as the primal Newton's).
POLISH_HESS_FLOOR = 1e-20


def _newton_step(Aw, h, rd, rp):
    """The Newton step (dx, dy) of the equality-constrained problem: H dx - Aw^T dy = -rd, Aw dx = -rp,
    in the scaled step e = H^(1/2) dx with B = Aw H^(-1/2).  At large p the Hessian's diagonal spans 1e20
    and more (90 x^8 at p = 10), and a least-squares solve of the whole KKT matrix drops its small
    singular values, so that the step breaks the equations (salute, p = 10: 2e-3 a step); here the
    equations are met by a least-squares solve of B, whose conditioning is that of the scaled columns."""
    hf = np.maximum(h, POLISH_HESS_FLOOR * max(h.max(initial=0.0), 1e-300))
    dinv = 1.0 / np.sqrt(hf)
    B = Aw * dinv
    c = dinv * rd
    # min 1/2 |e|^2 + c.e s.t. B e = -rp: e = -c + B^+ (B c - rp)
    e = -c + _lstsq(B, B @ c - rp)
    # stationarity of the new point: B^T dy = c + e
    dy = _lstsq(B.T, c + e)
    return dinv * e, dy


def _lstsq(M, rhs):
    """np.linalg.lstsq's answer, or NaN where M or rhs is not finite or LAPACK's SVD does not converge
    (a frame run into overflow: not claimed, the batch goes on)."""
    if np.isfinite(M).all() and np.isfinite(rhs).all():
        try:
            return np.linalg.lstsq(M, rhs, rcond=None)[0]
        except np.linalg.LinAlgError:
            pass
    return np.full(M.shape[1], np.nan)

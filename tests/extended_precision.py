"""An extended-precision referee of min sum |x_j|^p s.t. A x = b, lb <= x <= ub: Newton's method on
the KKT equations at 50 digits (mpmath, the ``test`` extra), and a primal active-set method on top
of it that finds the optimum itself.  No rounding limits it: it judges the double-precision
backends, and measures how far the optimum of a rounded A moves when A moves by one ulp
(``scripts/referee_50_digits.py``)."""

import numpy as np
import pytest


def _kkt_at_50_digits(A, b, x, free, p):
    """Newton's method on the KKT equations with the variables ``free`` free and the rest held where
    ``x`` has them, at 50 digits (mpmath): (that KKT point, the bound multipliers ``grad - A^T lam``
    at it, both rounded to double).  No rounding limits this referee."""
    mpmath = pytest.importorskip("mpmath", reason="mpmath (the test extra) is not installed")
    mp = mpmath.mp
    mp.dps = 50
    n, m = A.shape
    xs = [mp.mpf(float(v)) for v in x]
    Am = mp.matrix(A.tolist())
    k = len(free)
    g0 = p * np.abs(x) ** (p - 1) * np.sign(x)  # the start's multipliers: A_F^T lam = grad_F, fitted
    fit = np.linalg.lstsq(A[:, free].T, g0[free], rcond=None)[0] if k else np.zeros(n)
    lam = [mp.mpf(float(v)) for v in fit]

    def mu(j, xs=xs, lam=lam):  # the gradient less A^T lam: 0 on free variables at the KKT point
        return p * abs(xs[j]) ** (p - 1) * mp.sign(xs[j]) - sum(Am[i, j] * lam[i] for i in range(n))

    def residual(xs, lam):
        F = mp.zeros(k + n, 1)
        for q, j in enumerate(free):
            F[q] = mu(j, xs, lam)
        for i in range(n):
            F[k + i] = sum(Am[i, j] * xs[j] for j in range(m)) - b[i]
        return F

    F = residual(xs, lam)
    for _ in range(400):  # Newton on [mu_F; A x - b] over (x_F, lam); linear where x_j -> 0 at p > 2
        J = mp.zeros(k + n, k + n)
        # the Hessian floored at 1e-40 of its largest entry (a free variable at 0 at p > 2: 0 there);
        # a modified Newton step, 10 digits inside the working precision
        hmax = max([p * (p - 1) * abs(xs[j]) ** (p - 2) for j in free] + [mp.mpf(1)])
        for q, j in enumerate(free):
            J[q, q] = max(p * (p - 1) * abs(xs[j]) ** (p - 2), hmax * mp.mpf(10) ** -40)
            for i in range(n):
                J[q, k + i] = -Am[i, j]
                J[k + i, q] = Am[i, j]
        step = mp.lu_solve(J, -F)
        alpha, size = mp.mpf(1), mp.norm(F)
        for _ in range(60):  # backtracking on |F|: a full step from far away overshoots at large p
            x_new = list(xs)
            for q, j in enumerate(free):
                x_new[j] = xs[j] + alpha * step[q]
            lam_new = [lam[i] + alpha * step[k + i] for i in range(n)]
            F_new = residual(x_new, lam_new)
            if mp.norm(F_new) < (1 - alpha / 10 ** 4) * size or alpha < mp.mpf(10) ** -12:
                break
            alpha /= 2
        xs, lam, F = x_new, lam_new, F_new
        if alpha * mp.norm(step) < mp.mpf(10) ** -35 or mp.norm(F) == 0:
            break
    return np.array([float(v) for v in xs]), np.array([float(mu(j, xs, lam)) for j in range(m)])


def kkt_point_at_50_digits(A, b, lb, ub, x, p):
    """The KKT point of the active set of ``x`` (on a bound within 1e-9) at 50 digits: (that point,
    whether it is the optimum: free variables inside their bounds, bound multipliers of the right
    sign, both decided at 50 digits)."""
    on_lb = np.isfinite(lb) & (x <= lb + 1e-9)
    on_ub = np.isfinite(ub) & (x >= ub - 1e-9)
    free = np.flatnonzero(~on_lb & ~on_ub)
    exact, mu = _kkt_at_50_digits(A, b, x, free, p)
    optimal = bool((exact[free] > lb[free]).all() and (exact[free] < ub[free]).all()
                   and (mu[on_lb] >= 0).all() and (mu[on_ub] <= 0).all())
    return exact, optimal


def optimum_at_50_digits(A, b, lb, ub, x, p, changes: int = 60):
    """The optimum itself at 50 digits, by a primal active-set method from the feasible point ``x``
    and its active set: the KKT point of the active set (:func:`_kkt_at_50_digits`); if a free
    variable lies past a bound there, the step toward it stops at the first bound (that variable
    joins the active set: convexity, the cost falls); else the bound variable whose multiplier has the
    most wrong sign is freed; until every sign is right (strictly convex: then it is the optimum)."""
    point = np.clip(np.asarray(x, float), lb, ub)
    on_lb = np.isfinite(lb) & (point <= lb + 1e-9)
    on_ub = np.isfinite(ub) & (point >= ub - 1e-9) & ~on_lb
    point[on_lb], point[on_ub] = lb[on_lb], ub[on_ub]
    for _ in range(changes):
        free = np.flatnonzero(~on_lb & ~on_ub)
        exact, mu = _kkt_at_50_digits(A, b, point, free, p)
        d = exact - point
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(d < 0, (lb - point) / d, np.where(d > 0, (ub - point) / d, np.inf))
        ratio[~(~on_lb & ~on_ub)] = np.inf
        j = int(np.argmin(ratio))
        if ratio[j] < 1.0:
            point = point + max(ratio[j], 0.0) * d
            if d[j] < 0:
                on_lb[j], point[j] = True, lb[j]
            else:
                on_ub[j], point[j] = True, ub[j]
            continue
        point = exact
        wrong = np.where(on_lb, -mu, np.where(on_ub, mu, -np.inf))
        j = int(np.argmax(wrong))
        if wrong[j] <= 0:
            return exact
        # freed a little inside its bound (on it, at 0, its Hessian at p > 2 is 0)
        inward = 1e-6 * max(1.0, np.abs(point).max())
        point[j] = point[j] + inward if on_lb[j] else point[j] - inward
        on_lb[j] = on_ub[j] = False
    raise AssertionError(f"no optimum within {changes} active-set changes")

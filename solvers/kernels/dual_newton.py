"""Our own exact path: a batched semismooth Newton method on the n-dimensional dual.

For ``min sum |sigma|^p / p  s.t.  A sigma = b, lb <= sigma <= ub`` (p > 1; lb = 0 unless
given) the minimiser of the Lagrangian for fixed multipliers ``lam`` (n,) is explicit,
``sigma(z) = clip(sign(z) |z|^(1/(p-1)), lb, ub)`` with ``z = A^T lam``, so the problem reduces
to the smooth convex dual ``psi(lam) = sum(z sigma - |sigma|^p/p) - lam^T b`` with gradient
``A sigma(z) - b`` and (generalised) Hessian ``A diag(dsigma/dz) A^T`` (n x n).  Newton steps
with Armijo backtracking, all frames at once; for p = 2 the iteration is finite (the step
is exact once the active set is right), so the answer is exact to rounding.
"""

from __future__ import annotations

import numpy as np

from problems.frames import FrameError

MAX_SLOPE = 1e8  # cap on dsigma/dz for p > 2 near sigma = 0
#: At p = 2 a frame within NEAR_REL * max(1, |b|) of the equations for NEAR_ITERATIONS Newton steps
#: (rounding stops the last digits of the 1e-12 target on ill-conditioned frames: reserves 1e4
#: times smaller in A than the muscles) stops iterating, unconverged, and :func:`solve_dual` hands
#: it to :func:`polish_p2`.  Other p keep iterating: a frame is converged at the target only.
NEAR_REL = 1e-9
NEAR_ITERATIONS = 5
#: Above this p the problem is solved in scaled stresses from a p = 2 warm start (see _scaled);
#: up to it the plain iteration converges in ~15 steps and is faster.
SCALE_ABOVE_P = 4.0
#: Above this p the primal Newton (solvers.kernels.primal_newton) goes first even without free variables: on
#: the salute it is then faster and more exact (at p = 6 it claims 601 of 601 frames in 9 ms, the dual
#: path 548 in 3 s, one of them 0.048 N/cm2 off the optimum); up to it the dual Newton is about twice
#: as fast (5.7 against 11.5 us a frame on the salute at p = 3).
PRIMAL_FIRST_ABOVE_P = 3.0


def _bounds(ub, lb) -> tuple[np.ndarray, np.ndarray]:
    """ub and lb (0 when None) as float arrays of one shape; lb > ub is an error naming the frame."""
    ub = np.asarray(ub, dtype=float)
    lb = np.zeros_like(ub) if lb is None else np.broadcast_to(np.asarray(lb, dtype=float), ub.shape)
    if np.any(lb > ub):
        f, j = (int(v) for v in np.argwhere(lb > ub)[0])
        raise FrameError(f"dual_newton: lb > ub at frame {f}, muscle {j} ({lb[f, j]} > {ub[f, j]})")
    return ub, lb


def primal_from_dual(z: np.ndarray, ub: np.ndarray, p: float, lb: np.ndarray | float = 0.0
                     ) -> tuple[np.ndarray, np.ndarray]:
    """sigma(z) = clip(sign(z) |z|^(1/(p-1)), lb, ub) and dsigma/dz (both shaped like z)."""
    if p == 2:
        raw = z
        slope = np.ones_like(z)
    else:
        za = np.abs(z)
        mag = za ** (1.0 / (p - 1.0))
        raw = np.sign(z) * mag
        with np.errstate(divide="ignore", invalid="ignore"):
            slope = np.where(za > 0, mag / ((p - 1.0) * np.maximum(za, 1e-300)), MAX_SLOPE)
        slope = np.minimum(slope, MAX_SLOPE)
    inside = (raw > lb) & (raw < ub)
    sigma = np.minimum(np.maximum(raw, lb), ub)
    return sigma, np.where(inside, slope, 0.0)


def _psi(lam, A, b, ub, p, lb=0.0):
    z = np.einsum("fnm,fn->fm", A, lam)
    sigma, slope = primal_from_dual(z, ub, p, lb)
    value = np.sum(z * sigma - np.abs(sigma) ** p / p, axis=1) - np.sum(lam * b, axis=1)
    return value, sigma, slope


def dual_newton(A, b, ub, p: float = 2.0, lam0=None, tol_rel: float = 1e-12,
                max_iterations: int = 100, lb=None):
    """Solve F frames; returns (sigma (F, m), lam (F, n), iterations (F,), converged (F,)).

    ``ub`` may hold ``inf`` (no upper bound); ``lb`` (F, m) defaults to 0 and may hold
    ``-inf``.  Frames that do not converge are flagged; the caller decides whether they are
    infeasible (see ``solvers.kernels.feasibility``).
    """
    A = np.asarray(A, dtype=float)
    b = np.asarray(b, dtype=float)
    ub, lb = _bounds(ub, lb)
    if p > SCALE_ABOVE_P and lam0 is None:
        return _scaled(A, b, ub, p, tol_rel, max_iterations, lb)
    frames, n, _ = A.shape
    if lam0 is None:
        # Least-squares start (a pseudoinverse: a rank-deficient frame, e.g. a zero or a
        # repeated row of A, gets a start too, and its own convergence flag, not an error).
        gram = A @ A.transpose(0, 2, 1)
        try:
            lam = np.linalg.solve(gram, b[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            lam = (np.linalg.pinv(gram, hermitian=True) @ b[:, :, None])[:, :, 0]
    else:
        lam = np.array(lam0, dtype=float)
    tol = tol_rel * np.maximum(1.0, np.abs(b).max(axis=1))
    iterations = np.zeros(frames, dtype=int)
    near = np.zeros(frames, dtype=int)
    converged = np.zeros(frames, dtype=bool)
    sigma = np.zeros((frames, A.shape[2]))
    active = np.arange(frames)
    eye = np.eye(n)
    scale_a = np.einsum("fnm,fnm->f", A, A) / n  # trace(A A^T) / n per frame
    for _ in range(max_iterations):
        a, bb, uu, ll, lo = A[active], b[active], ub[active], lam[active], lb[active]
        val, sig, slope = _psi(ll, a, bb, uu, p, lo)
        grad = np.einsum("fnm,fm->fn", a, sig) - bb
        sigma[active] = sig
        gmax = np.abs(grad).max(axis=1)
        done = gmax <= tol[active]
        converged[active[done]] = True
        if p == 2:  # near the target for long: the polish finishes (left unconverged here)
            near[active] += gmax <= NEAR_REL * np.maximum(1.0, np.abs(bb).max(axis=1))
            done |= near[active] > NEAR_ITERATIONS
        keep = ~done
        active, a, bb, uu, ll, lo = active[keep], a[keep], bb[keep], uu[keep], ll[keep], lo[keep]
        val, grad, slope = val[keep], grad[keep], slope[keep]
        if active.size == 0:
            break
        iterations[active] += 1
        hess = np.einsum("fnm,fm,fkm->fnk", a, slope, a)
        # Regularised relative to the frame's A A^T as well (1e-12): where the generalised
        # Hessian is rank deficient (many muscles on a bound, e.g. with general lb) the Newton
        # step stays a scaled gradient step in its null space instead of a huge one.
        reg = 1e-12 * np.maximum(np.trace(hess, axis1=1, axis2=2), 1e-300) / n + 1e-14 + 1e-12 * scale_a[active]
        step = -np.linalg.solve(hess + reg[:, None, None] * eye, grad[:, :, None])[:, :, 0]
        slope_dir = np.sum(grad * step, axis=1)
        t = np.ones(active.size)
        pending = np.ones(active.size, dtype=bool)
        for _ in range(40):
            trial = ll + t[:, None] * step
            new_val, _, _ = _psi(trial, a, bb, uu, p, lo)
            ok = new_val <= val + 1e-4 * t * slope_dir + 1e-14 * np.abs(val)
            pending &= ~ok
            if not pending.any():
                break
            t = np.where(pending, 0.5 * t, t)
        lam[active] = ll + t[:, None] * step
    return sigma, lam, iterations, converged


def _scaled(A, b, ub, p, tol_rel, max_iterations, lb):
    """p > SCALE_ABOVE_P: solve in u = sigma / s, s the p = 2 solution's peak stress, from a warm start.

    Scaling puts the stresses near 1, so ``u^(p-1)`` stays well conditioned for large p; the
    multipliers start from the least-squares fit of ``A_s^T lam = u_2^(p-1)`` over the
    p = 2 solution's active muscles.
    """
    sigma2, _, it2, conv2 = dual_newton(A, b, ub, 2.0, None, tol_rel, max_iterations, lb)
    scale = np.maximum(sigma2.max(axis=1), 1e-9)
    a_s = A * scale[:, None, None]
    u2 = sigma2 / scale[:, None]
    lam0 = np.empty(b.shape)
    for f in range(A.shape[0]):
        active = u2[f] > 1e-9
        lam0[f] = np.linalg.lstsq(a_s[f][:, active].T, u2[f, active] ** (p - 1), rcond=None)[0]
    u, lam, iters, conv = dual_newton(a_s, b, ub / scale[:, None], p, lam0, tol_rel, max_iterations,
                                      lb / scale[:, None])
    return u * scale[:, None], lam, iters + it2, conv & conv2


def polish_p2(A, b, lb, ub, sigma, tol_rel: float = 1e-12, rounds: int = 60) -> tuple[np.ndarray, bool]:
    """p = 2 on one frame: an active-set iteration from ``sigma``'s active set, each step the
    minimum-norm solution on the free variables by SVD (the conditioning of A, not of A A^T as in
    the dual's Newton system).  Free variables that leave their bounds are fixed there; then the
    fixed one whose multiplier has the most wrong sign is freed.  Returns (sigma, verified): verified when the
    equations hold to ``tol_rel`` max(1, |b|), every bound holds, and the multipliers have the signs of
    an optimum (the KKT conditions of min sum sigma^2)."""
    scale = max(1.0, float(np.abs(b).max()))
    width = 1e-12 * np.maximum(1.0, np.abs(sigma))
    at_lb = np.isfinite(lb) & (sigma <= lb + width)
    at_ub = np.isfinite(ub) & (sigma >= ub - width) & ~at_lb
    best, best_res = sigma.copy(), np.inf
    for _ in range(rounds):
        fixed = at_lb | at_ub
        s = np.where(at_lb, lb, np.where(at_ub, ub, 0.0))
        free = ~fixed
        if not free.any():
            break
        r = b - A[:, fixed] @ s[fixed]
        y, *_ = np.linalg.lstsq(A[:, free], r, rcond=None)  # minimum norm: y = A_F^T lam
        s[free] = y
        lam, *_ = np.linalg.lstsq(A[:, free].T, y, rcond=None)
        z = A.T @ lam  # the unconstrained minimiser of the Lagrangian
        low = free & (s < lb)
        high = free & (s > ub)
        if low.any() or high.any():  # fixed at the bounds they cross, then solved again
            at_lb |= low
            at_ub |= high
            continue
        # each z_j to its own rounding (|a_j| |lam|: lam is large where some columns are small)
        bound = np.where(at_lb, lb, np.where(at_ub, ub, 0.0))
        tol_z = 1e-12 * np.abs(A).sum(axis=0) * np.abs(lam).max() + 1e-9 * np.maximum(1.0, np.abs(bound))
        wrong = (at_lb & (z > lb + tol_z)) | (at_ub & (z < ub - tol_z))
        res = float(np.abs(A @ s - b).max())
        if res < best_res:
            best, best_res = s.copy(), res
        if not wrong.any():
            ok = res <= tol_rel * scale and bool(np.all(s >= lb) and np.all(s <= ub))
            return (s, True) if ok else (best, False)
        worst = int(np.argmax(np.where(wrong, np.abs(z - bound) / tol_z, -np.inf)))  # freed one at a time
        at_lb[worst] = at_ub[worst] = False
    return best, False


def _dual(A, b, ub, lb, p, compiled):
    """The dual Newton: compiled for p <= SCALE_ABOVE_P, this module's numpy iteration otherwise."""
    if compiled and p <= SCALE_ABOVE_P:
        from solvers.kernels.dual_newton_compiled import dual_newton_compiled

        return dual_newton_compiled(A, b, ub, p=p, lb=lb)
    return dual_newton(A, b, ub, p=p, lb=lb)


def _primal_on(A, b, lb, ub, p, frames, sigma, lam, iters, conv) -> None:
    """The primal Newton on ``frames`` (indices), its claims written into the batch's arrays."""
    from solvers.kernels.primal_newton import primal_newton

    if not frames.size:
        return
    x, more, ok = primal_newton(A[frames], b[frames], lb[frames], ub[frames], p)
    take = frames[ok]
    sigma[take], conv[take] = x[ok], True
    lam[take] = np.nan  # the primal Newton keeps no multipliers
    iters[frames] = iters[frames] + more


def solve_dual(A, b, ub, p: float = 2.0, lb=None, compiled: bool = True, weights=None):
    """The exact batched solve every caller uses: min sum_j w_j |sigma_j|^p (``weights`` w > 0, (m,) or
    (F, m); None: 1, the stress criteria) s.t. A sigma = b, lb <= sigma <= ub.  Weights are a change of
    variables, ``y = w^(1/p) sigma`` (columns of A divided, bounds multiplied by w^(1/p)): exact, so
    every kernel below takes them (w = 1/ub^p: the activation criterion of SO with physiology on).

    For p > 2 (``compiled``) the compiled active-set Newton on the primal (:mod:`solvers.kernels.primal_newton`)
    goes first where variables cross 0 inside their bounds (reserves: there the dual Hessian is
    infinite) or p > PRIMAL_FIRST_ABOVE_P (where it is both faster and more exact than the dual), and
    the dual Newton takes what it leaves; otherwise the compiled dual Newton
    (:mod:`solvers.kernels.dual_newton_compiled`) goes first and the primal Newton takes what it leaves. p <= 2,
    and ``compiled`` False (the independent reference): the dual Newton alone, compiled for p <=
    SCALE_ABOVE_P, this module's numpy iteration above it. At p = 2 a frame the Newton iteration leaves
    unconverged (an ill-conditioned dual: columns of A whose scales differ by 1e4 and more) gets
    :func:`polish_p2` from its answer; a frame still unconverged then (any p) is solved by the interior
    point of :mod:`solvers.kernels.ipm`, claimed where its KKT conditions hold.

    For p != 2 all of it runs on the problem with the variables that the equations alone fix taken
    out (:mod:`solvers.kernels.presolve`: a gait model's pelvis residuals), whose cost would otherwise swamp
    every relative stopping rule at p >= 3; those frames' multipliers are NaN."""
    from solvers.kernels.presolve import solve_presolved

    ub_full, lb_full = _bounds(ub, lb)
    A = np.asarray(A, dtype=float)
    b = np.asarray(b, dtype=float)
    if weights is not None:
        w = np.broadcast_to(np.asarray(weights, dtype=float), ub_full.shape)
        if not (np.isfinite(w).all() and (w > 0).all()):
            raise ValueError("solve_dual: weights must be finite and > 0")
        s = w ** (1.0 / p)
        y, lam, iters, conv = solve_dual(A / s[:, None, :], b, ub_full * s, p, lb_full * s, compiled)
        return y / s, lam, iters, conv
    if p == 2:  # its active-set finish is exact whatever the cost's scale (gait10dof18musc: 1.4e-9
        # N/cm2 from DAQP with the presolve, 2.9e-9 without), and the presolve would cost a third more
        return _solve_exact(A, b, lb_full, ub_full, p, compiled)
    return solve_presolved(lambda *frames: _solve_exact(*frames, p, compiled), A, b, lb_full, ub_full)


def _solve_exact(A, b, lb_full, ub_full, p, compiled):
    """:func:`solve_dual` on frames that the presolve has seen (bounds in full)."""
    finite = np.isfinite(A).all(axis=(1, 2)) & np.isfinite(b).all(axis=1)
    crossing = bool(np.any((lb_full < 0) & (ub_full > 0)))
    if compiled and p > 2 and (crossing or p > PRIMAL_FIRST_ABOVE_P):
        F, n, m = A.shape
        sigma, lam = np.full((F, m), np.nan), np.full((F, n), np.nan)
        iters, conv = np.zeros(F, dtype=np.int64), np.zeros(F, dtype=bool)
        _primal_on(A, b, lb_full, ub_full, p, np.flatnonzero(finite), sigma, lam, iters, conv)
        rest = np.flatnonzero(~conv & finite)
        if rest.size and not crossing:  # the dual Newton only stalls where variables cross 0
            s2, l2, i2, c2 = _dual(A[rest], b[rest], ub_full[rest], lb_full[rest], p, compiled)
            take = rest[c2]
            sigma[take], lam[take], conv[take] = s2[c2], l2[c2], True
            iters[rest] += i2
    else:
        sigma, lam, iters, conv = _dual(A, b, ub_full, lb_full, p, compiled)
        if compiled and p > 2:
            _primal_on(A, b, lb_full, ub_full, p, np.flatnonzero(~conv & finite), sigma, lam, iters, conv)
    if p == 2:
        for f in np.flatnonzero(~conv):
            if np.isfinite(sigma[f]).all():
                sigma[f], conv[f] = polish_p2(A[f], b[f], lb_full[f], ub_full[f], sigma[f])
    todo = np.flatnonzero(~conv & finite)
    if todo.size:  # the frames both Newton methods leave
        from solvers.kernels.ipm import solve_ipm

        x, ok, more = solve_ipm(A[todo], b[todo], lb_full[todo], ub_full[todo], p)
        done = todo[ok]
        sigma[done], conv[done] = x[ok], True
        lam[done] = np.nan  # the interior point's multipliers are of its scaled problem
        iters[todo] = iters[todo] + more
    return sigma, lam, iters, conv



def warm_frames(n: int, m: int):
    """(A, b, lb, ub) of a few random feasible frames of this size with some muscles at their bounds, for a
    solver's setup to solve once: every kernel and module a real batch may reach (the active-set finish,
    the presolve, the certificate, the Python around them) is then loaded in the setup, not in the first
    solve (``bench perf --first-call``: a fresh process had paid 5-15 ms of it, 6.5 ms alone against 1.4 ms
    after other cases); None where the size has no such frames."""
    from problems.random_frames import random_frames

    if n < 1 or m < n:
        return None
    r = random_frames(n, m, 16, seed=1)
    ub = np.minimum(r.ub, np.maximum(r.sigma_feasible_Ncm2 * 1.02, 1e-3))  # some bounds active
    return r.A, r.b, r.lb, ub

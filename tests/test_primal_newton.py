"""The active-set primal Newton (exact p > 2 with free variables) against closed forms, the KKT
conditions, CasADi/IPOPT (independent) and the interior point, on frames shaped like gait."""

import numpy as np
import pytest

from problems.random_frames import gait_frames
from solvers.base import certify, kkt_residual
from solvers.kernels.dual_newton import solve_dual
from solvers.kernels.nlp import NLPSolver
from solvers.kernels.primal_newton import primal_newton


def _grad(x, p):
    return p * np.sign(x) * np.abs(x) ** (p - 1)


@pytest.mark.parametrize("p", [2.5, 3.0, 4.0, 6.0, 10.0])
def test_one_equation_free_variables_closed_form(p):
    """min sum |x_j|^p s.t. a^T x = b, no bounds: x_j = t sign(a_j) |a_j|^(1/(p-1)), t from the
    equation; columns 1e4 apart and of both signs."""
    rng = np.random.default_rng(1)
    frames, m = 8, 9
    a = rng.uniform(0.5, 2.0, size=(frames, 1, m)) * np.geomspace(1e-2, 1e2, m)
    a *= rng.choice([-1, 1], size=(frames, 1, m))
    b = rng.uniform(-5, 5, size=(frames, 1))
    lb, ub = np.full((frames, m), -np.inf), np.full((frames, m), np.inf)
    x, _, ok = primal_newton(a, b, lb, ub, p)
    assert ok.all()
    shape = np.sign(a[:, 0]) * np.abs(a[:, 0]) ** (1 / (p - 1))
    t = b[:, 0] / np.sum(a[:, 0] * shape, axis=1)
    exact = t[:, None] * shape
    assert np.abs(x - exact).max() <= 1e-9 * np.abs(exact).max()


def _casadi_costs_agree(r, x, p, at_least):
    """CasADi/IPOPT (independent) on the same frames: where it certifies (at least ``at_least`` frames), the
    costs agree to 1e-8 relative and ours is never the higher.  Returns (its stresses, the frames both certify)."""
    casadi = NLPSolver(p=p, backend="casadi")
    casadi.setup(*r.A.shape[1:])
    ref = casadi.solve_frames(r.A, r.b, r.lb, r.ub).sigma_Ncm2
    both = certify(r.A, r.b, r.lb, r.ub, ref)[2]
    assert both.sum() >= at_least
    c, c_ref = (np.sum(np.abs(v[both]) ** p, axis=1) for v in (x, ref))
    assert np.max(np.abs(c - c_ref) / c_ref) <= 1e-8
    assert np.all(c <= c_ref * (1 + 1e-12))  # ours is never the worse of the two
    return ref, both


@pytest.mark.parametrize("p", [3.0, 4.0, 6.0, 10.0])
def test_claims_on_gait_shaped_frames_meet_kkt_and_agree_with_casadi(p):
    """Every claimed frame is certified and meets the KKT conditions to 1e-9; where CasADi/IPOPT
    (scaled per variable, bounds not relaxed) also certifies, the costs agree to 1e-8 relative, ours
    is never the higher, and the stresses agree to 1e-4 of the largest up to p = 6.  At p = 10 they
    do not: a muscle at 0.17-0.24 N/cm² beside a largest stress of 5 adds 1e-13 of the cost, below
    IPOPT's tolerance; there ours is the more stationary of the two (KKT residual below IPOPT's)."""
    r = gait_frames(10, 28, 16, seed=5)
    x, _, ok = primal_newton(r.A, r.b, r.lb, r.ub, p)
    assert ok.all()
    assert certify(r.A, r.b, r.lb, r.ub, x)[2].all()
    assert np.all(x >= r.lb) and np.all(x <= r.ub)
    assert kkt_residual(r.A, x, r.lb, r.ub, _grad(x, p)).max() <= 1e-9
    ref, both = _casadi_costs_agree(r, x, p, 8)
    if p <= 6:
        assert np.abs(x[both] - ref[both]).max() <= 1e-4 * np.abs(ref[both]).max()
    else:
        k_ours = kkt_residual(r.A[both], x[both], r.lb[both], r.ub[both], _grad(x[both], p))
        k_ref = kkt_residual(r.A[both], ref[both], r.lb[both], r.ub[both], _grad(ref[both], p))
        assert np.all(k_ours <= np.maximum(k_ref, 1e-12))


@pytest.mark.parametrize("p", [3.0, 4.0])
def test_on_actuator_heavy_frames_the_normal_equations_steps_reach_the_optimum(p):
    """Up to p = 4 the Newton steps come from the normal equations (refined once); on frames with unbounded
    residuals and reserves whose columns lie 1e2-1e4 below the muscles' (bench scale's actuator-heavy shape),
    every frame is claimed, certified and a KKT point to 1e-9; its costs equal CasADi/IPOPT's (independent)
    to 1e-8 where that certifies, ours never the higher; and on three frames the answer is the optimum found
    at 50 digits to 1e-9 of the largest stress (IPOPT's own stresses are not a referee here: at p = 4 the
    cost is so flat in the reserves that they lie 1.5e-5 of the largest off, KKT residual 1.6e-11 to ours
    2e-15)."""
    from extended_precision import optimum_at_50_digits

    from problems.random_frames import actuator_frames

    r = actuator_frames(10, 40, 12, seed=3)
    x, _, ok = primal_newton(r.A, r.b, r.lb, r.ub, p)
    assert ok.all()
    assert certify(r.A, r.b, r.lb, r.ub, x)[2].all()
    assert kkt_residual(r.A, x, r.lb, r.ub, _grad(x, p)).max() <= 1e-9
    _casadi_costs_agree(r, x, p, 6)
    for f in (0, 5, 11):
        exact = optimum_at_50_digits(r.A[f], r.b[f], r.lb[f], r.ub[f], x[f], p)
        assert np.abs(x[f] - exact).max() <= 1e-9 * np.abs(exact).max()


def test_warm_and_cold_starts_give_the_same_optimum():
    """The optimum is unique (strictly convex): starting each frame from the previous one's answer
    or from its own p = 2 optimum gives the same stresses."""
    r = gait_frames(23, 100, 20, seed=2)
    warm = primal_newton(r.A, r.b, r.lb, r.ub, 3.0)
    cold = primal_newton(r.A, r.b, r.lb, r.ub, 3.0, warm=False)
    assert warm[2].all() and cold[2].all()
    assert np.abs(warm[0] - cold[0]).max() <= 1e-7 * np.abs(cold[0]).max()


def test_agrees_with_the_interior_point_where_both_claim():
    r = gait_frames(10, 28, 30, seed=8)
    from solvers.kernels.ipm import solve_ipm

    x, _, ok = primal_newton(r.A, r.b, r.lb, r.ub, 2.5)
    xi, oki, _ = solve_ipm(r.A, r.b, r.lb, r.ub, 2.5)
    both = ok & oki
    assert both.sum() >= 20
    assert np.abs(x[both] - xi[both]).max() <= 1e-7 * np.abs(xi[both]).max()


def test_solve_dual_takes_the_primal_path_with_reserves_and_leaves_no_frame():
    r = gait_frames(10, 28, 12, seed=3)
    sigma, lam, _, conv = solve_dual(r.A, r.b, r.ub, p=3.0, lb=r.lb)
    assert conv.all() and np.isnan(lam).all()  # the primal path keeps no multipliers
    # the same answer as the primal Newton on the whole problem, which solve_dual gives it presolved
    # (the pelvis actuators fixed by the equations taken out): the same optimum to rounding
    x, _, ok = primal_newton(r.A, r.b, r.lb, r.ub, 3.0)
    assert ok.all()
    assert np.abs(sigma - x).max() <= 1e-9 * np.abs(x).max()


def test_an_infeasible_frame_is_not_claimed():
    r = gait_frames(10, 28, 3, seed=4)
    A = r.A.copy()
    A[1, 0, :] = 0.0  # the first equation has no variable, and b says it needs one
    x, _, ok = primal_newton(A, r.b, r.lb, r.ub, 3.0)
    assert not ok[1]
    assert ok[0] and ok[2]


def test_p_at_most_2_is_refused():
    r = gait_frames(10, 28, 2, seed=4)
    with pytest.raises(ValueError, match="p > 2"):
        primal_newton(r.A, r.b, r.lb, r.ub, 2.0)

"""The interior point for the p-norm criteria (solvers.kernels.ipm), and the exact kernel that hands it the
frames Newton on the dual leaves (solvers.kernels.dual_newton.solve_dual): analytic answers, KKT
conditions, the certificate, and agreement with CasADi/IPOPT on frames shaped like gait problems
(unbounded reserves, columns 1e4 apart, lb != 0)."""

import numpy as np
import pytest

from problems.random_frames import random_frames
from solvers.base import TOLERANCES, certify, kkt_residual
from solvers.kernels.dual_newton import solve_dual
from solvers.kernels.ipm import solve_ipm

PS = (1.5, 2.0, 3.0, 4.0, 6.0, 10.0)


def _grad(x, p, w=1.0):
    return w * p * np.sign(x) * np.abs(x) ** (p - 1)


@pytest.mark.parametrize("p", PS)
def test_weighted_simplex_has_its_closed_form(p):
    """min sum w_i x_i^p s.t. sum x_i = 1, x >= 0: x_i proportional to w_i^(-1/(p-1))."""
    w = np.array([1.0, 2.0, 5.0, 0.5, 3.0])
    A, b = np.ones((1, 1, 5)), np.ones((1, 1))
    x, ok, _ = solve_ipm(A, b, np.zeros((1, 5)), np.full((1, 5), np.inf), p, weights=w)
    want = w ** (-1 / (p - 1))
    want /= want.sum()
    assert ok.all()
    np.testing.assert_allclose(x[0], want, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("p", PS)
def test_free_variables_of_both_signs_and_scales_1e4_apart_have_their_closed_form(p):
    """min sum |x_i|^p s.t. a.x = b, x free: p |x_i|^(p-1) sign(x_i) = lambda a_i, so
    x_i = sign(lambda a_i) |lambda a_i / p|^(1/(p-1)) with lambda from the equation."""
    a = np.array([1.0, -0.5, 1e-2, -1e-3, 1e-4, 2.0])
    b = 0.7
    q = p / (p - 1)
    lam_over_p = (b / np.sum(np.abs(a) ** q)) ** (p - 1)  # b > 0: lambda > 0
    want = np.sign(a) * np.abs(lam_over_p * a) ** (1 / (p - 1))
    x, ok, _ = solve_ipm(a[None, None, :], np.array([[b]]), np.full((1, 6), -np.inf), np.full((1, 6), np.inf), p)
    assert ok.all()
    np.testing.assert_allclose(x[0], want, rtol=1e-8, atol=1e-12 * np.abs(want).max())
    assert abs(a @ x[0] - b) <= 1e-13


@pytest.mark.parametrize("p", PS)
def test_the_closed_form_holds_whatever_the_last_bits_of_a_and_b(p):
    """The problem above with a and b moved by up to 4 units in the last place, 40 times: what the
    vector width, the BLAS kernel or an FMA may change.  Every one is claimed and equals its closed
    form.  (Mehrotra's second-order correction after a blocked predictor step had thrown the iterates
    out at p = 6: 114 of 300 such changes stopped after 200 iterations, uncertified, one stress of the
    wrong sign; on an AVX-512 machine the unchanged problem did.)"""
    eps = np.finfo(float).eps
    rng = np.random.default_rng(7)
    a0, b0 = np.array([1.0, -0.5, 1e-2, -1e-3, 1e-4, 2.0]), 0.7
    q = p / (p - 1)
    for _ in range(40):
        a = a0 * (1.0 + eps * rng.integers(-4, 5, a0.shape))
        b = b0 * (1.0 + eps * rng.integers(-4, 5))
        want = np.sign(a) * np.abs((b / np.sum(np.abs(a) ** q)) ** (p - 1) * a) ** (1 / (p - 1))
        x, ok, _ = solve_ipm(a[None, None, :], np.array([[b]]), np.full((1, 6), -np.inf), np.full((1, 6), np.inf), p)
        assert ok.all()
        np.testing.assert_allclose(x[0], want, rtol=1e-8, atol=1e-12 * np.abs(want).max())


@pytest.mark.parametrize("name", ["salute", "salute_loaded"])
@pytest.mark.parametrize("p", [6.0, 10.0])
def test_alone_it_claims_every_frame_of_the_salute_at_large_p(name, p):
    """The interior point is the exact kernel's last resort, so it must hold where the Newton methods may
    not on another CPU: on every sixth frame of the salute problems at p = 6 and 10 it claims every
    frame, each certified and a KKT point.  (Scaled by the minimum-norm answer and the bounds, it claimed
    none of them at p = 10: the scaled gradients of the small stresses were below its tolerances, and
    its polish's Newton step dropped the equations with the Hessian's small singular values.)"""
    from problems.registry import get_problem

    fs = get_problem(name).frames()
    rows = np.arange(0, fs.n_frames, 6)
    A, b, lb, ub = fs.A[rows], fs.b[rows], fs.lb[rows], fs.ub[rows]
    x, ok, _ = solve_ipm(A, b, lb, ub, p)
    assert ok.all()
    assert certify(A, b, lb, ub, x, TOLERANCES)[2].all()
    assert (kkt_residual(A, x, lb, ub, _grad(x, p)) <= 1e-9).all()


def _gait_like(seed=3, frames=12):
    """Random feasible frames (6 joints, 24 muscles, lb = 1 % of sigma_max) with six unbounded
    reserve columns whose scales are 1e-2 to 1e-4 of the muscles'."""
    r = random_frames(6, 24, frames, seed=seed)
    scales = (1e-2, 3e-3, 1e-3, 3e-4, 1e-4, 1e-2)
    cols = np.stack([r.A[:, :, k] * s for k, s in enumerate(scales)], axis=2)
    A = np.concatenate([r.A, cols], axis=2)
    lb = np.concatenate([np.full_like(r.lb, 0.3139), np.full((frames, 6), -np.inf)], axis=1)
    ub = np.concatenate([r.ub, np.full((frames, 6), np.inf)], axis=1)
    b = r.b + np.einsum("fnm,fm->fn", A[:, :, :24], np.full((frames, 24), 0.3139))
    return A, b, lb, ub


@pytest.mark.parametrize("p", PS)
def test_what_it_claims_meets_the_certificate_and_the_kkt_conditions(p):
    A, b, lb, ub = _gait_like()
    x, ok, _ = solve_ipm(A, b, lb, ub, p)
    if p <= 2:
        assert ok.all()
    assert certify(A[ok], b[ok], lb[ok], ub[ok], x[ok], TOLERANCES)[2].all()
    assert (kkt_residual(A[ok], x[ok], lb[ok], ub[ok], _grad(x[ok], p)) <= 1e-9).all()


def _gait():
    from problems.files.problem_file import read
    from problems.files.shared_data import shared_root
    from problems.registry import get_problem

    spec = __import__("pathlib").Path(__file__).parents[1] / "bench/studies/problems/opensim_examples.toml"
    if not (shared_root() / "opensim-models/gait10dof18musc/subject01.osim").is_file():
        pytest.skip(f"OpenSim's gait10dof18musc example is not in {shared_root()} (see docs/opensim-data.md)")
    files = read(str(spec))
    try:
        return get_problem("gait10dof18musc", files=files).frames()
    except Exception as exc:  # no OpenSim and no cached frames
        pytest.skip(f"gait10dof18musc's frames cannot be built here ({exc})")


@pytest.mark.parametrize("p, at_least", [(1.5, 73), (2.0, 73), (2.5, 73), (3.0, 73), (4.0, 60), (6.0, 60)])
def test_the_exact_kernel_on_gait_with_reserves(p, at_least):
    """gait10dof18musc (18 muscles, 10 unbounded reserve and residual actuators, columns 1e4 apart):
    solve_dual (Newton on the dual, then the interior point for the frames it leaves) converges on
    (nearly) every frame, each claim certified and meeting the KKT conditions, and its cost agrees
    with CasADi/IPOPT's (an independent solver) where both certify."""
    from bench.harness.cases import make_solver
    from bench.harness.settings import default_settings

    fs = _gait()
    A, b, lb, ub = fs.A, fs.b, fs.lb, fs.ub
    sigma, _, _, conv = solve_dual(A, b, ub, p=p, lb=lb)
    assert conv.sum() >= at_least
    assert certify(A[conv], b[conv], lb[conv], ub[conv], sigma[conv], TOLERANCES)[2].all()
    assert (kkt_residual(A[conv], sigma[conv], lb[conv], ub[conv], _grad(sigma[conv], p)) <= 1e-9).all()
    rows = np.flatnonzero(conv)[::6]
    settings = default_settings().with_overrides({"criterion.p": p})
    ref = make_solver("nlp_p", "casadi", settings=settings).solve_frames(A[rows], b[rows], lb[rows], ub[rows])
    both = certify(A[rows], b[rows], lb[rows], ub[rows], np.nan_to_num(ref.sigma_Ncm2), TOLERANCES)[2]
    assert both.sum() >= len(rows) - 1
    cost = (np.abs(sigma[rows]) ** p).sum(axis=1)
    cost_ref = (np.abs(ref.sigma_Ncm2) ** p).sum(axis=1)
    np.testing.assert_allclose(cost[both], cost_ref[both], rtol=1e-6)
    assert (cost[both] <= cost_ref[both] * (1 + 1e-7)).all()  # never above IPOPT's but by rounding


def test_an_infeasible_frame_is_not_claimed():
    A = np.array([[[1.0, 1.0]]])
    x, ok, _ = solve_ipm(A, np.array([[5.0]]), np.zeros((1, 2)), np.ones((1, 2)), 3.0)
    assert not ok.any()


def test_the_activation_criterions_optimum_is_the_weighted_problems_and_never_above_an_answer(salute):
    """Scoring's exact optimum of (sum (sigma/u)^2)^(1/2) (a p = 2 problem in y = sigma/u) equals the
    interior point's on the weighted problem (weights 1/u^2, an independent code), and no certified
    answer of the frames is below it."""
    from bench.harness.cases import make_solver
    from bench.harness.metrics import activation_scale
    from bench.harness.scoring import activation_optimum
    from solvers.method import run_open_loop

    frames = salute.frames()
    rows = np.arange(0, frames.n_frames, 25)
    run = run_open_loop(make_solver("qp_bounded", "dual_newton"), frames.take(rows))
    u = activation_scale(run)
    opt = activation_optimum(run, u)
    x, ok, _ = solve_ipm(run.faced.A, run.faced.b, run.lb, run.ub, 2.0, weights=1.0 / u ** 2)
    assert ok.all() and np.isfinite(opt).all()
    np.testing.assert_allclose(opt, np.sqrt(((x / u) ** 2).sum(axis=1)), rtol=1e-8)
    answer = np.sqrt(((run.answer.sigma_Ncm2 / u) ** 2).sum(axis=1))  # the Σσ² optimum: another feasible answer
    assert (answer >= opt * (1 - 1e-12)).all() and (answer > opt * (1 + 1e-6)).any()

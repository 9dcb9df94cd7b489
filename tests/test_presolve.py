"""The presolve (variables the equations alone fix) and what it is for: exact answers at large p on
gait-shaped problems, where those variables' cost swamps every relative test."""

import numpy as np
import pytest
from extended_precision import kkt_point_at_50_digits, optimum_at_50_digits

from problems.random_frames import gait_frames, random_frames
from solvers.base import kkt_residual
from solvers.kernels.dual_newton import solve_dual
from solvers.kernels.presolve import fixed_by_equations


def grad(x, p):
    return p * np.sign(x) * np.abs(x) ** (p - 1)


def pelvis_frames(frames: int, seed: int, residual: float = 300.0):
    """Gait-shaped frames whose first three equations hold the pelvis actuators alone, in exact zeros
    (as generalised forces are written; gait_frames' accelerations M^-1 G mix the rows, which leaves
    those actuators fixed only to rounding, 1e-16, which at 1e22 in the cost's gradient moves the
    rounded problem's exact optimum: no referee for the physical one), and large pelvis residuals."""
    r = gait_frames(10, 28, frames, seed=seed)
    A = r.A.copy()
    A[:, :3, :] = 0.0
    for i in range(3):
        A[:, i, 18 + i] = 0.01 * (i + 1)
    sigma = r.sigma_feasible_Ncm2.copy()
    sigma[:, 18:21] *= residual
    return A, np.einsum("fnm,fm->fn", A, sigma), r.lb, r.ub


def test_a_variable_alone_in_an_equation_is_fixed_and_the_rest_solved_analytically():
    # x0 = 5 alone; x1 + x2 = 2 with min x1^p + x2^p: x1 = x2 = 1 for every p
    A = np.array([[[1.0, 0.0, 0.0], [0.0, 1.0, 1.0]]])
    b = np.array([[5.0, 2.0]])
    fixed, value, _ = fixed_by_equations(A, b)
    assert fixed.tolist() == [[True, False, False]]
    assert value[0, 0] == pytest.approx(5.0, rel=1e-14)
    for p in (1.5, 3.0, 6.0, 10.0):
        sigma, _, _, conv = solve_dual(A, b, np.full((1, 3), np.inf), p=p, lb=np.zeros((1, 3)))
        assert conv[0]
        np.testing.assert_allclose(sigma[0], [5.0, 1.0, 1.0], rtol=1e-12)


def test_fixed_variables_do_not_depend_on_how_the_rows_are_written():
    # the row space, not the rows: mixing the equations (any invertible M) fixes the same variables
    A = np.array([[[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 1.0, 2.0], [0.0, 0.0, 1.0, -1.0]]])
    M = np.array([[2.0, 1.0, 0.5], [-1.0, 3.0, 1.0], [0.3, 0.2, 1.0]])
    b = np.array([[4.0, 1.0, 0.5]])
    f1, v1, _ = fixed_by_equations(A, b)
    f2, v2, _ = fixed_by_equations(M @ A, (M @ b[0])[None])
    assert f1.tolist() == f2.tolist() == [[True, False, False, False]]
    assert v2[0, 0] == pytest.approx(4.0, rel=1e-13)


def test_on_gait_shaped_frames_the_pelvis_actuators_are_fixed_at_every_feasible_point():
    r = gait_frames(10, 28, 20, seed=1, pelvis=3)
    fixed, value, _ = fixed_by_equations(r.A, r.b)
    expected = np.zeros(28, dtype=bool)
    expected[18:21] = True  # the three pelvis actuators: the pelvis rows have no muscle
    assert (fixed == expected).all()
    # every feasible point has these values: the generator's own feasible stresses too
    truth = r.sigma_feasible_Ncm2[:, 18:21]
    assert np.abs(value[:, 18:21] - truth).max() <= 1e-9 * np.abs(truth).max()


def test_a_problem_without_such_variables_fixes_none():
    r = random_frames(5, 30, 10, seed=2)
    assert not fixed_by_equations(r.A, r.b)[0].any()


def _leverage_fixed(A, gap=1e-10):
    """Independently of the kernel: variable j is fixed where its leverage, the squared norm of row j of an
    orthonormal basis of range(A^T) (columns normalised; numpy's SVD), is within ``gap`` of 1."""
    out = []
    for a in A:
        an = a / np.linalg.norm(a, axis=0)
        v = np.linalg.svd(an, full_matrices=False)[2]  # (n, m): rows span range(A^T)
        out.append(1.0 - np.sum(v * v, axis=0) <= gap)
    return np.array(out)


@pytest.mark.parametrize("n, m, pelvis", [(10, 28, 3), (23, 100, 6)])
def test_the_cholesky_path_fixes_what_the_qr_fixes_and_as_near_the_true_values(n, m, pelvis):
    """Leverages from the Cholesky factor (where their error bound allows) against every frame by the QR: the
    same variables fixed, ``A^T v_j = e_j`` to 1e-13, and the values those every feasible point has (the
    generator's own stresses) to 1e-11 of the largest, as the QR's are."""
    r = gait_frames(n, m, 30, seed=5, pelvis=pelvis)
    fixed, value, v = fixed_by_equations(r.A, r.b)
    fixed_qr, value_qr, _ = fixed_by_equations(r.A, r.b, use_cholesky=False)
    assert (fixed == fixed_qr).all() and fixed.sum(axis=1).min() == pelvis
    eye = np.eye(m)
    for f in range(r.A.shape[0]):
        for j in np.flatnonzero(fixed[f]):
            assert np.abs(r.A[f].T @ v[f, j] - eye[j]).max() <= 1e-13
    truth = r.sigma_feasible_Ncm2[fixed]
    for got in (value[fixed], value_qr[fixed]):
        assert np.abs(got - truth).max() <= 1e-11 * np.abs(truth).max()


def test_frames_that_fix_some_and_frames_that_fix_none_are_told_apart_frame_by_frame():
    """The Cholesky path decides a frame only where its error bound leaves every leverage clear of 1 - gap;
    frames that fix variables (a row held by one variable alone, rows mixed by a rotation as M^-1 G mixes
    them), frames that fix none and ill-conditioned frames (two rows nearly alike: the bound refuses them, the
    QR decides them and the 15 after them, then the Cholesky path is tried again), in both orders: the fixed
    variables frame by frame as an SVD's leverages say, their values those every feasible point has, and the
    same answers as the QR on every frame."""
    from solvers.kernels.presolve import CHOLESKY_RETRY_FRAMES, PATH_CHOLESKY, PATH_QR

    rng = np.random.default_rng(4)
    n, m = 8, 24
    frames, ill = [], []
    for f in range(40):
        a = rng.standard_normal((n, m))
        if f % 4 == 1:
            a[0, :] = 0.0
            a[0, 5] = 2.0  # row 0 held by variable 5 alone: x_5 = b_0 / 2
        elif f in (2, 30):
            a[1] = a[0] + 1e-6 * rng.standard_normal(m)  # A A^T's condition number ~1e12: the bound refuses
            ill.append(f)
        q = np.linalg.qr(rng.standard_normal((n, n)))[0]
        frames.append(q @ a)
    A = np.array(frames)
    sigma = rng.uniform(0.0, 5.0, size=(A.shape[0], m))
    b = np.einsum("fnm,fm->fn", A, sigma)
    for order in (slice(None), slice(None, None, -1)):
        fixed, value, v, path = fixed_by_equations(A[order], b[order], with_paths=True)
        expected = _leverage_fixed(A[order])
        assert (fixed == expected).all()
        assert expected[:, 5].sum() == 10 and expected.sum() == 10
        assert np.abs(value[fixed] - sigma[order][fixed]).max() <= 1e-12 * np.abs(sigma).max()
        qr = fixed_by_equations(A[order], b[order], use_cholesky=False)
        assert (qr[0] == fixed).all() and np.allclose(qr[1], value, rtol=1e-12, atol=0.0, equal_nan=True)
        refused = sorted(np.arange(40)[order].tolist().index(f) for f in ill)
        for f in refused:  # the refused frame and the next CHOLESKY_RETRY_FRAMES by the QR, then tried again
            assert (path[f:f + CHOLESKY_RETRY_FRAMES + 1] == PATH_QR).all()
        assert path[0] == PATH_CHOLESKY and path[refused[0] + CHOLESKY_RETRY_FRAMES + 1] == PATH_CHOLESKY


def test_the_kkt_test_is_not_passed_by_a_point_that_is_not_the_optimum():
    """Before the presolve the KKT scale was the fixed actuators' gradients: the p = 2 optimum passed
    the p = 10 test on gait10dof18musc.  Now it fails it, and the p = 10 answer passes."""
    A, b, lb, ub = pelvis_frames(10, seed=5)
    x2, _, _, ok2 = solve_dual(A, b, ub, p=2.0, lb=lb)
    x10, _, _, ok10 = solve_dual(A, b, ub, p=10.0, lb=lb)
    assert ok2.all() and ok10.all()
    assert (kkt_residual(A, x2, lb, ub, grad(x2, 10.0)) > 1e-4).all()
    assert (kkt_residual(A, x10, lb, ub, grad(x10, 10.0)) <= 1e-9).all()


@pytest.mark.parametrize("p", [3.0, 6.0, 10.0])
def test_exact_on_gait_shaped_frames_against_an_extended_precision_newton(p):
    frames = pelvis_frames(4, seed=7)
    x, _, _, conv = solve_dual(frames[0], frames[1], frames[3], p=p, lb=frames[2])
    assert conv.all()
    for f in range(len(x)):
        exact, optimal = kkt_point_at_50_digits(*(v[f] for v in frames), x[f], p)
        assert optimal
        assert np.abs(x[f] - exact).max() <= 1e-6 * np.abs(exact[:18]).max()


def test_exact_on_the_salute_at_p_6_where_ipopt_is_not():
    """salute_loaded at p = 6: frames where IPOPT's answer is 2.7e-3 of the largest stress from the
    50-digit KKT point of its own active set, which is not the optimum there (a bound multiplier of the
    wrong sign); ours is the optimum to 1e-7.  A muscle held at 0 by a multiplier 1e-11 of the largest
    gradient is freed by where its own stationary point lies (solvers/kernels/primal_newton.py)."""
    from problems.registry import get_problem

    fs = get_problem("salute_loaded").frames()
    pick = [64, 195, 536]
    A, b, lb, ub = fs.A[pick], fs.b[pick], fs.lb[pick], fs.ub[pick]
    x, _, _, conv = solve_dual(A, b, ub, p=6.0, lb=lb)
    assert conv.all()
    for f in range(len(pick)):
        exact, optimal = kkt_point_at_50_digits(A[f], b[f], lb[f], ub[f], x[f], 6.0)
        assert optimal
        assert np.abs(x[f] - exact).max() <= 1e-7 * np.abs(exact).max()


def test_casadi_agrees_on_gait_shaped_frames_at_large_p():
    pytest.importorskip("casadi", reason="casadi is not installed")
    from solvers.kernels.nlp import NLPSolver

    A, b, lb, ub = pelvis_frames(8, seed=9)
    for p in (6.0, 10.0):
        ours, _, _, conv = solve_dual(A, b, ub, p=p, lb=lb)
        ref = NLPSolver(p=p, backend="casadi")
        ref.setup(10, 28)
        theirs = ref.solve_frames(A, b, lb, ub)
        solved = np.array([s.value == "solved" for s in theirs.status])
        assert conv.all() and solved.all()
        muscles = np.abs(ours[:, :18]).max()
        assert np.abs(ours - theirs.sigma_Ncm2)[:, :18].max() <= 1e-4 * muscles
        cost = (np.abs(ours) ** p).sum(axis=1)
        assert np.abs((np.abs(theirs.sigma_Ncm2) ** p).sum(axis=1) / cost - 1).max() <= 1e-6


@pytest.mark.parametrize("p", [1.5, 2.0, 3.0, 6.0])
def test_weights_are_exact_analytically_and_agree_with_the_interior_point(p):
    # x1 + x2 = 1, min w1 x1^p + w2 x2^p: w1 x1^(p-1) = w2 x2^(p-1), x1 = 1 / (1 + (w1/w2)^(1/(p-1)))
    A, b = np.array([[[1.0, 1.0]]]), np.array([[1.0]])
    w = np.array([4.0, 1.0])
    x, _, _, conv = solve_dual(A, b, np.full((1, 2), np.inf), p=p, lb=np.zeros((1, 2)), weights=w)
    x1 = 1.0 / (1.0 + 4.0 ** (1.0 / (p - 1.0)))
    assert conv[0]
    np.testing.assert_allclose(x[0], [x1, 1.0 - x1], rtol=1e-12)
    # gait-shaped frames, the activation criterion's weights 1/ub^p on the muscles, 1 on the actuators
    from solvers.kernels.ipm import solve_ipm

    A, b, lb, ub = pelvis_frames(6, seed=11, residual=1.0)
    weights = np.where(np.isfinite(ub), 1.0 / np.where(np.isfinite(ub), ub, 1.0) ** p, 1.0)
    ours, _, _, conv = solve_dual(A, b, ub, p=p, lb=lb, weights=weights)
    assert conv.all()
    if p <= 3:  # where the interior point converges on these weights (1/ub^6 ~ 1e-9 beside 1: it does not)
        ref, ok, _ = solve_ipm(A, b, lb, ub, p, weights=weights)
        both = conv & ok
        assert both.sum() >= 4
        assert np.abs(ours - ref)[both][:, :18].max() <= 1e-6 * np.abs(ours[:, :18]).max()
    g = weights * p * np.sign(ours) * np.abs(ours) ** (p - 1)
    assert (kkt_residual(A, ours, lb, ub, g) <= 1e-9).all()


def test_setup_compiles_the_presolve_for_the_types_a_solve_uses():
    """Compilation is setup (time_setup_s), never the solve: after NLPSolver.setup a solve of
    gait-shaped frames adds no signature to the presolve's kernels."""
    from solvers.kernels import presolve
    from solvers.kernels.nlp import NLPSolver

    solver = NLPSolver(p=3.0, backend="dual_newton")
    solver.setup(10, 28)
    before = {k: list(getattr(presolve, k).signatures) for k in ("_fixed", "_reduce")}
    assert all(before.values())
    A, b, lb, ub = pelvis_frames(3, seed=2)
    solver.solve_frames(A, b, lb, ub)
    assert {k: list(getattr(presolve, k).signatures) for k in ("_fixed", "_reduce")} == before


def test_salute_at_p_10_every_frame_is_claimed_and_a_kkt_point():
    """Frames 413-415 of the salute at p = 10 were never claimed: small free stresses whose Hessian is
    ~1e-16 of the largest, so that the Newton steps rounding alone makes (1e-4-1e-3 of the largest
    stress) kept them from the step test.  The claim now discounts that step (solvers/kernels/primal_newton.py)."""
    from problems.registry import get_problem
    from solvers.base import kkt_residual

    fs = get_problem("salute").frames()
    x, _, _, conv = solve_dual(fs.A, fs.b, fs.ub, p=10.0, lb=fs.lb)
    assert conv.all()
    kkt = kkt_residual(fs.A, x, fs.lb, fs.ub, grad(x, 10.0))
    assert kkt.max() <= 1e-9
    assert np.abs(np.einsum("fij,fj->fi", fs.A, x) - fs.b).max() <= 1e-9 * max(1.0, np.abs(fs.b).max())


def fixed_bits(v, bits: int = 32):
    """``v`` rounded to ``bits`` significant bits: a frame built by BLAS differs between CPUs in its last
    bits (and with it, at p = 10, the optimum itself); rounded, it is the same input on every machine
    (unless an entry lies within a few ulps of a rounding midpoint: ~4e-6 per entry)."""
    mantissa, exponent = np.frexp(v)
    return np.ldexp(np.round(mantissa * 2.0**bits) / 2.0**bits, exponent)


def _moved_by_one_ulp(name, f, p, seed=1):
    """(frame f of the problem with its bits fixed, our answer warm-started over the 20 frames before it,
    its 50-digit optimum, that optimum once every entry of A moved by one unit in the last place)."""
    from problems.registry import get_problem

    fs = get_problem(name).frames()
    window = slice(max(f - 20, 0), f + 1)
    A, b = fixed_bits(fs.A[window]), fixed_bits(fs.b[window])
    x = solve_dual(A, b, fs.ub[window], p=p, lb=fs.lb[window])[0][-1]
    A, b, lb, ub = A[-1], b[-1], fs.lb[f], fs.ub[f]
    exact = optimum_at_50_digits(A, b, lb, ub, x, p)
    eps = np.finfo(float).eps
    Ap = A * (1.0 + eps * np.random.default_rng(seed).choice([-1.0, 1.0], A.shape))
    return x, exact, optimum_at_50_digits(Ap, b, lb, ub, exact, p)


def test_at_p_10_the_optimum_itself_moves_when_a_moves_one_ulp():
    """On the salute at p = 10 (frame 422, its bits fixed so that every machine solves the same problem) a
    one-ulp change of every entry of A moves the exact (50-digit) optimum by more than 1e-4 of the largest
    stress: a stress near 0 is (a_j^T lam / p)^(1/9), so that a relative change of 1e-16 in a multiplier near
    0 there is magnified to ~2e-2 of it.  Which frames are so depends on the last bits of A (with the bits a
    BLAS gives, frames 240-250 move by 1e-2 and 422 by 2e-6): no answer computed from a rounded A can be
    held to 1e-4 on every frame at p = 10.  At p = 6 on a frame of the salute_loaded the same change moves
    the optimum by less than 1e-10, and ours is that optimum to 1e-11."""
    x, exact, moved = _moved_by_one_ulp("salute", 422, 10.0)
    assert np.abs(moved - exact).max() > 1e-4 * np.abs(exact).max()
    x, exact, moved = _moved_by_one_ulp("salute_loaded", 300, 6.0)
    top = np.abs(exact).max()
    assert np.abs(moved - exact).max() < 1e-10 * top
    assert np.abs(x - exact).max() <= 1e-11 * top


@pytest.mark.parametrize("f", [240, 364, 422])
def test_at_p_10_ours_is_the_50_digit_optimum_as_far_as_a_one_ulp_change_of_a_allows(f):
    """Salute frames (bits fixed): ours is within 1e-4 of the largest stress of the 50-digit optimum, or 10
    times as far as a one-ulp change of A moves that optimum where it moves further (frame 422).  The
    primal Newton had held at 0 a stress of ~3 % of the largest on such frames (a KKT point to 1e-13 all
    the same): its multiplier, ~2e-14 of the largest gradient, was below a fixed 1e-13 release threshold;
    it is freed now where it exceeds the rounding error bound of g_j - a_j^T nu."""
    x, exact, moved = _moved_by_one_ulp("salute", f, 10.0)
    top = np.abs(exact).max()
    shift = np.abs(moved - exact).max() / top
    assert np.abs(x - exact).max() <= max(1e-4, 10 * shift) * top

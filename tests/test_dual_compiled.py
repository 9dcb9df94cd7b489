"""The compiled dual Newton kernel against the numpy iteration, DAQP, and the KKT conditions."""

import numpy as np
import pytest

from bench.harness.cases import make_solver
from problems.registry import get_problem
from solvers.base import certify, kkt_residual
from solvers.kernels.dual_newton import dual_newton
from solvers.kernels.dual_newton_compiled import dual_newton_compiled


@pytest.fixture(scope="module")
def load_step():
    return get_problem("salute_load_step").frames()


@pytest.fixture(scope="module")
def heavy():
    return get_problem("salute_heavy_reserves").frames()  # negative lb (actuators)


@pytest.mark.parametrize("p", [2.0, 3.0, 1.5, 4.0])
def test_compiled_equals_numpy_iteration(load_step, p):
    f = load_step
    lb = np.where(np.arange(f.ub.shape[1]) % 3 == 0, 0.2, 0.0) * np.ones_like(f.ub)  # general lb
    ref = dual_newton(f.A, f.b, f.ub, p=p, lb=lb)
    got = dual_newton_compiled(f.A, f.b, f.ub, p=p, lb=lb, warm=False)  # the numpy path's start
    warm = dual_newton_compiled(f.A, f.b, f.ub, p=p, lb=lb)  # each frame from the previous one
    agree = got[3] & warm[3]
    assert agree.mean() > 0.5
    assert np.abs(warm[0][agree] - got[0][agree]).max() <= 1e-9 * np.abs(got[0]).max()
    if p < 4:
        np.testing.assert_array_equal(got[3], ref[3])  # same frames converge
    else:  # p = 4 stalls on some frames with this lb (README: large p); rounding decides a few
        assert (got[3] != ref[3]).mean() <= 0.05
    both = got[3] & ref[3]
    assert both.mean() > 0.5
    scale = np.abs(ref[0]).max()
    assert np.abs(got[0][both] - ref[0][both]).max() <= 1e-9 * scale


def test_p2_is_exact_kkt_and_certificate(load_step, heavy):
    for f in (load_step, heavy):
        sigma, lam, _, conv = dual_newton_compiled(f.A, f.b, f.ub, p=2.0, lb=f.lb)
        assert conv.all()
        _, _, ok = certify(f.A, f.b, f.lb, f.ub, sigma)
        assert ok.all()
        kkt = kkt_residual(f.A, sigma, f.lb, f.ub, 2 * sigma)
        assert kkt.max() <= 1e-9


def test_agrees_with_daqp_called_directly():
    """Random feasible frames shaped like ours (n = 7, m = 40, mixed-sign moment arms):
    the compiled kernel and the DAQP C library give the same minimiser."""
    import daqp

    rng = np.random.default_rng(3)
    frames, n, m = 40, 7, 40
    A = rng.normal(size=(frames, n, m)) * (rng.random((frames, n, m)) < 0.4)
    A += 0.05 * rng.normal(size=(frames, n, m))
    ub = rng.uniform(5, 30, size=(frames, m))
    x_feasible = rng.uniform(0, 1, size=(frames, m)) * ub * 0.5
    b = np.einsum("fnm,fm->fn", A, x_feasible)
    lb = np.zeros_like(ub)
    sigma, _, _, conv = dual_newton_compiled(A, b, ub, p=2.0, lb=lb)
    assert conv.all()
    for k in range(frames):
        H = np.eye(m)
        f = np.zeros(m)
        upper = np.concatenate([ub[k], b[k]])
        lower = np.concatenate([lb[k], b[k]])
        sense = np.concatenate([np.zeros(m), np.full(n, 5)]).astype(np.intc)  # 5: equality
        x, _, flag, _ = daqp.solve(H, f, A[k], upper, lower, sense)
        assert flag == 1
        assert np.abs(x - sigma[k]).max() <= 1e-7 * max(1.0, np.abs(x).max())


def test_parallel_chunks_give_the_serial_answer(load_step):
    f = load_step
    A, b, ub, lb = (np.concatenate([x] * 40) for x in (f.A, f.b, f.ub, f.lb))  # 24,040 frames
    one = dual_newton_compiled(A, b, ub, p=2.0, lb=lb, threads=1)
    two = dual_newton_compiled(A, b, ub, p=2.0, lb=lb, threads=2)
    for x, y in zip(one, two):
        np.testing.assert_array_equal(x, y)


def test_backends_compiled_and_numpy_agree_through_the_solvers(load_step):
    f = load_step
    for name in ("qp_bounded", "nlp_p3"):
        a = make_solver(name, "dual_newton").solve_frames(f.A, f.b, f.lb, f.ub)
        b = make_solver(name, "dual_newton_numpy").solve_frames(f.A, f.b, f.lb, f.ub)
        assert [s.value for s in a.status] == [s.value for s in b.status]
        assert np.abs(a.sigma_Ncm2 - b.sigma_Ncm2).max() <= 1e-8


def test_pinv_parallel_chunks_give_the_serial_answer(load_step):
    from solvers.kernels.pinv import PinvSettings
    from solvers.kernels.pinv_compiled import pinv_frames

    f = load_step
    A, b, ub = (np.ascontiguousarray(np.concatenate([x] * 40)) for x in (f.A, f.b, f.ub))
    s = PinvSettings()
    args = (s.xi_Ncm2, s.Z, s.saturation, s.saturation_tol_Ncm2, s.max_iterations)
    one = pinv_frames(A, b, ub, *args, threads=1)
    two = pinv_frames(A, b, ub, *args, threads=2)
    for x, y in zip(one, two):
        np.testing.assert_array_equal(x, y)


def test_frames_with_reserves_far_smaller_in_a_converge_and_agree_with_quadprog():
    """Frames like a gait model's with its reserves (n = 10; 18 bounded muscles with columns of
    norm ~10-700 and lb > 0; 10 unbounded actuator columns 1e4 times smaller in A, so that the
    dual's Newton system is conditioned like 1e10): rounding stops the Newton iteration short of
    its target, and the p = 2 active-set polish (minimum-norm solves by SVD, the KKT signs checked)
    finishes.  Every frame either path claims is quadprog's optimum (an active-set method on the
    primal, independent) to 1e-9 of its cost and meets the equations to 1e-12 relative; the
    compiled path claims all 12 here."""
    import qpsolvers

    from solvers.kernels.dual_newton import solve_dual

    rng = np.random.default_rng(7)
    frames, n, muscles, acts = 12, 10, 18, 10
    A = np.concatenate([rng.normal(size=(frames, n, muscles)) * rng.uniform(10, 700, size=(1, 1, muscles)),
                        rng.normal(size=(frames, n, acts)) * 1e-2], axis=2)
    ub = np.concatenate([rng.uniform(5, 30, size=(frames, muscles)), np.full((frames, acts), np.inf)], axis=1)
    lb = np.concatenate([np.full((frames, muscles), 0.3), np.full((frames, acts), -np.inf)], axis=1)
    x = np.concatenate([rng.uniform(0.3, 30, size=(frames, muscles)), rng.normal(size=(frames, acts)) * 2e3], axis=1)
    b = np.einsum("fnm,fm->fn", A, x)
    m = muscles + acts
    refs = [qpsolvers.solve_qp(np.eye(m), np.zeros(m), A=A[k], b=b[k], lb=np.maximum(lb[k], -1e12),
                               ub=np.minimum(ub[k], 1e12), solver="quadprog") for k in range(frames)]
    for compiled in (True, False):
        sigma, _, _, conv = solve_dual(A, b, ub, 2.0, lb=lb, compiled=compiled)
        if compiled:
            assert conv.all()
        assert conv.sum() >= frames - 2
        res = np.abs(np.einsum("fnm,fm->fn", A, sigma) - b).max(axis=1) / np.maximum(1, np.abs(b).max(axis=1))
        assert res[conv].max() <= 1e-12
        for k in np.flatnonzero(conv):
            assert abs(np.sum(sigma[k] ** 2) - np.sum(refs[k] ** 2)) <= 1e-9 * np.sum(refs[k] ** 2)


@pytest.mark.parametrize("n, m", [(10, 28), (23, 100)])
def test_p2_exact_finish_on_gait_shaped_frames(n, m):
    """Gait-shaped frames (unbounded actuators 1e-4-1e-1 of a muscle's column, lb = 1 % of ub): the
    compiled kernel, with its QR finish on the active set, claims every frame by its own test; each
    claim meets the KKT conditions to 1e-9 and the equations to 1e-12 relative, equals the cold
    start's answer (the optimum is unique) and DAQP's, called directly, to DAQP's accuracy."""
    import daqp

    from problems.random_frames import gait_frames

    r = gait_frames(n, m, 60, seed=11)
    warm = dual_newton_compiled(r.A, r.b, r.ub, p=2.0, lb=r.lb)
    cold = dual_newton_compiled(r.A, r.b, r.ub, p=2.0, lb=r.lb, warm=False)
    assert warm[3].all() and cold[3].all()
    sigma = warm[0]
    scale = np.abs(sigma).max()
    assert np.abs(sigma - cold[0]).max() <= 1e-9 * scale
    res = np.abs(np.einsum("fnm,fm->fn", r.A, sigma) - r.b).max(axis=1) / np.maximum(1, np.abs(r.b).max(axis=1))
    assert res.max() <= 1e-12
    assert kkt_residual(r.A, sigma, r.lb, r.ub, 2 * sigma).max() <= 1e-9
    assert np.all(sigma >= r.lb) and np.all(sigma <= r.ub)
    sense = np.concatenate([np.zeros(m), np.full(n, 5)]).astype(np.intc)  # 5: equality
    for k in range(0, 60, 7):
        x, _, flag, _ = daqp.solve(np.eye(m), np.zeros(m), r.A[k], np.concatenate([np.minimum(r.ub[k], 1e30), r.b[k]]),
                                   np.concatenate([np.maximum(r.lb[k], -1e30), r.b[k]]), sense)
        assert flag == 1
        assert np.abs(x - sigma[k]).max() <= 1e-6 * max(1.0, np.abs(x).max())


def test_every_kernel_function_is_compiled_for_one_signature_only():
    """The precompile reaches the kernels every way the cases do; numba compiles a function once per
    call site's argument types, and a constant passed from another kernel (``True``, ``100``) is a
    literal type of its own: each was a whole extra compile of the frame kernel (88 s on a fresh
    machine against 55 s with variables passed).  Each compiled function has one signature, none literal."""
    import numba

    import solvers.kernels.dual_newton_compiled as dual
    import solvers.kernels.primal_newton as primal
    from solvers.kernels.precompile import DUAL_NEWTON

    DUAL_NEWTON.compile()
    primal.primal_newton(*[x[:3] for x in _warm_frames()], p=3.0)
    for module in (dual, primal):
        for name in dir(module):
            fn = getattr(module, name)
            if isinstance(fn, numba.core.registry.CPUDispatcher) and fn.__module__ == module.__name__:
                sigs = [str(s) for s in fn.signatures]
                assert len(sigs) <= 1, f"{module.__name__}.{name} compiled {len(sigs)} times: {sigs}"
                assert not any("Literal" in s for s in sigs), f"{module.__name__}.{name}: {sigs}"


def _warm_frames():
    from solvers.kernels.dual_newton import warm_frames

    return warm_frames(5, 30)

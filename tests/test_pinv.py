"""The note's pseudoinverse method: closed-form cases, elimination, saturation, Z sweep."""

import numpy as np
import pytest

from solvers.base import Status
from solvers.kernels.pinv import PinvSolver


def solve(A, b, ub=None, **kw):
    A = np.atleast_2d(np.asarray(A, dtype=float))
    ub = np.full(A.shape[1], np.inf) if ub is None else np.asarray(ub, dtype=float)
    return PinvSolver(**kw).solve_frame(A, np.atleast_1d(np.asarray(b, dtype=float)),
                                        np.zeros(A.shape[1]), ub)


def test_minimum_norm_solution_one_dof_two_muscles():
    sol = solve([[2.0, 1.0]], [5.0])
    assert sol.status is Status.SOLVED
    assert np.allclose(sol.sigma_Ncm2, [2.0, 1.0])  # A^T b / (A A^T) = [2, 1] * 5 / 5
    assert sol.info["eliminated"] == []


def test_negative_muscle_is_eliminated_and_answer_approaches_removal():
    sol = solve([[1.0, -1.0, 2.0]], [1.0])
    assert sol.info["eliminated"] == [1]
    assert np.allclose(sol.sigma_Ncm2, [0.2, 0.0, 0.4], atol=1e-6)  # [1, 2] / 5 without it
    assert sol.sigma_Ncm2[1] >= -0.01


def test_elimination_order_is_most_negative_first():
    sol = solve([[1.0, -1.0, -2.0, 3.0]], [1.0])
    assert sol.info["eliminated"] == [2, 1]
    assert sol.iterations == 3


def test_saturation_fixes_muscle_at_its_bound():
    sol = solve([[1.0, 1.0]], [3.0], ub=[1.0, 10.0])
    assert sol.info["saturated"] == [0]
    assert np.allclose(sol.sigma_Ncm2, [1.0, 2.0])
    off = solve([[1.0, 1.0]], [3.0], ub=[1.0, 10.0], saturation=False)
    assert np.allclose(off.sigma_Ncm2, [1.5, 1.5])


def test_z_to_infinity_approaches_hard_removal(salute_frames):
    fs = salute_frames
    sl = slice(0, 601, 20)
    hard = PinvSolver(Z=np.inf).solve_frames(fs.A[sl], fs.b[sl], fs.lb[sl], fs.ub[sl])
    prev = None
    for z in (1e2, 1e3, 1e5, 1e7):
        soft = PinvSolver(Z=z).solve_frames(fs.A[sl], fs.b[sl], fs.lb[sl], fs.ub[sl])
        # Hard removal can make A A^T singular (why the note divides by Z instead):
        # compare on frames where it did not and the same muscles were eliminated.
        same = np.array([a["eliminated"] == b["eliminated"] and s is Status.SOLVED
                         for a, b, s in zip(soft.info, hard.info, hard.status)])
        assert same.sum() >= 5
        diff = np.abs(soft.sigma_Ncm2[same] - hard.sigma_Ncm2[same]).max()
        if prev is not None:
            assert diff <= prev * 1.01
        prev = diff
    assert prev < 1e-4


def test_solution_satisfies_equations_and_costs_no_less_than_qp(salute_frames):
    from solvers.kernels.qp import QPSolver

    fs = salute_frames
    sol = PinvSolver().solve_frames(fs.A, fs.b, fs.lb, fs.ub)
    qp = QPSolver(bounded=True).solve_frames(fs.A, fs.b, fs.lb, fs.ub)
    res = np.abs(np.einsum("fnm,fm->fn", fs.A, sol.sigma_Ncm2) - fs.b).max()
    assert res < 1e-9
    # Any solution of A s = b costs at least the unconstrained minimum norm x = A+ b.
    y = np.linalg.solve(fs.A @ fs.A.transpose(0, 2, 1), fs.b[:, :, None])[:, :, 0]
    x0 = np.einsum("fnm,fn->fm", fs.A, y)
    cost = np.sum(sol.sigma_Ncm2**2, axis=1)
    assert np.all(cost >= np.sum(x0**2, axis=1) * (1 - 1e-12))
    assert sol.sigma_Ncm2.min() >= -0.01
    # The exact nonnegative optimum is never beaten by more than the xi slack allows.
    assert np.sum(np.maximum(sol.sigma_Ncm2, 0) ** 2) >= 0.99 * np.sum(qp.sigma_Ncm2**2)


def test_batched_equals_per_frame(salute_frames):
    fs = salute_frames
    batch = PinvSolver().solve_frames(fs.A[:50], fs.b[:50], fs.lb[:50], fs.ub[:50])
    for k in (0, 17, 49):
        one = PinvSolver().solve_frame(fs.A[k], fs.b[k], fs.lb[k], fs.ub[k])
        assert np.allclose(one.sigma_Ncm2, batch.sigma_Ncm2[k], rtol=1e-12, atol=1e-12)
        assert one.info["eliminated"] == batch.info[k]["eliminated"]


def test_rank_deficient_and_nan_are_reported_not_solved():
    rank = solve([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]], [1.0, 2.0])
    assert rank.status is Status.RANK_DEFICIENT and "singular" in rank.message
    nan = solve([[1.0, np.nan]], [1.0])
    assert nan.status is Status.INVALID_INPUT and "NaN" in nan.message


def test_bad_z_rejected():
    with pytest.raises(ValueError, match="Z must be > 1"):
        PinvSolver(Z=0.5)


@pytest.mark.parametrize("z", [1000.0, np.inf])
def test_compiled_and_numpy_backends_agree(salute_frames, z):
    fs = salute_frames
    a = PinvSolver(backend="numpy", Z=z).solve_frames(fs.A, fs.b, fs.lb, fs.ub)
    b = PinvSolver(backend="numba", Z=z).solve_frames(fs.A, fs.b, fs.lb, fs.ub)
    assert a.status == b.status
    assert np.nanmax(np.abs(a.sigma_Ncm2 - b.sigma_Ncm2)) < 1e-8
    # TRIlat and TRImed are the same muscle, so their order may swap on an exact tie.
    assert all(sorted(x["eliminated"]) == sorted(y["eliminated"]) for x, y in zip(a.info, b.info))
    assert np.array_equal(a.iterations, b.iterations)


def test_unknown_backend_lists_valid():
    with pytest.raises(ValueError, match="valid: numba, numpy"):
        PinvSolver(backend="fortran")


def test_compiled_backend_honours_a_singular_final_solve(salute_frames):
    """With Z = 1e9 the final exact Gram matrix is singular on some frames: the compiled
    kernel reports them (as the numpy backend does) instead of returning garbage as solved."""
    from solvers.base import certify

    fs = salute_frames
    args = (fs.A, fs.b, fs.lb, fs.ub)
    compiled = PinvSolver(Z=1e9, backend="numba").solve_frames(*args)
    reference = PinvSolver(Z=1e9, backend="numpy").solve_frames(*args)
    claimed = np.array([s is Status.SOLVED for s in compiled.status])
    assert 0 < claimed.sum() < len(claimed)
    res, _, _ = certify(fs.A[claimed], fs.b[claimed], fs.lb[claimed], fs.ub[claimed],
                        compiled.sigma_Ncm2[claimed])
    assert res.max() <= 1e-6 * max(1.0, np.abs(fs.b).max())
    ref_claimed = np.array([s is Status.SOLVED for s in reference.status])
    assert (claimed == ref_claimed).mean() > 0.95


def test_pinv_skips_problems_with_lower_bounds(salute):
    """The harness's one rule: pinv requires lower bounds 0 (the note's method only removes negative stresses);
    the exact QP runs on the same problem."""
    from dataclasses import replace

    from bench.harness.cases import Case, skip_reason
    from problems.protocol import CAPABILITIES, ZERO_LOWER_BOUNDS
    from solvers.registry import get_method

    frames = salute.frames()
    bounded = replace(frames, lb=np.full_like(frames.lb, 0.3139))

    class WithBounds:
        name, model, motion, actuators, frame_only = salute.name, salute.model, salute.motion, (), False
        capabilities, description = salute.capabilities, "the salute with lb = 0.3139 N/cm^2"

        @property
        def has_lower_bounds(self):
            return bool((self.frames().lb != 0).any())

        def frames(self):
            return bounded

    def reason(problem, method, backend):
        return skip_reason(get_method(method), problem, Case(salute.name, method, backend, "open_loop"))

    assert CAPABILITIES[ZERO_LOWER_BOUNDS] in reason(WithBounds(), "pinv", "numba")
    assert reason(salute, "pinv", "numba") is None
    assert reason(WithBounds(), "qp_bounded", "dual_newton") is None


@pytest.mark.parametrize("z", [10.0, 1000.0, 1e6, np.inf])
@pytest.mark.parametrize("seed", [11, 12])
def test_the_compiled_updates_decide_as_a_fresh_factorisation_on_every_pass(z, seed):
    """Between factorisations the compiled kernel follows G = A_s A_s^T by Sherman-Morrison updates of its
    inverse, only while they provably keep the singularity test's verdict.  On random frames, some DOFs
    served by one muscle only (eliminating it leaves G nearly singular), Z from mild to hard removal: the same
    statuses, eliminations, iterations and stresses, bit for bit, as the kernel factoring G afresh on every pass
    (the algorithm before the updates), and the numpy backend's answer where both solve."""
    from solvers.kernels.pinv_compiled import pinv_frames

    rng = np.random.default_rng(seed)
    frames, n, m = 80, 3, 8
    A = rng.normal(0.0, 1.0, (frames, n, m))
    A[: frames // 2, 2, 1:] = 0.0  # DOF 2 of the first half: muscle 0 alone
    b = rng.normal(0.0, 3.0, (frames, n))
    lb, ub = np.zeros((frames, m)), np.full((frames, m), 4.0)
    s = PinvSolver(Z=z).settings
    args = (A, b, ub, s.xi_Ncm2, s.Z, s.saturation, s.saturation_tol_Ncm2, s.max_iterations)
    updated, fresh = pinv_frames(*args), pinv_frames(*args, min_ratio=np.inf)
    for x, y in zip(updated[:5], fresh[:5]):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(updated[5][:, :2], fresh[5][:, :2])
    status, counts = updated[1], updated[5]
    assert (status == 0).sum() > frames // 3 and (status != 0).any()  # solved frames and singular ones
    assert (counts[:, 1] > 0).any()  # saturation too
    if np.isfinite(z):  # the updates ran: fewer factorisations than passes (each pass one, factoring afresh)
        assert counts[:, 2].sum() < 0.8 * fresh[5][:, 2].sum()
        assert np.array_equal(fresh[5][:, 2], fresh[2] + 1)  # afresh: one a pass, and the final one
    ref = PinvSolver(backend="numpy", Z=z).solve_frames(A, b, lb, ub)
    both = (status == 0) & np.array([r is Status.SOLVED for r in ref.status])
    scale = np.maximum(1.0, np.abs(ref.sigma_Ncm2[both]).max(axis=1, keepdims=True))
    if z <= 1000.0:  # well enough conditioned for both backends' rounding to agree closely
        assert (np.abs(updated[0][both] - ref.sigma_Ncm2[both]) <= 1e-8 * scale).all()


def test_the_pinv_profile_counts_each_pass_once():
    """``bench perf --phases``' pinv profile, from the compiled kernel's own counts: every pass of a solved frame
    eliminates one muscle, saturates one or gives the answer (passes = eliminations + saturations + 1)."""
    from bench.studies.perf_phases import pinv_profile

    r = pinv_profile(repeats=1)
    assert r["solved"] == r["frames"] == 601
    assert r["passes"] == pytest.approx(r["eliminations"] + r["saturations"] + 1.0, rel=1e-12)
    assert r["factorisations"] >= 2.0  # the first pass's and the answer's, at least
    assert r["time_frame_s"] > 0 and r["daqp_frame_s"] > 0

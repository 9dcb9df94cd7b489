"""Exact static optimisation: backends agree, KKT holds, p-limits, infeasibility, bad input."""

import numpy as np
import pytest

from bench.harness.cases import make_solver
from solvers.base import Status, kkt_residual
from solvers.kernels.nlp import NLPSolver, solve_lp
from solvers.kernels.qp import QPSolver, UnknownBackendError, backend_names
from solvers.registry import UnknownSolverError

SUB = slice(0, 601, 25)


@pytest.fixture(scope="module")
def frames(salute_frames):
    fs = salute_frames
    return fs.A[SUB], fs.b[SUB], fs.lb[SUB], fs.ub[SUB]


@pytest.fixture(scope="module")
def reference(frames):
    return QPSolver(True, "daqp").solve_frames(*frames)


@pytest.mark.parametrize("backend", backend_names())
def test_every_backend_agrees_with_daqp(frames, reference, backend):
    sol = QPSolver(True, backend).solve_frames(*frames)
    assert all(s is Status.SOLVED for s in sol.status), sol.messages
    c = np.sum(sol.sigma_Ncm2**2, axis=1)
    c_ref = np.sum(reference.sigma_Ncm2**2, axis=1)
    assert np.max(np.abs(c - c_ref) / c_ref) < 1e-6


def test_dual_newton_exact_against_quadprog_and_kkt(frames):
    A, b, lb, ub = frames
    ours = QPSolver(True, "dual_newton").solve_frames(A, b, lb, ub)
    qp = QPSolver(True, "quadprog").solve_frames(A, b, lb, ub)
    assert np.abs(ours.sigma_Ncm2 - qp.sigma_Ncm2).max() < 1e-9
    assert kkt_residual(A, ours.sigma_Ncm2, lb, ub, 2 * ours.sigma_Ncm2).max() < 1e-9


def test_kkt_detects_a_wrong_answer(frames):
    A, b, lb, ub = frames
    sol = QPSolver(True).solve_frames(A, b, lb, ub).sigma_Ncm2.copy()
    worse = sol + 0.05 * (sol > 0)  # not optimal any more
    assert kkt_residual(A, worse, lb, ub, 2 * worse).max() > 1e-3


def test_p3_backends_agree_and_satisfy_kkt(frames):
    A, b, lb, ub = frames
    ref = NLPSolver(3, "dual_newton").solve_frames(A, b, lb, ub)
    assert kkt_residual(A, ref.sigma_Ncm2, lb, ub, 3 * ref.sigma_Ncm2**2).max() < 1e-6
    for backend in ("casadi", "cvxpy"):
        sol = NLPSolver(3, backend).solve_frames(A[:6], b[:6], lb[:6], ub[:6])
        c, c_ref = (np.sum(s**3, axis=1) for s in (sol.sigma_Ncm2, ref.sigma_Ncm2[:6]))
        assert np.max(np.abs(c - c_ref) / c_ref) < 1e-6


def test_p2_through_nonlinear_path_equals_qp(frames):
    A, b, lb, ub = frames
    qp = QPSolver(True).solve_frames(A, b, lb, ub)
    nlp = NLPSolver(2, "casadi").solve_frames(A[:5], b[:5], lb[:5], ub[:5])
    assert np.abs(nlp.sigma_Ncm2 - qp.sigma_Ncm2[:5]).max() < 1e-6


def test_large_p_approaches_min_max(frames):
    A, b, lb, ub = frames
    minmax = np.array([solve_lp(A[f], b[f], ub[f], np.inf).max() for f in range(4)])
    peaks = []
    for p in (4, 8, 16, 32):
        sol = NLPSolver(p, "casadi").solve_frames(A[:4], b[:4], lb[:4], ub[:4])
        assert all(s is Status.SOLVED for s in sol.status), (p, sol.messages)
        peaks.append(sol.sigma_Ncm2.max(axis=1))
    peaks = np.array(peaks)
    assert np.all(peaks >= minmax - 1e-6)  # nothing beats the min/max optimum's peak
    assert np.all(np.diff(peaks, axis=0) <= 1e-6)  # the peak falls as p grows
    assert np.all(peaks[-1] <= minmax * 1.03)  # p = 32 is within 3 % of min/max


def test_infeasible_frame_is_reported_with_its_shortfall(frames):
    A, b, lb, ub = frames
    sol = QPSolver(True).solve_frame(A[0], b[0] * 1e4, lb[0], ub[0])
    assert sol.status is Status.INFEASIBLE
    assert "smallest reachable" in sol.message


def test_unknown_backend_names_valid_choices():
    with pytest.raises(UnknownBackendError, match="valid: dual_newton"):
        QPSolver(True, "gurobi_free")
    with pytest.raises(UnknownSolverError, match="unknown solver 'qp_magic' .valid: pinv"):
        make_solver("qp_magic")


def test_bad_input_names_array_and_frame(frames):
    from problems.frames import FrameError

    A, b, lb, ub = (x.copy() for x in frames)
    b[3, 2] = np.nan
    with pytest.raises(FrameError, match="b is not finite at frame 3"):
        QPSolver(True).solve_frames(A, b, lb, ub)
    with pytest.raises(FrameError, match="shape"):
        QPSolver(True).solve_frames(A, b[:, :4], lb, ub)
    ub2 = ub.copy()
    ub2[1, 7] = -1.0
    with pytest.raises(FrameError, match="ub < lb at frame 1, muscle 7"):
        NLPSolver(3).solve_frames(A, frames[1], lb, ub2)


def test_reserves_carry_what_the_muscles_cannot(frames):
    A, b, lb, ub = frames
    heavy = b.copy()
    heavy[0] *= 1e3  # infeasible for the muscles alone
    plain = QPSolver(True).solve_frames(A[:2], heavy[:2], lb[:2], ub[:2])
    assert plain.status[0] is Status.INFEASIBLE and plain.status[1] is Status.SOLVED
    res = QPSolver(True, reserve_weight=1e4).solve_frames(A[:2], heavy[:2], lb[:2], ub[:2])
    assert all(s is Status.SOLVED for s in res.status)
    reserve = np.array(res.info[0]["reserve_rad_s2"])
    # muscles plus reserves produce the demanded accelerations exactly
    assert np.allclose(A[0] @ res.sigma_Ncm2[0] + reserve, heavy[0], atol=1e-6 * np.abs(heavy[0]).max())
    assert np.abs(reserve).max() > 1.0
    assert np.abs(res.info[1]["reserve_rad_s2"]).max() < 1e-2  # feasible frame: a costly reserve idles


def _lb_frames(frames):
    """The salute frames with OpenSim's min_control 0.01 (sigma >= 0.3139 N/cm^2) on every
    muscle, and a few muscles forced higher."""
    A, b, lb, ub = frames
    lb = np.full_like(ub, 0.01 * 31.39)
    lb[:, [3, 11]] = 2.0
    return A, b, lb, np.maximum(ub, lb + 1.0)


@pytest.mark.parametrize("backend", ["dual_newton", "osqp_warm", "cvxpy", "quadprog", "clarabel"])
def test_general_lower_bounds_every_backend_agrees_with_daqp(frames, backend):
    A, b, lb, ub = _lb_frames(frames)
    ref = QPSolver(True, "daqp").solve_frames(A, b, lb, ub)
    assert all(s is Status.SOLVED for s in ref.status), ref.messages
    sol = QPSolver(True, backend).solve_frames(A, b, lb, ub)
    assert all(s is Status.SOLVED for s in sol.status), sol.messages
    assert sol.sigma_Ncm2.min() >= lb.min() - 1e-6 and (sol.sigma_Ncm2[:, 3] >= 2.0 - 1e-6).all()
    c, c_ref = (np.sum(s**2, axis=1) for s in (sol.sigma_Ncm2, ref.sigma_Ncm2))
    assert np.max(np.abs(c - c_ref) / c_ref) < 1e-6
    # the lower bound binds: the answer differs from the lb = 0 optimum
    free = QPSolver(True, "dual_newton").solve_frames(A, b, np.zeros_like(lb), ub)
    assert np.abs(free.sigma_Ncm2 - sol.sigma_Ncm2).max() > 0.1


def test_general_lower_bounds_dual_newton_kkt_p2_and_p3(frames):
    A, b, lb, ub = _lb_frames(frames)
    qp = QPSolver(True, "dual_newton").solve_frames(A, b, lb, ub)
    assert kkt_residual(A, qp.sigma_Ncm2, lb, ub, 2 * qp.sigma_Ncm2).max() < 1e-9
    p3 = NLPSolver(3, "dual_newton").solve_frames(A, b, lb, ub)
    assert all(s is Status.SOLVED for s in p3.status), p3.messages
    assert kkt_residual(A, p3.sigma_Ncm2, lb, ub, 3 * p3.sigma_Ncm2**2).max() < 1e-6
    ipopt = NLPSolver(3, "casadi").solve_frames(A[:5], b[:5], lb[:5], ub[:5])
    c, c_ref = (np.sum(s**3, axis=1) for s in (ipopt.sigma_Ncm2, p3.sigma_Ncm2[:5]))
    assert np.max(np.abs(c - c_ref) / c_ref) < 1e-6


def test_negative_lower_bound_p2_analytic():
    """One DOF, two equal muscles, lb = -inf: min s1^2 + s2^2 s.t. s1 - s2 = 2 -> (1, -1)."""
    from solvers.kernels.dual_newton import dual_newton

    A = np.array([[[1.0, -1.0]]])
    sigma, _, _, conv = dual_newton(A, np.array([[2.0]]), np.full((1, 2), np.inf), p=2,
                                    lb=np.full((1, 2), -np.inf))
    assert conv[0] and np.allclose(sigma[0], [1.0, -1.0], atol=1e-12)


def test_backend_table_on_any_frames_says_what_each_backend_leaves():
    """``bench perf --problem-file P --backends``' table on gait-shaped frames: a row per backend
    (warm and cold), the options it ran with, and for a backend that leaves frames the first one's
    message; where a backend solves a frame its cost equals our dual Newton's to 1e-6."""
    from bench.studies.perf import backend_table
    from problems.random_frames import gait_frames
    from solvers.kernels.qp import backend_names

    r = gait_frames(10, 28, 4, seed=9)
    rows = backend_table(frames=(r.A, r.b, r.lb, r.ub))
    assert {row["backend"] for row in rows} == set(backend_names())
    for row in rows:
        assert row["frames"] == 4
        if row["solved"] < 4:
            assert row["note"].startswith("frame ")
        else:
            assert row["note"] == ""
        if row["solved"]:
            assert row["max_rel_cost_diff"] <= 1e-6, row
    ours = [row for row in rows if row["backend"] == "dual_newton"]
    assert ours[0]["solved"] == 4 and ours[0]["max_rel_cost_diff"] == 0.0

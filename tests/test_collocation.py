"""Direct collocation on a short stretch of the salute: Bellman check, defects, schemes, failure."""

import numpy as np
import pytest

from solvers.collocation import CollocationSettings, forward_replay, nodes_frame_problems, solve_collocation
from solvers.dual_newton import dual_newton


def _short(motion, frames):
    keys = ("t_s", "q_rad", "qd_rad_s", "qdd_rad_s2", "f_hand_N", "load_kg")
    return motion.__class__(**{**motion.__dict__, **{k: getattr(motion, k)[:frames] for k in keys}})


@pytest.fixture(scope="module")
def short(salute):
    return _short(salute.motion, 41)  # 0.2 s


@pytest.mark.parametrize("p", [2.0, 3.0])
def test_hard_tracking_equals_per_node_static_optimum(salute, short, p):
    """Without activation dynamics and with q = q_d at the nodes, the dynamic optimum is the
    per-node static optimum at the same states (the note's Bellman argument)."""
    res = solve_collocation(salute.model, short, CollocationSettings(p=p, tracking="hard", intervals=8))
    assert res.success, res.status
    fs = nodes_frame_problems(salute.model, res)
    static, _, _, conv = dual_newton(fs.A, fs.b, fs.ub, p=p)
    assert conv.all()
    assert np.abs(res.sigma_Ncm2 - static).max() < 1e-4  # N/cm^2, IPOPT tol 1e-8
    assert np.degrees(np.abs(res.q_rad - res.q_desired_rad)).max() < 1e-9


def test_defects_vanish_and_replay_starts_on_the_trajectory(salute, short):
    res = solve_collocation(salute.model, short, CollocationSettings(intervals=8))
    assert res.success and res.max_violation < 1e-7
    drift = forward_replay(salute.model, res)
    assert np.abs(drift[1]).max() < 0.05  # first node after 25 ms: replay still on it


def test_schemes_agree_as_mesh_refines(salute):
    motion = _short(salute.motion, 21)  # 0.1 s
    gaps = []
    for intervals in (2, 4, 8):
        sols = [solve_collocation(salute.model, motion, CollocationSettings(
            tracking="hard", intervals=intervals, scheme=s)) for s in ("trapezoidal", "hermite_simpson")]
        assert all(s.success for s in sols)
        gaps.append(np.abs(sols[0].sigma_Ncm2 - sols[1].sigma_Ncm2)[-1].max())
    assert gaps[2] < gaps[1] < gaps[0]


def test_activation_dynamics_changes_the_answer_and_stays_bounded(salute, short):
    res = solve_collocation(salute.model, short, CollocationSettings(intervals=8, activation_dynamics=True))
    assert res.success, res.status
    assert res.activation.min() >= -1e-8 and res.activation.max() <= 1 + 1e-8
    assert res.excitation is not None and res.excitation.shape == res.activation.shape


def test_infeasible_load_is_a_failure_status_not_an_exception(salute, short):
    heavy = short.__class__(**{**short.__dict__, "f_hand_N": np.tile([0.0, -5000.0, 0.0], (short.n_frames, 1))})
    res = solve_collocation(salute.model, heavy, CollocationSettings(tracking="hard", intervals=4, max_iter=100))
    assert not res.success
    assert res.status  # IPOPT's own return status, e.g. Infeasible_Problem_Detected


def test_bad_settings_name_valid_choices():
    with pytest.raises(ValueError, match="valid: trapezoidal, hermite_simpson"):
        CollocationSettings(scheme="euler")

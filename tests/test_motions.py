import numpy as np
import pytest

from problems.arm import motions
from problems.registry import get_problem
from solvers.kernels.feasibility import min_residual


def test_salute_kinematics_derivatives_are_consistent():
    t = np.random.default_rng(0).uniform(0.001, 2.999, 200)
    h = 1e-6
    q_p, qd_p, _ = motions.salute_kinematics(t + h)
    q_m, qd_m, _ = motions.salute_kinematics(t - h)
    _, qd, qdd = motions.salute_kinematics(t)
    assert np.allclose((q_p - q_m) / (2 * h), qd, atol=1e-6)
    assert np.allclose((qd_p - qd_m) / (2 * h), qdd, atol=1e-4)


@pytest.mark.parametrize("name", list(motions.MOTIONS))
def test_each_motion_is_its_own_derivative(name):
    """Each registered motion's sampled rates are the derivatives of its own samples (central
    differences on its grid: error about dt^2 q^(3)/6, and about dt * (jump of the jerk) / 4 where
    the salute's phases join), and it starts and ends at rest."""
    m = motions.MOTIONS[name]()
    t = m.t_s[:, None]
    for x, dx, rel in ((m.q_rad, m.qd_rad_s, 1e-3), (m.qd_rad_s, m.qdd_rad_s2, 2e-2)):
        fd = (x[2:] - x[:-2]) / (t[2:] - t[:-2])
        assert np.abs(fd - dx[1:-1]).max() <= rel * max(1.0, np.abs(dx).max())
    assert np.allclose(m.q_rad[[0, -1]], motions.REST_POSE_RAD) and np.allclose(m.qd_rad_s[[0, -1]], 0.0)


def test_salute_pose_puts_fingertips_at_the_brow():
    model = get_problem("salute").model
    hand = model.data.hand_point.location_m
    tip_local = hand * (1 + motions.FINGERTIP_BEYOND_HAND_COM_M / np.linalg.norm(hand))
    import casadi as ca

    pose = model._poses["radius"]
    tip = ca.Function("tip", [model._q], [pose.origin_m + pose.rotation @ ca.DM(tip_local)])
    at_salute = np.asarray(tip(motions.SALUTE_POSE_RAD)).ravel()
    at_rest = np.asarray(tip(motions.REST_POSE_RAD)).ravel()
    assert np.linalg.norm(at_salute - motions.BROW_TARGET_M) < 0.08
    assert at_rest[1] < -0.5  # at rest the hand hangs well below the shoulder


@pytest.mark.parametrize("name", list(motions.MOTIONS))
def test_every_frame_is_feasible(name):
    from problems.frames import motion_frames

    p = get_problem(name)
    fs = motion_frames(p.model, p.motion)
    worst = max(min_residual(fs.A[k], fs.b[k], fs.lb[k], fs.ub[k]) for k in range(0, 601, 5))
    assert worst < 1e-7


def test_load_step_is_sudden():
    m = motions.salute_load_step()
    jump = np.flatnonzero(np.diff(m.load_kg))
    assert jump.size == 1 and m.load_kg[-1] == 3.0

"""Forward-dynamic tracking: error bounds with correction, interval vs instantaneous."""

import numpy as np

from problems.frames import build_frames
from solvers.kernels.pinv import PinvSolver
from solvers.kernels.qp import QPSolver
from solvers.trajectory.tracking import TrackingSettings, _interval_terms, track


def test_tracking_with_correction_stays_within_one_degree(salute):
    res = track(salute.model, salute.motion, PinvSolver(), TrackingSettings(correction=True))
    assert res.frames_done == salute.motion.n_frames
    rms = np.sqrt(np.mean(res.error_deg(salute.motion) ** 2, axis=0))
    assert rms.max() < 1.0  # the stated bound: 1 deg RMS per DOF (the note: 0.25 deg)
    # replaying the stresses is what produced the trajectory: residual of the frames faced
    res_inf = np.abs(np.einsum("fnm,fm->fn", res.A, res.sigma_Ncm2) - res.b).max()
    assert res_inf < 1e-8


def test_correction_matters(salute):
    short = salute.motion.__class__(**{**salute.motion.__dict__, **{
        k: getattr(salute.motion, k)[:201] for k in
        ("t_s", "q_rad", "qd_rad_s", "qdd_rad_s2", "f_hand_N", "load_kg")}})
    on = track(salute.model, short, QPSolver(True), TrackingSettings(correction=True))
    off = track(salute.model, short, QPSolver(True), TrackingSettings(correction=False))
    err_on = np.abs(on.error_deg(short)).max()
    err_off = np.abs(off.error_deg(short)).max()
    assert err_on < 1.5 and err_off > 3 * err_on


def test_interval_accelerations_approach_instantaneous(salute):
    model, m = salute.model, salute.motion
    k = 150
    x = np.r_[m.q_rad[k], m.qd_rad_s[k]]
    fs = build_frames(model, [0], x[None, :5], x[None, 5:], np.zeros((1, 5)), m.f_hand_N[k:k + 1])
    errs = []
    for h in (5e-3, 5e-4, 5e-5):
        a, ge = _interval_terms(model, x, m.f_hand_N[k], h, 1)
        errs.append(np.abs(a - fs.A[0]).max() / np.abs(fs.A[0]).max())
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 1e-3


def test_interval_mode_tracks(salute):
    short = salute.motion.__class__(**{**salute.motion.__dict__, **{
        k: getattr(salute.motion, k)[:41] for k in
        ("t_s", "q_rad", "qd_rad_s", "qdd_rad_s2", "f_hand_N", "load_kg")}})
    res = track(salute.model, short, PinvSolver(), TrackingSettings(accelerations="interval"))
    assert res.frames_done == 41
    assert np.abs(res.error_deg(short)).max() < 0.5


def test_interval_first_stage_shortcut_is_exact(salute):
    """The interval terms' first RK4 stage taken from the instantaneous A equals evaluating it."""
    model, m = salute.model, salute.motion
    k = 222
    x = np.r_[m.q_rad[k], m.qd_rad_s[k]]
    fs = build_frames(model, [0], x[None, :5], x[None, 5:], np.zeros((1, 5)), m.f_hand_N[k:k + 1])
    full = _interval_terms(model, x, m.f_hand_N[k], 0.005, 1)
    fast = _interval_terms(model, x, m.f_hand_N[k], 0.005, 1, fs.A[0], fs.qdd_ge_rad_s2[0])
    assert np.abs(full[0] - fast[0]).max() <= 1e-12 * np.abs(full[0]).max()
    assert np.allclose(full[1], fast[1], rtol=1e-12, atol=1e-9)

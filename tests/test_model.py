"""The arm model's equations: symmetry, energy, moment arms, anatomical signs."""

import numpy as np
import pytest

from problems.arm.equations import evaluate_batched
from problems.arm.motions import MotionError, salute
from problems.frames import FrameError, build_frames
from problems.registry import UnknownProblemError, get_problem
from solvers.trajectory.tracking import simulate


def test_mass_matrix_symmetric_positive_definite_along_motion(salute_frames):
    m = salute_frames.M_kgm2
    assert np.allclose(m, m.transpose(0, 2, 1), atol=1e-14)
    assert np.linalg.eigvalsh(m)[:, 0].min() > 0


def test_energy_conserved_without_muscles(salute):
    model = salute.model
    x0 = np.r_[salute.motion.q_rad[300], 0.3, -0.2, 0.4, 0.5, -1.0]
    t = np.linspace(0, 1.0, 2001)
    states = simulate(model, x0, np.zeros((t.size, 30)), np.zeros((t.size, 3)), t, substeps=2)
    kin, pot = evaluate_batched(model.energy, states[:, :5], states[:, 5:])
    total = (kin + pot).ravel()
    scale = np.abs(kin).max() + np.abs(pot - pot.mean()).max()
    assert np.abs(total - total[0]).max() / scale < 1e-6


def test_gravity_is_gradient_of_potential(salute):
    model = salute.model
    q = salute.motion.q_rad[150]
    _, g, _ = (np.asarray(v).ravel() for v in model.generalized_forces(q, np.zeros(5), np.zeros(3)))
    h = 1e-6
    for j in range(5):
        dq = np.zeros(5)
        dq[j] = h
        up = float(model.energy(q + dq, np.zeros(5))[1])
        dn = float(model.energy(q - dq, np.zeros(5))[1])
        assert g[j] == pytest.approx(-(up - dn) / (2 * h), rel=1e-6, abs=1e-9)


def test_moment_arms_are_finite_differences_of_lengths(salute):
    model = salute.model
    q = salute.motion.q_rad[200]
    _, _, r = (np.asarray(v) for v in model.muscle_geometry(q, np.zeros(5)))
    h = 1e-6
    for j in range(5):
        dq = np.zeros(5)
        dq[j] = h
        lp = np.asarray(model.muscle_geometry(q + dq, np.zeros(5))[0]).ravel()
        lm = np.asarray(model.muscle_geometry(q - dq, np.zeros(5))[0]).ravel()
        assert np.allclose(r[j], -(lp - lm) / (2 * h), atol=1e-8)


def test_external_force_is_jacobian_transpose(salute):
    model = salute.model
    q = salute.motion.q_rad[250]
    f = np.array([0.0, -19.6, 0.0])
    e = np.asarray(model.generalized_forces(q, np.zeros(5), f)[2]).ravel()
    h = 1e-6
    for j in range(5):
        dq = np.zeros(5)
        dq[j] = h
        dp = (np.asarray(model.hand_position(q + dq)) - np.asarray(model.hand_position(q - dq))).ravel()
        assert e[j] == pytest.approx(f @ dp / (2 * h), rel=1e-6, abs=1e-9)


# Anatomical sign of each muscle's principal action at a neutral posture (R = -dL/dq > 0
# means the muscle drives the coordinate positive).  elbow_flexion > 0 flexes; pro_sup > 0
# pronates (MoBL convention); shoulder_elv > 0 elevates.
SIGNS = [
    ("BIClong", "elbow_flexion", +1), ("BICshort", "elbow_flexion", +1),
    ("BRA", "elbow_flexion", +1), ("BRD", "elbow_flexion", +1),
    ("TRIlong", "elbow_flexion", -1), ("TRIlat", "elbow_flexion", -1),
    ("TRImed", "elbow_flexion", -1), ("ANC", "elbow_flexion", -1),
    ("PT", "pro_sup", +1), ("PQ", "pro_sup", +1),
    ("BIClong", "pro_sup", -1), ("BICshort", "pro_sup", -1),
    ("DELT1", "shoulder_elv", +1), ("DELT2", "shoulder_elv", +1), ("SUPSP", "shoulder_elv", +1),
    ("LAT2", "shoulder_elv", -1), ("TMAJ", "shoulder_elv", -1), ("PECM3", "shoulder_elv", -1),
    ("INFSP", "shoulder_rot", -1), ("SUBSC", "shoulder_rot", +1),
]


@pytest.mark.parametrize("muscle,dof,sign", SIGNS)
def test_anatomical_signs(salute, muscle, dof, sign):
    data = salute.model.data
    q = np.array([0.5, 0.5, 0.0, 1.2, 0.3])
    r = np.asarray(salute.model.muscle_geometry(q, np.zeros(5))[2])
    value = r[data.coordinates.index(dof), data.muscle_names.index(muscle)]
    assert np.sign(value) == sign and abs(value) > 1e-3


def test_frame_problem_matches_definition(salute_frames):
    fs = salute_frames
    k = 123
    a = np.linalg.solve(fs.M_kgm2[k], fs.R_m[k] * fs.pcsa_cm2)
    assert np.allclose(fs.A[k], a, rtol=1e-12, atol=1e-12)
    assert np.allclose(fs.b[k], fs.qdd_rad_s2[k] - np.linalg.solve(fs.M_kgm2[k], fs.bias_Nm[k]))


def test_bad_inputs_name_the_problem():
    with pytest.raises(UnknownProblemError, match="valid: salute"):
        get_problem("nope")
    m = salute()
    q = m.q_rad.copy()
    q[17, 3] = np.nan
    bad = m.__class__(**{**m.__dict__, "q_rad": q})
    with pytest.raises(MotionError, match="q_rad is not finite at frame 17"):
        bad.validate(get_problem("salute").model.data)
    q = m.q_rad.copy()
    q[5, 3] = 3.0
    with pytest.raises(MotionError, match="elbow_flexion = 3.0000 rad at frame 5"):
        m.__class__(**{**m.__dict__, "q_rad": q}).validate(get_problem("salute").model.data)
    with pytest.raises(FrameError, match="shape"):
        build_frames(get_problem("salute").model, [0], np.zeros((1, 4)), np.zeros((1, 5)),
                     np.zeros((1, 5)), np.zeros((1, 3)))

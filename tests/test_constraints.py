"""Models with kinematic constraints (coupler constraints): the dependent coordinates from their
constraints, the dynamics posed on the independent ones (problems.opensim.builder).

Truths: the chain rule of the coupling against finite differences (no OpenSim needed); on OpenSim's
3-D walking example (walk3d, two couplers) and MoBL-ARMS (13 couplers), OpenSim's own
InverseDynamicsTool projected onto the independent coordinates, OpenSim's own forward dynamics
(constraint forces included) with our exact answer's forces, and OpenSim's Static Optimization.
The example data is reference data in ../shared (never copied here): those tests skip, saying why."""

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from problems.files.shared_data import WHERE, shared_root
from problems.opensim import tool as opensim_tool
from problems.opensim.couplers import Coupler, couple

WALK = shared_root() / "opensim-models" / "walk3d"
MOBL = shared_root() / "reference-models" / "MoBL_ARMS_41" / "MOBL_ARMS_41.osim"
needs_opensim = pytest.mark.skipif(not opensim_tool.available(),
                                   reason="OpenSim is not installed (pip install opensim)")
needs_walk = pytest.mark.skipif(not (WALK / "subject_walk_scaled.osim").is_file(),
                                reason=f"OpenSim Moco's walk3d example is not at {WALK} " + WHERE)
needs_mobl = pytest.mark.skipif(not MOBL.is_file(), reason=f"MoBL-ARMS 4.1 is not at {MOBL} " + WHERE)


@dataclass(frozen=True)
class _Analytic(Coupler):
    """A coupler with a function of our own: dependent = scale * (sin(x0) + x0 x1 + x1^2 / 2)."""

    def terms(self, x):
        k = x.size
        if k == 1:
            return self.scale * np.sin(x[0]), self.scale * np.array([np.cos(x[0])]), \
                self.scale * np.array([[-np.sin(x[0])]])
        value = np.sin(x[0]) + x[0] * x[1] + x[1] ** 2 / 2
        grad = np.array([np.cos(x[0]) + x[1], x[0] + x[1]])
        hess = np.array([[-np.sin(x[0]), 1.0], [1.0, 1.0]])
        return self.scale * value, self.scale * grad, self.scale * hess


def test_coupling_is_the_chain_rule_of_the_constraints():
    """Coordinates a, b free; c = 0.7 (sin a + a b + b^2/2); d = -2 sin c (a chain).  Along
    a(t), b(t): q, q', q'' of c and d from :func:`couple` equal finite differences of the
    constraints' values, G = dq/dq_free equals their finite-difference Jacobian, and
    q'' = G q''_free + h."""
    names = ["a", "c", "b", "d"]
    pos = {n: k for k, n in enumerate(names)}
    free_idx = [pos["a"], pos["b"]]
    chain = [_Analytic("c_con", "c", ("a", "b"), None, 0.7), _Analytic("d_con", "d", ("c",), None, -2.0)]

    def state(t):
        q = np.zeros(4)
        q[pos["a"]], q[pos["b"]] = 0.3 + 0.5 * np.sin(2 * t), -0.2 + t ** 2
        return q

    def speeds(t):
        qd = np.zeros(4)
        qd[pos["a"]], qd[pos["b"]] = np.cos(2 * t), 2 * t
        return qd

    def accel(t):
        qdd = np.zeros(4)
        qdd[pos["a"]], qdd[pos["b"]] = -2 * np.sin(2 * t), 2.0
        return qdd

    def placed(t):
        q = state(t)
        couple(chain, pos, free_idx, q, np.zeros(4))
        return q

    t, dt = 0.4, 1e-4
    q, qd, qdd = state(t), speeds(t), accel(t)
    G, h = couple(chain, pos, free_idx, q, qd, (qdd,))
    num_qd = (placed(t + dt) - placed(t - dt)) / (2 * dt)
    num_qdd = (placed(t + dt) - 2 * placed(t) + placed(t - dt)) / dt ** 2
    assert np.allclose(qd, num_qd, atol=1e-7)
    assert np.allclose(qdd, num_qdd, atol=1e-5)
    assert np.allclose(qdd, G @ accel(t)[free_idx] + h, atol=1e-12)
    jac = np.empty((4, 2))
    for j, k in enumerate(free_idx):
        up, down = state(t), state(t)
        up[k] += 1e-6
        down[k] -= 1e-6
        couple(chain, pos, free_idx, up, np.zeros(4))
        couple(chain, pos, free_idx, down, np.zeros(4))
        jac[:, j] = (up - down) / 2e-6
    assert np.allclose(G, jac, atol=1e-8)
    assert np.abs(h).max() > 0.1  # the G' q' term is there (and checked above), not zero by construction


def _walk(**extra):
    from problems.opensim.problem import OsimSource

    return OsimSource.make(WALK / "subject_walk_scaled.osim", WALK / "coordinates.sto", lowpass_hz=6.0, start_s=0.7,
                           end_s=1.0, external_loads=WALK / "grf_walk.xml", **extra)


@pytest.fixture(scope="module")
def walk():
    from problems.opensim.problem import OsimProblem

    return OsimProblem("walk3d", _walk(actuators=WALK / "walk3d_reserves.xml"))


def _interior(n: int) -> np.ndarray:
    keep = np.zeros(n, bool)
    keep[n // 10:n - n // 10] = True
    return keep


@needs_opensim
@needs_walk
def test_walk3d_frames_take_the_dependent_coordinates_from_their_constraints(walk):
    """The knees' patella coordinates are dependent (not in the problem); the file's columns for
    them hold degrees under a radians header, and the free mtp angles have no column: each is
    said in one line, and the frames are built."""
    fs = walk.frames()
    assert "knee_angle_r_beta" not in fs.dofs and "knee_angle_r" in fs.dofs and len(fs.dofs) == 31
    assert "mtp_angle_r" in fs.dofs and fs.n_muscles == 80
    notes = walk.warnings()
    assert any("no column for free coordinate(s) mtp_angle_r, mtp_angle_l" in n for n in notes)
    beta = [n for n in notes if "column 'knee_angle_r_beta' (a coupled coordinate) holds degrees" in n]
    assert len(beta) == 1 and "reads unconverted" in beta[0] and "motion_consistent.sto" in beta[0]
    import re

    agree = re.search(r"agrees with constraint '[^']+' to ([0-9.e+-]+) deg", beta[0])
    assert agree and float(agree.group(1)) < 1e-2  # compared in one unit, the column is the constraint's value


@needs_opensim
@needs_walk
def test_walk3d_generalized_forces_equal_inverse_dynamics_projected(tmp_path):
    """Muscles excluded, the generalized forces on the independent coordinates (M q'' - bias from
    the coordinates' own spline, as the tool differentiates) equal OpenSim's InverseDynamicsTool on
    the copy of the motion whose dependent columns follow the constraints, projected as G^T tau:
    a knee's is its own plus its patella coordinate's."""
    from problems.opensim.io import read_storage
    from problems.opensim.problem import build_terms

    source = _walk()
    terms = build_terms(source)
    opensim_tool.run("id", "--model", source.model, "--motion", source.motion, "--lowpass-hz", "6",
                     f"--t0={float(terms['t'][0])!r}", f"--t1={float(terms['t'][-1])!r}",
                     "--external-loads", source.external_loads, "--out", str(tmp_path))
    assert (tmp_path / "motion_consistent.sto").is_file()
    _, labels, t, tau = read_storage(tmp_path / "inverse_dynamics.sto")
    names = [label.rsplit("_", 1)[0] for label in labels]
    dofs, dependent = [str(d) for d in terms["dofs"]], [str(d) for d in terms["dependent"]]
    assert dependent == ["knee_angle_r_beta", "knee_angle_l_beta"]
    assert t.shape == terms["t"].shape and np.abs(t - terms["t"]).max() < 1e-9
    projected = tau[:, [names.index(d) for d in dofs]] + np.einsum(
        "fdi,fd->fi", terms["coupling"], tau[:, [names.index(d) for d in dependent]])
    knee = dofs.index("knee_angle_r")
    assert np.allclose(terms["coupling"][:, 0, knee], 1.0)  # the linear coupler: a knee's own plus its beta's
    needed = np.einsum("fij,fj->fi", terms["M"], terms["qdd_of_q_spline"]) - terms["bias"]
    assert np.abs(needed - projected).max() <= 1e-6 * np.abs(projected).max()


def _forward_check(problem, run, tmp_path: Path, every: int = 10) -> float:
    """Largest |q''_OpenSim - q''_frame| over every ``every``-th frame, OpenSim's forward dynamics
    driven by the run's muscle and actuator forces; returns it relative to the largest |q''|."""
    fs, source = problem.frames(), problem.source
    rows = np.arange(0, fs.n_frames, every)
    scale = np.concatenate([fs.pcsa_cm2, fs.actuator_force_per_unit])
    np.savez(tmp_path / "states.npz", t=fs.t_s[rows], q=fs.q_rad[rows], qd=fs.qd_rad_s[rows],
             names=np.array(list(fs.muscles) + list(fs.actuators)), forces=run.answer.sigma_Ncm2[rows] * scale)
    args = ["accelerations", "--model", source.model, "--states", str(tmp_path / "states.npz"),
            "--out", str(tmp_path / "qdd.npz")]
    for flag, path in (("--external-loads", source.external_loads), ("--actuators", source.actuators)):
        if path is not None:
            args += [flag, path]
    opensim_tool.run(*args)
    qdd = np.load(tmp_path / "qdd.npz")["qdd"]
    return float(np.abs(qdd - fs.qdd_rad_s2[rows]).max() / np.abs(fs.qdd_rad_s2[rows]).max())


@needs_opensim
@needs_walk
def test_walk3d_exact_qp_against_opensim_dynamics_and_static_optimization(walk, tmp_path):
    """walk3d 0.7-1.0 s, 6 Hz, its ground reactions and reserves: our exact optimum is certified on
    every frame; OpenSim's own forward dynamics (Simbody, constraint forces included) driven by its
    forces gives back the frames' accelerations; OpenSim SO (physiology off, 1e-8, on the motion's
    consistent copy) is never cheaper on an interior frame (beyond its own 1e-6 slack), reaches our
    cost on at least half of them, and there its muscle forces agree to 1e-3 of the peak force."""
    from bench.harness.scoring import certify_run
    from bench.harness.settings import default_settings
    from solvers.registry import get_method

    fs = walk.frames()
    settings = default_settings().with_overrides({"opensim.so_tolerance": 1e-8})
    qp = get_method("qp_bounded").run(walk, "quadprog", "open_loop", settings, tmp_path)
    assert certify_run(qp)["passed"].all()
    assert _forward_check(walk, qp, tmp_path) <= 1e-9
    so = get_method("opensim_so").run(walk, "physiology_off", "open_loop", settings, tmp_path)
    idx = np.searchsorted(qp.faced.t_s, so.faced.t_s - 1e-9)
    cost_qp, cost_so = (qp.answer.sigma_Ncm2[idx] ** 2).sum(1), (so.answer.sigma_Ncm2 ** 2).sum(1)
    interior = _interior(len(idx))
    assert (cost_so[interior] >= cost_qp[interior] * (1 - 1e-6)).all()
    reached = interior & (cost_so <= cost_qp * (1 + 1e-6))
    assert reached.sum() >= 0.5 * interior.sum()
    m = fs.n_muscles
    f_qp, f_so = qp.answer.sigma_Ncm2[idx, :m] * fs.pcsa_cm2, so.answer.sigma_Ncm2[:, :m] * fs.pcsa_cm2
    assert np.abs(f_qp - f_so)[reached].max() <= 1e-3 * np.abs(f_qp).max()


def _mobl_motion(path: Path, thorax_heading: bool = False) -> Path:
    """1 s: shoulder elevation 0.3 -> 1.2 rad and elbow flexion 0.3 -> 1.5 rad (cosine ramps),
    in degrees; every other coordinate at the model's default (no column).  ``thorax_heading``:
    also the thorax's r_y at 0 (the model's default, -90 deg, is the gimbal lock of its free joint)."""
    t = np.linspace(0.0, 1.0, 101)
    ramp = 0.5 - 0.5 * np.cos(np.pi * t)
    cols = {"shoulder_elv": np.degrees(0.3 + 0.9 * ramp), "elbow_flexion": np.degrees(0.3 + 1.2 * ramp)}
    if thorax_heading:
        cols["r_y"] = 0.0 * t
    head = (f"reach\nversion=1\nnRows={t.size}\nnColumns={len(cols) + 1}\ninDegrees=yes\nendheader\n"
            + "\t".join(["time", *cols]) + "\n")
    path.write_text(head + "".join("\t".join(f"{v:.8f}" for v in row) + "\n"
                                   for row in np.c_[t, *cols.values()]))
    return path


@needs_opensim
@needs_mobl
def test_mobl_arms_frames_and_inverse_dynamics(tmp_path):
    """MoBL-ARMS 4.1 (13 spline couplers on the shoulder girdle and wrist) with a reach of our own,
    unfiltered: the frames are built on its 13 independent coordinates and their generalized forces
    equal OpenSim's InverseDynamicsTool projected as G^T tau to 1e-4 of their largest."""
    from problems.opensim.io import read_storage
    from problems.opensim.problem import OsimSource, build_terms

    motion = _mobl_motion(tmp_path / "reach.mot")
    source = OsimSource.make(MOBL, motion)
    terms = build_terms(source)
    dofs, dependent = [str(d) for d in terms["dofs"]], [str(d) for d in terms["dependent"]]
    assert len(dependent) == 13 and "shoulder_elv" in dofs and "unrothum_r1" not in dofs
    opensim_tool.run("id", "--model", source.model, "--motion", source.motion,
                     f"--t0={float(terms['t'][0])!r}", f"--t1={float(terms['t'][-1])!r}", "--out", str(tmp_path))
    _, labels, t, tau = read_storage(tmp_path / "inverse_dynamics.sto")
    names = [label.rsplit("_", 1)[0] for label in labels]
    projected = tau[:, [names.index(d) for d in dofs]] + np.einsum(
        "fdi,fd->fi", terms["coupling"], tau[:, [names.index(d) for d in dependent]])
    needed = np.einsum("fij,fj->fi", terms["M"], terms["qdd_of_q_spline"]) - terms["bias"]
    assert np.abs(needed - projected).max() <= 1e-4 * np.abs(projected).max()
    own = tau[:, [names.index(d) for d in dofs]]
    assert np.abs(needed - own).max() > 1e-2 * np.abs(projected).max()  # without G^T it would be off


@needs_opensim
@needs_walk
def test_a_constraint_between_bodies_is_refused_by_name(tmp_path, capsys):
    from bench.cli import main

    text = (WALK / "subject_walk_scaled.osim").read_text()
    weld = ('<WeldConstraint name="glue"><socket_frame1>/bodyset/pelvis</socket_frame1>'
            '<socket_frame2>/bodyset/torso</socket_frame2></WeldConstraint>')
    at = text.index("<ConstraintSet")
    at = text.index("<objects>", at) + len("<objects>")
    model = tmp_path / "glued.osim"
    model.write_text(text[:at] + weld + text[at:])
    code = main(["run", "--osim", str(model), "--motion", str(WALK / "coordinates.sto"), "--start", "0.7",
                 "--end", "0.75", "--solver", "qp_bounded", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "constraint 'glue' (WeldConstraint) is not handled" in err and "CoordinateCouplerConstraint" in err
    assert not (tmp_path / "o").exists()


@needs_opensim
@needs_mobl
def test_mobl_arms_at_its_default_thorax_posture_is_refused_as_singular(tmp_path, capsys):
    """MoBL-ARMS's free thorax joint at its default r_y = -90 deg is at gimbal lock: r_x and r_z turn
    about one axis, the mass matrix is singular and A = M^-1 R undefined: refused in one line naming
    them, nothing written."""
    from bench.cli import main

    motion = _mobl_motion(tmp_path / "reach.mot")
    code = main(["run", "--osim", str(MOBL), "--motion", str(motion), "--solver", "qp_bounded",
                 "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "mass matrix is singular at t = 0 s" in err and "r_x, r_z" in err
    assert not (tmp_path / "o").exists()


@needs_opensim
@needs_mobl
def test_mobl_arms_reach_is_solved_exactly_with_thorax_residuals(tmp_path):
    """The reach with the thorax turned to r_y = 0 (its free joint away from gimbal lock) and
    residual actuators on its six coordinates: the exact optimum is certified on every frame."""
    from bench.harness.scoring import certify_run
    from bench.harness.settings import default_settings
    from problems.opensim.problem import OsimProblem, OsimSource
    from solvers.registry import get_method

    acts = "".join(f'<CoordinateActuator name="residual_{c}"><min_control>-Inf</min_control><max_control>Inf'
                   f'</max_control><coordinate>{c}</coordinate><optimal_force>{f}</optimal_force>'
                   '</CoordinateActuator>'
                   for c, f in (("r_x", 100), ("r_y", 100), ("r_z", 100), ("t_x", 1000), ("t_y", 1000), ("t_z", 1000)))
    reserves = tmp_path / "thorax_residuals.xml"
    reserves.write_text(f'<?xml version="1.0" encoding="UTF-8" ?>\n<OpenSimDocument Version="40000"><ForceSet '
                        f'name="residuals"><objects>{acts}</objects></ForceSet></OpenSimDocument>\n')
    problem = OsimProblem("mobl", OsimSource.make(MOBL, _mobl_motion(tmp_path / "reach.mot", thorax_heading=True),
                                                  actuators=reserves))
    fs = problem.frames()
    assert len(fs.dofs) == 13 and fs.n_muscles == 50
    qp = get_method("qp_bounded").run(problem, "quadprog", "open_loop", default_settings(), tmp_path)
    assert certify_run(qp)["passed"].all()


def test_a_mass_matrix_that_is_not_finite_or_singular_is_named_with_its_frame():
    from problems.errors import UsageError
    from problems.frames import check_mass

    t = np.array([0.0, 0.1, 0.2])
    mass = np.stack([np.eye(3)] * 3)
    check_mass(t, mass, ("a", "b", "c"))  # well conditioned: nothing said
    mass[1, 2, 2] = np.nan
    with pytest.raises(UsageError, match=r"not finite at t = 0.1 s \(frame 1; 1 of 3 frames\)"):
        check_mass(t, mass, ("a", "b", "c"))
    mass[1, 2, 2] = 1.0
    mass[2] = np.diag([1.0, 1e-15, 1.0])
    with pytest.raises(UsageError, match=r"singular at t = 0.2 s \(frame 2; 1 of 3 frames.*\): b move"):
        check_mass(t, mass, ("a", "b", "c"))

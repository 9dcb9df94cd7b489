"""Our exported .osim against OpenSim 4.6 (run in a child process; see problems/opensim_tool)."""

import numpy as np
import pandas as pd
import pytest

from problems.arm.equations import evaluate_batched
from problems.arm.osim_export import write_osim
from problems.opensim import tool as opensim_tool
from solvers.opensim import tool_runs

pytestmark = pytest.mark.skipif(not opensim_tool.available(),
                                reason="OpenSim is not installed (pip install opensim)")


@pytest.fixture(scope="module")
def comparison(tmp_path_factory, salute):
    tmp = tmp_path_factory.mktemp("osim")
    model = salute.model
    write_osim(model.data, tmp / "arm30.osim")
    rng = np.random.default_rng(7)
    lo, hi = model.data.ranges_rad[:, 0], model.data.ranges_rad[:, 1]
    q = np.vstack([salute.motion.q_rad[::40], rng.uniform(lo + 0.2, hi - 0.2, (8, 5))])
    q[:, 1] = np.maximum(q[:, 1], 0.2)  # keep the Y-X-Y shoulder away from gimbal lock
    qd = rng.normal(0.0, 1.0, q.shape)
    np.save(tmp / "states.npy", np.hstack([q, qd]))
    opensim_tool.run("evaluate", "--model", str(tmp / "arm30.osim"), "--postures",
                     str(tmp / "states.npy"), "--out", str(tmp / "ref.npz"))
    ref = dict(np.load(tmp / "ref.npz"))
    mass, bias, moment_arms, lengths, _ = evaluate_batched(model.frame_terms, q, qd, np.zeros((len(q), 3)))
    _, g, _ = evaluate_batched(model.generalized_forces, q, np.zeros_like(q), np.zeros((len(q), 3)))
    ours = {"M": mass, "G": g, "VG": bias, "L": lengths, "R": moment_arms}
    return ours, ref


@pytest.mark.parametrize("key", ["M", "G", "VG", "L", "R"])
def test_agrees_with_opensim(comparison, key):
    ours, ref = comparison
    scale = np.abs(ref[key]).max()
    assert np.abs(ours[key] - ref[key]).max() <= 1e-8 * scale


@pytest.mark.parametrize("name, frames", [("salute", slice(100, 201)), ("salute_loaded", slice(100, 201)),
                                          ("salute_load_step", slice(180, 221))])
def test_static_optimization_agrees_with_our_exact_qp(tmp_path, name, frames):
    """OpenSim SO, muscle physiology off (PathActuators, F = a F_max, a in [0, 1]), minimises
    sum a^2 = sum (sigma / 31.39)^2: the same optimum as qp_nonneg (no stress reaches 31.39).
    On the loaded problems the hand load goes to OpenSim as ExternalLoads (a force in ground on
    the radius at the hand point), so this also checks our E = J_hand^T f against OpenSim's.
    Tolerance: OpenSim differentiates the coordinates itself (splines), so its accelerations
    differ from our analytic ones by ~1e-3 rad/s^2 inside the motion and more at the ends;
    with IPOPT at 1e-8 the interior stresses agree to 0.02 N/cm^2 (0.06 % of 31.39)."""
    from problems.frames import motion_frames
    from problems.opensim.io import read_storage, write_external_loads, write_motion
    from problems.registry import get_problem
    from solvers.kernels.qp import QPSolver

    problem = get_problem(name)
    model, motion = problem.model, problem.motion
    t0, t1 = motion.t_s[frames.start], motion.t_s[frames.stop - 1]
    write_osim(model.data, tmp_path / "arm30.osim", "path_actuators")
    write_motion(tmp_path / "m.mot", motion.t_s[frames], motion.q_rad[frames], list(model.data.coordinates))
    extra = []
    if np.any(motion.f_hand_N != 0):
        write_external_loads(tmp_path / "hand_load.xml", motion.t_s, motion.f_hand_N, model.data.hand_point.body,
                             model.data.hand_point.location_m)
        extra = ["--external-loads", str(tmp_path / "hand_load.xml")]
    tool_runs.run("so", *extra, "--model", str(tmp_path / "arm30.osim"), "--motion", str(tmp_path / "m.mot"),
                     "--out", str(tmp_path), "--physiology", "0", "--tolerance", "1e-8", "--t0", str(t0),
                     "--t1", str(t1))
    _, labels, t, force = read_storage(tmp_path / "model_StaticOptimization_force.sto")  # --name: model
    assert np.allclose(t, motion.t_s[frames])
    sigma_so = force[:, [labels.index(m) for m in model.data.muscle_names]] / model.data.pcsa_cm2
    fs = motion_frames(model, motion)
    ours = QPSolver(bounded=False).solve_frames(fs.A[frames], fs.b[frames], fs.lb[frames],
                                                fs.ub[frames]).sigma_Ncm2
    interior = slice(5, -5)
    assert np.abs(sigma_so - ours)[interior].max() < 0.02
    if extra:  # the load matters: without it the stresses would be far off
        bare = motion_frames(model, motion.__class__(**{**motion.__dict__, "f_hand_N": np.zeros_like(motion.f_hand_N)}))
        unloaded = QPSolver(bounded=False).solve_frames(bare.A[frames], bare.b[frames], bare.lb[frames],
                                                        bare.ub[frames]).sigma_Ncm2
        assert np.abs(sigma_so - unloaded)[interior].max() > 1.0


def _write_short(tmp_path, salute, frames, actuators, reserves=0.0):
    from problems.opensim.io import write_motion

    write_osim(salute.model.data, tmp_path / "arm30.osim", actuators, reserves)
    write_motion(tmp_path / "m.mot", salute.motion.t_s[:frames], salute.motion.q_rad[:frames],
                 list(salute.model.data.coordinates))


def test_cmc_runs_on_a_short_motion_and_tracks(tmp_path, salute):
    import json

    from problems.opensim.io import read_storage

    _write_short(tmp_path, salute, 31, "rigid_muscles", reserves=1.0)
    tool_runs.run("cmc", "--model", str(tmp_path / "arm30.osim"), "--motion", str(tmp_path / "m.mot"),
                     "--out", str(tmp_path), "--coordinates", ",".join(salute.model.data.coordinates),
                     "--kp", "400", "--kv", "40", "--window", "0.01", "--integrator-tolerance", "1e-5",
                     "--optimizer-tolerance", "1e-5", "--t0", "0", "--t1", "0.12")
    run = json.loads((tmp_path / "cmc_run.json").read_text())
    assert run["success"]
    _, labels, t, states = read_storage(tmp_path / "model_states.sto")  # the tool named by --name (model)
    q = states[:, [next(i for i, lb in enumerate(labels) if lb.endswith(f"/{c}/value"))
                   for c in salute.model.data.coordinates]]
    from problems.arm.motions import salute_kinematics

    assert np.degrees(np.abs(q - salute_kinematics(t)[0])).max() < 1.0


def test_moco_inverse_on_the_arm_is_certified_with_its_reserves_declared(tmp_path):
    """The built-in salute through MocoInverse (a coarse mesh to keep it short): its 1 N m reserves are
    declared actuators, and its answer is certified on every node of frames built from the model Moco
    used, with Moco's own forces; the muscles' share of the accelerations is reported."""
    from bench.cli import main

    out = tmp_path / "o"
    assert main(["run", "--problem", "salute", "--solver", "moco_inverse", "--set",
                 "opensim.moco_mesh_interval_s=0.25", "--out", str(out), "--no-plots"]) == 0
    row = pd.read_csv(out / "summary.csv").iloc[0]
    assert row["status"] == "ok" and row["frames_solved"] == 2 * 12 + 1  # Hermite-Simpson: mesh points and midpoints
    assert row["actuators"] == 5 and 0 < row["actuator_max_Nm"] <= 1.0
    assert 0 < row["muscle_share_min"] <= row["muscle_share_mean"] <= 1


def test_cmc_row_is_certified_on_the_model_it_ran_with_its_reserves_declared(tmp_path):
    """The CMC method on 0.3 s of the salute: frames built from the model CMC ran (DGF curves),
    its reserves declared actuators; every frame certified; the accelerations it is certified at
    are those CMC's own Kinematics analysis recorded at the same instants (an independent record)."""
    from bench.harness.cases import Case, run_case
    from bench.harness.scoring import certify_run
    from bench.harness.settings import default_settings
    from problems.opensim.io import read_storage

    settings = default_settings().with_overrides({"opensim.cmc_duration_s": 0.3})
    run, skipped = run_case(Case("salute", "opensim_cmc", "degroote_fregly", "tracking"), settings, {}, tmp_path)
    assert skipped is None
    assert run.faced.actuators == tuple(f"reserve_{c}" for c in run.faced.dofs)
    cert = certify_run(run)
    assert cert["passed"].all() and np.nanmax(cert["residual"]) < 1e-8
    assert np.isfinite(run.actuator_force).all()
    dudt = next(tmp_path.glob("**/arm30_Kinematics_dudt.sto"))  # CMC runs on the arm only: named after it
    header, labels, t, record = read_storage(dudt)
    at = np.searchsorted(t, run.faced.t_s)
    recorded = record[at][:, [labels.index(c) for c in run.faced.dofs]]
    if str(header.get("inDegrees", "")).lower() in ("yes", "y"):  # the Kinematics analysis writes degrees
        recorded = np.radians(recorded)
    assert np.abs(t[at] - run.faced.t_s).max() < 1e-12
    assert np.abs(recorded - run.faced.qdd_rad_s2).max() <= 1e-6 * np.abs(recorded).max()

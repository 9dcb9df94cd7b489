"""Direct collocation on a problem's own frames, the motion prescribed (dc_p2 / dc_p3 on problems from
OpenSim files): without activation dynamics every node is that frame's exact static optimum; with them the
answer meets its own equations (checked here in numpy, not through the transcription), never costs less than
the static optimum, and approaches it as the time constants shrink."""

from __future__ import annotations

import numpy as np
import pytest

from problems.frames import Frames
from problems.random_frames import gait_frames
from solvers.kernels.dual_newton import solve_dual
from solvers.trajectory.collocation_settings import CollocationSettings
from solvers.trajectory.frames_collocation import (
    check_frames,
    hermite_simpson_points,
    node_frames,
    node_weights,
    solve_on_frames,
)


def _frames(n: int = 6, m: int = 24, count: int = 25, seed: int = 3, dt_s: float = 0.01,
            t_s: np.ndarray | None = None, lb: np.ndarray | None = None, ub: np.ndarray | None = None) -> Frames:
    """Gait-shaped frames (muscles with a 1 % floor, one unbounded actuator per joint) at ``dt_s`` apart
    (or at ``t_s``; bounds ``lb``, ``ub`` in place of theirs)."""
    rf = gait_frames(n, m, count, seed=seed)
    zeros = np.zeros((count, n))
    return Frames(t_s=dt_s * np.arange(count) if t_s is None else t_s, q_rad=zeros, qd_rad_s=zeros,
                  qdd_rad_s2=zeros, f_hand_N=np.zeros((count, 3)), A=rf.A, b=rf.b,
                  lb=rf.lb if lb is None else lb, ub=rf.ub if ub is None else ub,
                  muscles=tuple(f"m{i}" for i in range(m - n)), dofs=tuple(f"q{i}" for i in range(n)),
                  actuators=tuple(f"r{i}" for i in range(n)), actuator_force_per_unit=np.ones(n),
                  actuator_units=("Nm",) * n)


def _rate(e, a, tau_act, tau_deact):
    """De Groote et al. (2016)'s smooth activation dynamics, written out again (not the module's)."""
    f = 0.5 * np.tanh(10.0 * (e - a))
    scale = 0.5 + 1.5 * a
    return ((f + 0.5) / (tau_act * scale) + (0.5 - f) * scale / tau_deact) * (e - a)


def _static_cost(fs: Frames, p: float) -> float:
    sigma, _, _, conv = solve_dual(fs.A, fs.b, fs.ub, p=p, lb=fs.lb, compiled=False)
    assert conv.all()
    return float(node_weights(fs.t_s) @ (np.abs(sigma) ** p).sum(axis=1))


@pytest.mark.parametrize("p", [2.0, 3.0])
def test_without_activation_dynamics_every_node_is_its_frames_exact_optimum(p):
    fs = _frames()
    res = solve_on_frames(fs, CollocationSettings(p=p, activation_dynamics=False, tol=1e-10))
    assert res.success, res.status
    exact, _, _, conv = solve_dual(fs.A, fs.b, fs.ub, p=p, lb=fs.lb, compiled=False)
    assert conv.all()
    peak = np.abs(exact).max()
    assert np.abs(res.sigma_Ncm2 - exact).max() <= 1e-6 * peak
    if p == 2.0:  # and an independent QP solver says the same, frame by frame
        qpsolvers = pytest.importorskip("qpsolvers")
        for j in (0, fs.n_frames // 2, fs.n_frames - 1):
            m = fs.A.shape[2]
            x = qpsolvers.solve_qp(np.eye(m), np.zeros(m), A=fs.A[j], b=fs.b[j], lb=fs.lb[j], ub=fs.ub[j],
                                   solver="daqp")
            assert np.abs(res.sigma_Ncm2[j] - x).max() <= 1e-6 * peak


def _bounded_actuators(count: int = 25) -> Frames:
    """Uneven frame times, and the actuators of the joints that muscles also cross bounded at half of what
    they carry at the static optimum (so the bounds bind), one of them at 1e3 times that (a bound of ~1e3)."""
    base = _frames(count=count)
    t_s = np.cumsum(np.r_[0.0, np.random.default_rng(5).uniform(0.004, 0.016, count - 1)])
    exact, _, _, conv = solve_dual(base.A, base.b, base.ub, p=2.0, lb=base.lb, compiled=False)
    assert conv.all()
    m, lb, ub = base.n_muscles, base.lb.copy(), base.ub.copy()
    for col in range(m + 3, base.A.shape[2]):  # gait_frames: joints 0-2 have no muscle
        limit = 0.5 * np.abs(exact[:, col]).max()
        lb[:, col], ub[:, col] = -limit, limit
    col = m + 3
    lb[:, col], ub[:, col] = lb[:, col] - 1e3, ub[:, col] + 1e3  # a large bound: kept exactly too
    return _frames(count=count, t_s=t_s, lb=lb, ub=ub)


@pytest.mark.parametrize("p", [2.0, 3.0])
def test_with_activation_dynamics_the_answer_meets_its_own_equations(p):
    fs = _bounded_actuators()
    settings = CollocationSettings(p=p)
    res = solve_on_frames(fs, settings)
    assert res.success, res.status
    m = fs.n_muscles
    sigma, a, e = res.sigma_Ncm2, res.activation[:, :m], res.excitation
    scale = np.maximum(1.0, np.abs(fs.b).max(axis=1))
    assert (np.abs(np.einsum("fnm,fm->fn", fs.A, sigma) - fs.b).max(axis=1) <= 1e-8 * scale).all()
    assert np.allclose(sigma[:, :m], a * fs.ub[:, :m], rtol=0, atol=1e-12 * fs.ub[:, :m].max())
    rate = _rate(e, a, settings.tau_activation_s, settings.tau_deactivation_s)
    h = np.diff(fs.t_s)[:, None]
    assert np.abs(a[1:] - a[:-1] - h / 2 * (rate[1:] + rate[:-1])).max() <= 1e-8
    floor = fs.lb[:, :m] / fs.ub[:, :m]  # the muscles' 1 % floor holds for activation and excitation
    for v in (a, e):
        assert (v >= floor).all() and (v <= 1).all()  # exactly: IPOPT's bounds are not relaxed
    acts = sigma[:, m:]
    assert (acts >= fs.lb[:, m:]).all() and (acts <= fs.ub[:, m:]).all()
    binding = np.isclose(acts, fs.ub[:, m:], rtol=1e-6) | np.isclose(acts, fs.lb[:, m:], rtol=1e-6)
    assert binding[:, 4:].any()  # the halved bounds do bind
    assert res.max_violation <= 1e-8 * scale.max()
    # the static optimum is a relaxation (no coupling): never above the dynamic one
    static = _static_cost(fs, p)
    assert res.cost >= static * (1 - 1e-7)
    assert res.cost == pytest.approx(float(np.trapezoid((np.abs(sigma) ** p).sum(axis=1), fs.t_s)), rel=1e-12)


def test_activation_dynamics_bind_when_the_frames_change_faster_than_the_time_constants():
    """Frames 1 ms apart of a random (not smooth) sequence: slow activation must cost more than the static
    optimum, and shrinking the time constants a hundredfold brings it back within 1e-4 of it."""
    fs = _frames(count=12, dt_s=0.001)
    rng = np.random.default_rng(0)
    fs = fs.take(rng.permutation(fs.n_frames))  # the motion's order shuffled: activations must jump
    fs = Frames(**{**{k: getattr(fs, k) for k in Frames.__dataclass_fields__}, "t_s": 0.001 * np.arange(12)})
    static = _static_cost(fs, 2.0)
    slow = solve_on_frames(fs, CollocationSettings(tau_activation_s=0.05, tau_deactivation_s=0.2))
    fast = solve_on_frames(fs, CollocationSettings(tau_activation_s=1e-5, tau_deactivation_s=4e-5))
    assert slow.success and fast.success
    assert slow.cost > static * (1 + 1e-3)
    assert fast.cost == pytest.approx(static, rel=1e-4)


def test_node_weights_and_node_frames():
    t = np.array([0.0, 0.1, 0.15, 0.4, 0.41])
    w = node_weights(t)
    assert w.sum() == pytest.approx(t[-1] - t[0])
    assert w @ (2 * t + 1) == pytest.approx((t[-1] ** 2 + t[-1]) - (t[0] ** 2 + t[0]))  # linear: exact
    assert list(node_frames(5, 10)) == [0, 1, 2, 3, 4]
    idx = node_frames(301, 100)
    assert idx.size == 101 and idx[0] == 0 and idx[-1] == 300 and np.all(np.diff(idx) == 3)


def test_frames_it_cannot_transcribe_say_why():
    fs = _frames(count=4)
    assert check_frames(fs.take([0]), True) == "direct collocation needs 2 frames or more, the problem has 1"
    lb = fs.lb.copy()
    lb[:, 0] = -1.0
    signed = Frames(**{**{k: getattr(fs, k) for k in Frames.__dataclass_fields__}, "lb": lb})
    assert "below 0" in check_frames(signed, True) and check_frames(signed, False) is None
    ub = fs.ub.copy()
    ub[:, 0] = np.inf
    unbounded = Frames(**{**{k: getattr(fs, k) for k in Frames.__dataclass_fields__}, "ub": ub})
    assert "no finite upper bound" in check_frames(unbounded, True)
    with pytest.raises(ValueError, match="no finite upper bound"):
        solve_on_frames(unbounded)
    with pytest.raises(ValueError, match="no finite upper bound"):  # the excitation objective needs ub too
        solve_on_frames(unbounded, CollocationSettings(activation_dynamics=False, objective="excitation"))


def test_on_a_problem_from_opensim_files_the_rows_are_certified_on_every_node(tmp_path):
    """dc_p2 on OpenSim's arm26 through the harness (the frames from OpenSim in a child process): certified
    on every frame; without activation dynamics its gap to the exact static optimum is nil."""
    from problems.files.shared_data import WHERE, shared_root
    from problems.opensim import tool as opensim_tool

    if not opensim_tool.available():
        pytest.skip("OpenSim is not installed (pip install opensim): the frames come from OpenSim")
    arm26 = shared_root() / "opensim-models" / "arm26"
    if not (arm26 / "arm26.osim").is_file():
        pytest.skip(f"OpenSim's arm26 example is not at {arm26} " + WHERE)
    import pandas as pd

    from bench.cli import main

    base = ["run", "--osim", str(arm26 / "arm26.osim"), "--motion", str(arm26 / "arm26_InverseKinematics.mot"),
            "--lowpass-hz", "6", "--no-plots"]
    assert main(base + ["--solver", "dc_p2", "--out", str(tmp_path / "a")]) == 0
    assert main(base + ["--solver", "dc_p2", "--no-activation-dynamics", "--out", str(tmp_path / "b")]) == 0
    assert main(base + ["--solver", "dc_p2", "--backend", "hermite_simpson", "--out", str(tmp_path / "c")]) == 0
    assert main(base + ["--solver", "qp_bounded", "--out", str(tmp_path / "d")]) == 0
    dynamic, static, qp = (pd.read_csv(tmp_path / d / "summary.csv").iloc[0] for d in ("a", "b", "d"))
    for row in (dynamic, static):
        assert row["status"] == "ok", row["message"]
        # every node certified; the nodes are the problem's frames, at most the default 100 intervals' 101
        assert row["frames_solved"] == row["frames"] == min(qp["frames"], 101)
    assert abs(static["gap_p2_pct"]) <= 1e-4  # each node its frame's own optimum
    assert dynamic["gap_p2_pct"] >= -1e-6  # activation dynamics can only cost more
    hs = pd.read_csv(tmp_path / "c" / "summary.csv").iloc[0]  # mesh points and midpoints: frames
    assert hs["status"] == "ok", hs["message"]
    assert hs["frames_solved"] == hs["frames"] == 2 * hs["mesh_intervals"] + 1


def test_a_mesh_off_the_frames_builds_its_frames_on_the_motions_own_curves(tmp_path):
    """collocation.mesh = even: frames built by OpenSim at an even mesh's points and midpoints (arm26's 121
    frames fit no 25-interval Hermite-Simpson mesh); at the motion's own sample times those frames are the
    problem's frames (A, b, bounds to 1e-12), and without activation dynamics every point is its frame's exact
    static optimum there too."""
    from problems.files.shared_data import WHERE, shared_root
    from problems.opensim import tool as opensim_tool

    if not opensim_tool.available():
        pytest.skip("OpenSim is not installed (pip install opensim): the frames come from OpenSim")
    arm26 = shared_root() / "opensim-models" / "arm26"
    if not (arm26 / "arm26.osim").is_file():
        pytest.skip(f"OpenSim's arm26 example is not at {arm26} " + WHERE)
    import pandas as pd

    from bench.cli import main
    from problems.opensim.problem import OsimProblem, OsimSource

    source = OsimSource.make(arm26 / "arm26.osim", arm26 / "arm26_InverseKinematics.mot", lowpass_hz=6.0)
    problem = OsimProblem("arm26", source)
    own = problem.frames()
    again = problem.frames_at(own.t_s[::7])
    for key in ("A", "b", "lb", "ub", "q_rad", "qd_rad_s", "qdd_rad_s2"):
        ref = getattr(own, key)[::7]
        assert np.abs(getattr(again, key) - ref).max() <= 1e-12 * max(1.0, np.abs(ref).max()), key
    base = ["run", "--osim", str(arm26 / "arm26.osim"), "--motion", str(arm26 / "arm26_InverseKinematics.mot"),
            "--lowpass-hz", "6", "--no-plots", "--solver", "dc_p2", "--backend", "hermite_simpson",
            "--set", "collocation.mesh=even", "--set", "collocation.intervals=25"]
    assert main(base + ["--out", str(tmp_path / "a")]) == 0
    assert main(base + ["--no-activation-dynamics", "--out", str(tmp_path / "b")]) == 0
    dynamic, static = (pd.read_csv(tmp_path / d / "summary.csv").iloc[0] for d in ("a", "b"))
    for row in (dynamic, static):
        assert row["status"] == "ok", row["message"]
        assert row["frames_solved"] == row["frames"] == 51 and row["mesh_intervals"] == 25
    assert abs(static["gap_p2_pct"]) <= 1e-4


def test_frames_at_other_times_on_a_model_with_coupler_constraints():
    """walk3d (each patella follows its knee): frames at the motion's own sample times are its frames (the
    dependent coordinates from their constraints there too), and a frame halfway between two samples is its
    own, close to their average."""
    from problems.files.shared_data import WHERE, shared_root
    from problems.opensim import tool as opensim_tool

    if not opensim_tool.available():
        pytest.skip("OpenSim is not installed (pip install opensim): the frames come from OpenSim")
    walk = shared_root() / "opensim-models" / "walk3d"
    if not (walk / "subject_walk_scaled.osim").is_file():
        pytest.skip(f"OpenSim Moco's walk3d example is not at {walk} " + WHERE)
    from problems.opensim.problem import OsimProblem, OsimSource

    source = OsimSource.make(walk / "subject_walk_scaled.osim", walk / "coordinates.sto", lowpass_hz=6.0,
                             start_s=0.7, end_s=0.8, external_loads=walk / "grf_walk.xml",
                             actuators=walk / "walk3d_reserves.xml")
    problem = OsimProblem("walk3d", source)
    own = problem.frames()
    picks = [0, 5, own.n_frames - 1]
    again = problem.frames_at(own.t_s[picks])
    for key in ("q_rad", "qd_rad_s", "qdd_rad_s2", "b"):
        ref = getattr(own, key)[picks]
        assert np.abs(getattr(again, key) - ref).max() <= 1e-9 * max(1.0, np.abs(ref).max()), key
    half = problem.frames_at(0.5 * (own.t_s[[5]] + own.t_s[[6]]))
    # a frame of its own (neither neighbour's), on a curve that bends little over half a sample (5 ms)
    for k in (5, 6):
        assert np.abs(half.q_rad[0] - own.q_rad[k]).max() > 1e-6
    assert np.abs(half.q_rad[0] - 0.5 * (own.q_rad[5] + own.q_rad[6])).max() <= 5e-3


def test_hermite_simpson_meets_its_own_defects_and_points_are_mesh_and_midpoints():
    fs = _frames(count=25)
    idx = hermite_simpson_points(fs.t_s, 100)
    assert list(idx) == list(range(25))  # 12 intervals, every frame a point
    assert list(hermite_simpson_points(fs.t_s, 5)) == list(range(0, 25, 3))  # 5 intervals do not fit 24: 4 do
    settings = CollocationSettings(scheme="hermite_simpson")
    res = solve_on_frames(fs, settings)
    assert res.success, res.status
    m = fs.n_muscles
    a, e = res.activation[:, :m], res.excitation
    r = _rate(e, a, settings.tau_activation_s, settings.tau_deactivation_s)
    big_h = (fs.t_s[2::2] - fs.t_s[:-2:2])[:, None]
    assert np.abs(a[2::2] - a[:-2:2] - big_h / 6 * (r[:-2:2] + 4 * r[1::2] + r[2::2])).max() <= 1e-8
    assert np.abs(a[1::2] - 0.5 * (a[:-2:2] + a[2::2]) - big_h / 8 * (r[:-2:2] - r[2::2])).max() <= 1e-8
    # Simpson's weights integrate a cubic exactly; the static limit is each frame's optimum again
    w = node_weights(fs.t_s, "hermite_simpson")
    assert w @ fs.t_s ** 3 == pytest.approx((fs.t_s[-1] ** 4 - fs.t_s[0] ** 4) / 4, rel=1e-12)
    static = solve_on_frames(fs, CollocationSettings(scheme="hermite_simpson", activation_dynamics=False, tol=1e-10))
    exact, _, _, _ = solve_dual(fs.A, fs.b, fs.ub, p=2.0, lb=fs.lb, compiled=False)
    assert np.abs(static.sigma_Ncm2 - exact).max() <= 1e-6 * np.abs(exact).max()
    uneven = _frames(count=5, t_s=np.array([0.0, 0.01, 0.02, 0.03, 0.05]))
    assert "halfway" in hermite_simpson_points(uneven.t_s, 2)
    printed = np.round(np.arange(121) / 120.0, 8)  # 120 Hz times as a file prints them (8 decimals)
    assert hermite_simpson_points(printed, 100).size == 121


def test_mocos_excitation_objective():
    """MocoInverse's objective: without activation dynamics it is the activation criterion sum (sigma/ub)^2 +
    sum control^2 (the suite's SO criterion with physiology: solve_dual with weights 1/ub^2); with them the
    initial activation equals the initial excitation and the objective is what the numpy quadrature of the
    answer's excitations and controls gives."""
    from problems.arm.model_data import load_model_data

    fs = _bounded_actuators()
    m, sigma_max = fs.n_muscles, load_model_data().max_stress_Ncm2
    weights = np.concatenate([1.0 / fs.ub[:, :m] ** 2, np.full((fs.n_frames, fs.A.shape[2] - m), sigma_max ** -2.0)],
                             axis=1)
    exact, _, _, conv = solve_dual(fs.A, fs.b, fs.ub, p=2.0, lb=fs.lb, compiled=False, weights=weights)
    assert conv.all()
    static = solve_on_frames(fs, CollocationSettings(objective="excitation", activation_dynamics=False, tol=1e-10))
    assert static.success

    def cost(sigma):
        return (weights * sigma ** 2).sum(axis=1)

    assert (cost(static.sigma_Ncm2) - cost(exact) <= 1e-8 * cost(exact).max()).all()  # each frame's optimum
    # (stresses to 1e-4 of the peak: an interior point stays ~1e-4 inside a bound of width 6e-4 that binds)
    assert np.abs(static.sigma_Ncm2 - exact).max() <= 1e-4 * np.abs(exact).max()
    res = solve_on_frames(fs, CollocationSettings(objective="excitation", activation_smoothing=0.1))
    assert res.success, res.status
    a, e, controls = res.activation[:, :m], res.excitation, res.sigma_Ncm2[:, m:] / sigma_max
    assert np.abs(a[0] - e[0]).max() <= 1e-9
    integrand = (e ** 2).sum(axis=1) + (controls ** 2).sum(axis=1)
    assert res.info["objective"] == pytest.approx(float(np.trapezoid(integrand, fs.t_s)), rel=1e-10)
    with pytest.raises(ValueError, match="unknown objective"):
        CollocationSettings(objective="energy")


def test_the_switch_smoothing_is_the_settings():
    """b = 0.1 (OpenSim's DeGrooteFregly2016Muscle default) gives another rate than b = 10: the defects hold
    with the rate written out with that b, and not with the other."""
    fs = _frames(count=12, dt_s=0.002)
    settings = CollocationSettings(activation_smoothing=0.1, tau_activation_s=0.03, tau_deactivation_s=0.1)
    res = solve_on_frames(fs, settings)
    assert res.success
    m, h = fs.n_muscles, np.diff(fs.t_s)[:, None]
    a, e = res.activation[:, :m], res.excitation

    def defect(b):
        f = 0.5 * np.tanh(b * (e - a))
        z = 0.5 + 1.5 * a
        r = ((f + 0.5) / (0.03 * z) + (0.5 - f) * z / 0.1) * (e - a)
        return np.abs(a[1:] - a[:-1] - h / 2 * (r[1:] + r[:-1])).max()

    assert defect(0.1) <= 1e-8 < defect(10.0)


def test_beside_mocoinverse_on_its_own_problem_our_collocation_gives_its_objective(tmp_path):
    """MocoInverse on OpenSim's arm26 (converged to 1e-6, 1 N m reserves whose controls are in its objective)
    and our Hermite-Simpson collocation with Moco's objective on the frames Moco faced (its processed model
    at its mesh points and midpoints, its muscles' activation dynamics): the objectives agree to 1e-4
    relative and the muscle forces to 1e-3 of the peak."""
    from problems.files.shared_data import WHERE, shared_root
    from problems.opensim import tool as opensim_tool

    if not opensim_tool.available():
        pytest.skip("OpenSim is not installed (pip install opensim): MocoInverse is OpenSim's")
    arm26 = shared_root() / "opensim-models" / "arm26"
    if not (arm26 / "arm26.osim").is_file():
        pytest.skip(f"OpenSim's arm26 example is not at {arm26} " + WHERE)
    import pandas as pd

    from bench.cli import main

    assert main(["run", "--osim", str(arm26 / "arm26.osim"), "--motion", str(arm26 / "arm26_InverseKinematics.mot"),
                 "--lowpass-hz", "6", "--no-plots", "--solver", "moco_inverse", "--set", "opensim.moco_tolerance=1e-6",
                 "--set", "opensim.moco_reserves_Nm=1", "--out", str(tmp_path / "m")]) == 0
    row = pd.read_csv(tmp_path / "m" / "summary.csv").iloc[0]
    assert row["status"] == "ok", row["message"]
    assert row["dc_same_status"] == "Solve_Succeeded"
    assert abs(row["dc_same_objective_rel"]) <= 1e-4
    assert row["dc_same_force_diff_of_peak"] <= 1e-3
    assert np.isfinite(row["dc_same_time_ratio"]) and row["dc_same_time_ratio"] > 0


def test_the_comparison_with_moco_says_why_it_did_not_run():
    from solvers.opensim.moco_inverse import same_problem_collocation

    fs = _frames(count=5)
    sigma = np.zeros((5, fs.A.shape[2]))
    pcsa = np.ones(fs.n_muscles)
    run = {"objective": 1.0, "wall_s": 1.0, "reserves_weight": 1.0,
           "activation_dynamics": {"tau_activation_s": [0.015, 0.02], "tau_deactivation_s": [0.06],
                                   "smoothing": [0.1], "ignored": False}}
    assert "activation dynamics differ" in same_problem_collocation(fs, sigma, pcsa, run)["dc_same_status"]
    run["activation_dynamics"]["tau_activation_s"] = [0.015]
    assert "weighs its reserves" in same_problem_collocation(fs, sigma, pcsa, {**run, "reserves_weight": 10.0}
                                                             )["dc_same_status"]
    assert "not a Hermite-Simpson mesh" in same_problem_collocation(fs.take([0, 1, 2, 3]), sigma[:4], pcsa, run
                                                                    )["dc_same_status"]
    assert "max_control" in same_problem_collocation(fs, sigma, pcsa, run, np.full(fs.n_muscles, 0.9)
                                                     )["dc_same_status"]
    done = same_problem_collocation(fs, sigma, pcsa, {**run, "success": True})
    assert done["dc_same_status"] == "Solve_Succeeded" and np.isfinite(done["dc_same_objective_rel"])
    unconverged = same_problem_collocation(fs, sigma, pcsa, {**run, "success": False})["dc_same_status"]
    assert unconverged.startswith("Solve_Succeeded") and "Moco did not converge" in unconverged

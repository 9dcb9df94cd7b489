"""Problems from OpenSim files (problems.opensim.problem): built by OpenSim, checked on our own arm
against the native frames, and on OpenSim's arm26 against OpenSim's own Static Optimization.

arm26 is reference data in ../shared/opensim-models/ (never copied into the project): the tests
that need it skip, saying why, where it is absent."""

import re
from pathlib import Path

import numpy as np
import pytest

from bench.cli import main
from bench.harness.scoring import certify_run
from bench.harness.settings import default_settings
from problems.arm.osim_export import write_osim
from problems.errors import UsageError
from problems.files.shared_data import WHERE, shared_root
from problems.opensim import tool as opensim_tool
from problems.opensim.problem import OsimProblem, OsimSource, build_terms, frames_from_terms, terms_at_states
from solvers.registry import get_method

pytestmark = pytest.mark.skipif(not opensim_tool.available(), reason="OpenSim is not installed (pip install opensim)")

ARM26 = shared_root() / "opensim-models" / "arm26"
needs_arm26 = pytest.mark.skipif(
    not (ARM26 / "arm26.osim").is_file(),
    reason=f"OpenSim's arm26 example is not at {ARM26} " + WHERE)


@pytest.fixture(scope="module")
def arm26():
    source = OsimSource.make(ARM26 / "arm26.osim", ARM26 / "arm26_InverseKinematics.mot", lowpass_hz=6.0)
    return OsimProblem("arm26", source)


def test_our_arm_through_the_builder_equals_the_native_frames(tmp_path, salute, salute_frames):
    """Our exported arm (path actuators, min_control 0) evaluated by the OpenSim builder at the
    native frames' states: M, b, moment arms and bounds equal ours to 1e-8 relative."""
    data = salute.model.data
    write_osim(data, tmp_path / "arm30.osim", "path_actuators")
    fs = salute_frames
    pick = np.arange(0, fs.n_frames, 25)
    terms = terms_at_states(tmp_path / "arm30.osim", fs.t_s[pick], fs.q_rad[pick], fs.qd_rad_s[pick],
                            fs.qdd_rad_s2[pick], tmp_path)
    theirs, actuators = frames_from_terms(terms, data.max_stress_Ncm2)
    assert actuators == () and theirs.dofs == data.coordinates and theirs.muscles == data.muscle_names
    for name in ("M_kgm2", "bias_Nm", "R_m", "A", "b", "lb", "L_m", "Ldot_m_s"):
        ours, other = getattr(fs, name)[pick], getattr(theirs, name)
        scale = max(np.abs(ours).max(), 1e-12)
        assert np.abs(ours - other).max() <= 1e-8 * scale, name
    # the native ub is 31.39 f_L f_V cos(alpha); with physiology off it is 31.39 itself
    physiology = (fs.f_L * fs.f_V * fs.cos_alpha)[pick]
    assert np.abs(fs.ub[pick] / physiology - theirs.ub).max() <= 1e-8 * data.max_stress_Ncm2
    assert np.allclose(theirs.pcsa_cm2, data.pcsa_cm2, rtol=1e-12)


@needs_arm26
def test_arm26_frames(arm26):
    fs = arm26.frames()
    assert fs.dofs == ("r_shoulder_elev", "r_elbow_flex")
    assert fs.muscles == ("TRIlong", "TRIlat", "TRImed", "BIClong", "BICshort", "BRA")
    sigma_max = 31.39
    assert np.allclose(fs.lb, 0.01 * sigma_max) and np.allclose(fs.ub, sigma_max)  # min/max control
    assert np.allclose(fs.pcsa_cm2[0], 798.52 / sigma_max)
    # A = M^-1 R diag(pcsa): M A = R pcsa, and b = qdd - M^-1 bias
    assert np.allclose(np.einsum("fij,fjk->fik", fs.M_kgm2, fs.A), fs.R_m * fs.pcsa_cm2, atol=1e-10)
    assert np.allclose(np.einsum("fij,fj->fi", fs.M_kgm2, fs.qdd_rad_s2 - fs.b), fs.bias_Nm, atol=1e-10)
    # the elbow flexes (the motion's point) and the biceps' moment arm about it is positive
    assert np.degrees(fs.q_rad[-1, 1] - fs.q_rad[0, 1]) > 60
    assert (fs.R_m[:, 1, fs.muscles.index("BIClong")] > 0).all()
    assert (fs.R_m[:, 1, fs.muscles.index("TRIlong")] < 0).all()


@needs_arm26
def test_arm26_exact_qp_equals_opensim_static_optimization(arm26, tmp_path):
    """OpenSim SO (physiology off, converged to 1e-8) on the same files and filter against our
    exact bounded QP on the problem's frames: forces agree to 1e-3 of the peak force on the
    interior frames (the outer 10 % of the window dropped); SO's answer meets the dynamics to 1e-5."""
    settings = default_settings()
    settings = settings.with_overrides({"opensim.so_tolerance": 1e-8})
    so = get_method("opensim_so").run(arm26, "physiology_off", "open_loop", settings, tmp_path)
    qp = get_method("qp_bounded").run(arm26, "dual_newton", "open_loop", settings, tmp_path)
    assert certify_run(qp)["passed"].all()
    # SO meets the dynamics to IPOPT's constraint tolerance (~2e-6 rad/s^2 here), not always our 1e-6
    assert np.nanmax(certify_run(so)["residual"]) < 1e-5
    idx = np.searchsorted(qp.faced.t_s, so.faced.t_s - 1e-9)
    assert np.abs(qp.faced.t_s[idx] - so.faced.t_s).max() < 1e-6
    pcsa = arm26.frames().pcsa_cm2
    f_qp, f_so = qp.answer.sigma_Ncm2[idx] * pcsa, so.answer.sigma_Ncm2 * pcsa
    k = len(idx) // 10
    interior = slice(k, len(idx) - k)
    peak = np.abs(f_qp).max()
    assert np.abs(f_qp - f_so)[interior].max() <= 1e-3 * peak


@needs_arm26
def test_arm26_through_the_harness(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["run", "--osim", str(ARM26 / "arm26.osim"), "--motion", str(ARM26 / "arm26_InverseKinematics.mot"),
                 "--lowpass-hz", "6", "--solver", "pinv", "--out", str(out)])
    assert code == 0
    import pandas as pd

    row = pd.read_csv(out / "summary.csv").iloc[0]
    from problems.protocol import CAPABILITIES, ZERO_LOWER_BOUNDS

    # the one skip rule: its row names what the problem lacks (min_control > 0: lb != 0)
    assert row["problem"] == "arm26" and row["status"] == "skipped"
    assert CAPABILITIES[ZERO_LOWER_BOUNDS] in row["message"]
    code = main(["run", "--osim", str(ARM26 / "arm26.osim"), "--motion", str(ARM26 / "arm26_InverseKinematics.mot"),
                 "--lowpass-hz", "6", "--solver", "qp_bounded", "--mode", "tracking", "--out", str(tmp_path / "t")])
    row = pd.read_csv(tmp_path / "t" / "summary.csv").iloc[0]
    assert row["status"] == "skipped" and "needs our equations of its model" in row["message"]


@needs_arm26
def test_frames_are_cached_by_content(tmp_path, monkeypatch):
    monkeypatch.setenv("REDUNDANCY_BENCH_CACHE", str(tmp_path / "cache"))
    motion = tmp_path / "ik.mot"
    motion.write_bytes((ARM26 / "arm26_InverseKinematics.mot").read_bytes())
    source = OsimSource.make(ARM26 / "arm26.osim", motion)
    first = build_terms(source)
    assert len(list((tmp_path / "cache" / "osim_frames").glob("*.npz"))) == 1
    again = build_terms(source)
    assert all(np.array_equal(first[k], again[k]) for k in first if k != "build_s_per_frame")
    # an edited motion is another problem
    text = motion.read_text().replace("-0.05440752", "-0.05440000")
    motion.write_text(text)
    assert OsimSource.make(ARM26 / "arm26.osim", motion).digest != source.digest


def _write_mot(path: Path, columns: list[str], rows: np.ndarray) -> Path:
    header = (f"Coordinates\nversion=1\nnRows={len(rows)}\nnColumns={len(columns) + 1}\ninDegrees=yes\nendheader\n"
              + "\t".join(["time", *columns]) + "\n")
    path.write_text(header + "".join("\t".join(f"{v:.8f}" for v in r) + "\n" for r in rows))
    return path


@needs_arm26
@pytest.mark.parametrize("case", ["extra_column", "window", "no_muscles", "missing_file", "nan"])
def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys, case):
    t = np.linspace(0, 1, 61)
    model, motion, extra = ARM26 / "arm26.osim", ARM26 / "arm26_InverseKinematics.mot", []
    if case == "extra_column":
        motion = _write_mot(tmp_path / "m.mot", ["r_shoulder_elev", "r_elbow_flex", "wrist"],
                            np.c_[t, 10 * t, 90 * t, t])
        expect = ["m.mot", "wrist", "name no coordinate"]
    elif case == "window":
        extra = ["--start", "0.5", "--end", "3.0"]
        expect = ["arm26_InverseKinematics.mot", "window [0.5, 3] s is not inside the motion"]
    elif case == "no_muscles":
        text = (ARM26 / "arm26.osim").read_text()
        start, end = text.index("<ForceSet"), text.index("</ForceSet>") + len("</ForceSet>")
        model = tmp_path / "bare.osim"
        model.write_text(text[:start] + '<ForceSet name="forceset"><objects /></ForceSet>' + text[end:])
        expect = ["bare.osim", "no muscles"]
    elif case == "missing_file":
        motion = tmp_path / "nowhere.mot"
        expect = ["nowhere.mot", "no such motion file"]
    else:
        rows = np.c_[t, 10 * t, 90 * t]
        rows[20, 2] = np.nan
        motion = _write_mot(tmp_path / "m.mot", ["r_shoulder_elev", "r_elbow_flex"], rows)
        expect = ["m.mot", "not finite", "r_elbow_flex"]
    out = tmp_path / "out"
    code = main(["run", "--osim", str(model), "--motion", str(motion), "--solver", "qp_bounded", "--out", str(out),
                 *extra])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1, err
    for text in expect:
        assert text in err
    assert not out.exists()


@needs_arm26
def test_a_free_coordinate_without_a_column_is_held_at_its_default_with_a_note(tmp_path, capsys):
    """OpenSim's tools take a coordinate the motion lacks at the model's default value; so do we,
    saying so in one line (a column naming no coordinate is still refused)."""
    t = np.linspace(0, 1, 61)
    motion = _write_mot(tmp_path / "m.mot", ["r_shoulder_elev"], np.c_[t, 10 * t])
    problem = OsimProblem("m", OsimSource.make(ARM26 / "arm26.osim", motion))
    fs = problem.frames()
    elbow = fs.dofs.index("r_elbow_flex")
    assert np.allclose(fs.q_rad[:, elbow], fs.q_rad[0, elbow]) and np.allclose(fs.qd_rad_s[:, elbow], 0.0)
    (note,) = problem.warnings()
    assert "no column for free coordinate(s) r_elbow_flex" in note and "default value" in note


def test_a_name_of_a_built_in_problem_is_refused(tmp_path):
    model, motion = tmp_path / "salute.osim", tmp_path / "m.mot"
    model.write_text("<OpenSimDocument />")
    motion.write_text("")
    from argparse import Namespace

    from bench.options import file_problems

    args = Namespace(osim=str(model), motion=str(motion), lowpass_hz=None, start=None, end=None, name=None,
                     min_control=None, external_loads=None, actuators=None, physiology=False)
    with pytest.raises(UsageError, match="built-in problem"):
        file_problems(args)


@needs_arm26
def test_min_control_zero_lets_the_pseudoinverse_run(tmp_path):
    import pandas as pd

    out = tmp_path / "floor0"
    args = ["--osim", str(ARM26 / "arm26.osim"), "--motion", str(ARM26 / "arm26_InverseKinematics.mot"),
            "--lowpass-hz", "6", "--min-control", "0", "--out", str(out)]
    assert main(["run", *args, "--solver", "pinv"]) == 0
    row = pd.read_csv(out / "summary.csv").iloc[0]
    assert row["status"] == "ok" and row["frames_solved"] == row["frames"]
    # its cost is never below the exact optimum's by more than its certificate's slack
    assert row["gap_p2_pct"] > -0.01


GAIT = shared_root() / "opensim-models" / "gait10dof18musc"
needs_gait = pytest.mark.skipif(
    not (GAIT / "subject01.osim").is_file(),
    reason=f"OpenSim's gait10dof18musc example is not at {GAIT} " + WHERE)


def _gait(**extra) -> OsimSource:
    return OsimSource.make(GAIT / "subject01.osim", GAIT / "subject01_walk_IK.mot", lowpass_hz=6.0, start_s=0.6,
                           end_s=1.8, **extra)


@needs_gait
def test_gait_bias_equals_opensim_inverse_dynamics(tmp_path):
    """With muscles excluded, the generalized forces the motion needs (M qdd - bias, qdd from the
    coordinates' own spline as the tool uses) equal OpenSim's InverseDynamicsTool on the same
    files and filter; without the ground reactions they would be hundreds of newtons off."""
    from problems.opensim.io import read_storage

    source = _gait(external_loads=GAIT / "subject01_walk_grf.xml")
    terms = build_terms(source)
    opensim_tool.run("id", "--model", source.model, "--motion", source.motion, "--lowpass-hz", "6",
                     f"--t0={float(terms['t'][0])!r}", f"--t1={float(terms['t'][-1])!r}",
                     "--external-loads", source.external_loads, "--out", str(tmp_path))
    _, labels, t, tau = read_storage(tmp_path / "inverse_dynamics.sto")
    dofs = [str(d) for d in terms["dofs"]]
    tau = tau[:, [next(i for i, label in enumerate(labels) if label.rsplit("_", 1)[0] == d) for d in dofs]]
    assert t.shape == terms["t"].shape and np.abs(t - terms["t"]).max() < 1e-9
    needed = np.einsum("fij,fj->fi", terms["M"], terms["qdd_of_q_spline"]) - terms["bias"]
    assert np.abs(needed - tau).max() <= 1e-7 * np.abs(tau).max()
    bare = build_terms(_gait())
    without = np.einsum("fij,fj->fi", bare["M"], bare["qdd_of_q_spline"]) - bare["bias"]
    assert np.abs(without - tau).max() > 100.0


@needs_gait
def test_gait_exact_qp_against_static_optimization(tmp_path):
    """gait10dof18musc walking 0.6-1.8 s with its ground reactions and reserve/residual actuators
    (point, torque and coordinate actuators, unbounded controls): OpenSim SO (physiology off, 1e-8)
    never beats the exact optimum, and where it reaches it (cost within 1e-6) the muscle and
    actuator forces agree to 1e-3 of their peaks, on nearly every interior frame."""
    problem = OsimProblem("gait", _gait(external_loads=GAIT / "subject01_walk_grf.xml",
                                        actuators=GAIT / "gait10dof_Reserve_Actuators.xml"))
    fs = problem.frames()
    assert fs.actuator_units[:3] == ("N", "N", "Nm") and len(fs.actuators) == 10
    settings = default_settings()
    settings = settings.with_overrides({"opensim.so_tolerance": 1e-8})
    so = get_method("opensim_so").run(problem, "physiology_off", "open_loop", settings, tmp_path)
    qp = get_method("qp_bounded").run(problem, "quadprog", "open_loop", settings, tmp_path)
    assert certify_run(qp)["passed"].all()
    idx = np.searchsorted(qp.faced.t_s, so.faced.t_s - 1e-9)
    m = fs.n_muscles
    cost_qp, cost_so = (qp.answer.sigma_Ncm2[idx] ** 2).sum(1), (so.answer.sigma_Ncm2 ** 2).sum(1)
    # SO meets the dynamics to ~1e-4 relative, so its cost may dip below the optimum by about that
    assert (cost_so >= cost_qp * (1 - 1e-6)).all()
    reached = cost_so <= cost_qp * (1 + 1e-6)
    k = len(idx) // 10
    interior = np.zeros(len(idx), bool)
    interior[k:len(idx) - k] = True
    assert reached[interior].mean() >= 0.9
    f_qp, f_so = qp.answer.sigma_Ncm2[idx, :m] * fs.pcsa_cm2, so.answer.sigma_Ncm2[:, :m] * fs.pcsa_cm2
    use = interior & reached
    assert np.abs(f_qp - f_so)[use].max() <= 1e-3 * np.abs(f_qp).max()
    a_qp, a_so = qp.actuator_force[idx], so.actuator_force
    assert np.abs(a_qp - a_so)[use].max() <= 1e-3 * np.abs(a_qp).max()


@needs_gait
@pytest.mark.parametrize("case", ["missing_data", "bad_actuator"])
def test_gait_bad_input_is_one_line(tmp_path, capsys, case):
    extra = []
    if case == "missing_data":
        xml = tmp_path / "grf.xml"
        xml.write_text((GAIT / "subject01_walk_grf.xml").read_text())  # its data file is not beside it
        extra = ["--external-loads", str(xml)]
        expect = ["grf.xml", "subject01_walk_grf.mot", "neither"]
    else:
        text = (GAIT / "gait10dof_Reserve_Actuators.xml").read_text()
        xml = tmp_path / "reserves.xml"
        xml.write_text(text.replace("<coordinate>knee_angle_r</coordinate>", "<coordinate>knee_angle_x</coordinate>"))
        extra = ["--actuators", str(xml)]
        expect = ["reserves.xml", "knee_angle_r_reserve", "knee_angle_x"]
    out = tmp_path / "out"
    code = main(["run", "--osim", str(GAIT / "subject01.osim"), "--motion", str(GAIT / "subject01_walk_IK.mot"),
                 "--solver", "qp_bounded", "--out", str(out), *extra])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    for text in expect:
        assert text in err
    assert not out.exists()


@needs_arm26
def test_arm26_physiology_on_bounds_are_opensim_s(tmp_path):
    """Physiology on: SO minimises sum a^2 with F = a F_active(l, v) from the muscles' own curves.
    With our physiology-on bounds ub = F_active / pcsa, that is min sum y^2 over y = sigma / ub on
    the frames A diag(ub): our exact QP there gives SO's activations (to 1e-3 of the largest)."""
    from solvers.kernels.qp import QPSolver

    source = OsimSource.make(ARM26 / "arm26.osim", ARM26 / "arm26_InverseKinematics.mot", lowpass_hz=6.0,
                             physiology=True)
    problem = OsimProblem("arm26_physiology", source)
    fs = problem.frames()
    off = OsimProblem("arm26", OsimSource.make(source.model, source.motion, lowpass_hz=6.0)).frames()
    ratio = fs.ub / off.ub  # f_L f_V cos(alpha): below 1 mostly, above 1 when lengthening
    assert 0.2 < ratio.min() < 0.95 and ratio.max() < 1.8
    settings = default_settings()
    settings = settings.with_overrides({"opensim.so_tolerance": 1e-8})
    so = get_method("opensim_so").run(problem, "physiology_on", "open_loop", settings, tmp_path)
    scaled = QPSolver(bounded=True, backend="quadprog").solve_frames(
        fs.A * fs.ub[:, None, :], fs.b, fs.lb / fs.ub, np.ones_like(fs.ub))
    idx = np.searchsorted(fs.t_s, so.faced.t_s - 1e-9)
    a_so = so.answer.sigma_Ncm2 / fs.ub[idx]
    k = len(idx) // 10
    interior = slice(k, len(idx) - k)
    assert np.abs(scaled.sigma_Ncm2[idx] - a_so)[interior].max() <= 1e-3 * np.abs(a_so).max()


def _arm26_toml(path: Path, **extra) -> Path:
    lines = ["[[problem]]", 'name = "elbow"', f'model = "{ARM26 / "arm26.osim"}"',
             f'motion = "{ARM26 / "arm26_InverseKinematics.mot"}"', "lowpass_hz = 6.0"]
    lines += [f"{k} = {v}" for k, v in extra.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


@needs_arm26
def test_problem_file_declares_the_same_problem_as_the_command_line(tmp_path):
    from problems.files import problem_file

    files = problem_file.read(_arm26_toml(tmp_path / "p.toml"))
    cli = OsimSource.make(ARM26 / "arm26.osim", ARM26 / "arm26_InverseKinematics.mot", lowpass_hz=6.0)
    assert list(files) == ["elbow"] and files["elbow"]["digest"] == cli.digest
    # paths are relative to the file
    (tmp_path / "m").mkdir()
    for name in ("arm26.osim", "arm26_InverseKinematics.mot"):
        (tmp_path / "m" / name).write_bytes((ARM26 / name).read_bytes())
    rel = tmp_path / "rel.toml"
    rel.write_text('[[problem]]\nmodel = "m/arm26.osim"\nmotion = "m/arm26_InverseKinematics.mot"\n')
    assert problem_file.read(rel)["arm26"]["model"] == str((tmp_path / "m" / "arm26.osim").resolve())


@needs_arm26
@pytest.mark.parametrize("extra, words", [({"filter": 6}, "unknown key(s) filter"),
                                          ({"lowpass_hz": '"six"'}, "'lowpass_hz' has the wrong type"),
                                          ({"name": '"salute"'}, "built-in problem")])
def test_problem_file_mistakes_are_named(tmp_path, extra, words):
    from problems.files import problem_file

    path = tmp_path / "p.toml"
    text = _arm26_toml(path).read_text()
    if "name" in extra:
        text = text.replace('name = "elbow"', f"name = {extra.pop('name')}")
    if "lowpass_hz" in extra:
        text = text.replace("lowpass_hz = 6.0", f"lowpass_hz = {extra.pop('lowpass_hz')}")
    path.write_text(text + "".join(f"{k} = {v}\n" for k, v in extra.items()))
    from problems.registry import problem_names

    with pytest.raises(UsageError, match=re.escape(words)):
        problem_file.read(path, reserved=problem_names())  # as --problem-file and sweep specs read it


@needs_arm26
def test_a_sweep_over_a_problem_file(tmp_path):
    """A sweep spec names problem files; its cases run on the Dask engine like any other."""
    import pandas as pd

    _arm26_toml(tmp_path / "elbow.toml", min_control=0.0)
    spec = tmp_path / "spec.toml"
    spec.write_text('[sweep]\nproblem_files = ["elbow.toml"]\n\n[[methods]]\nmethod = "pinv"\n\n'
                    '[[methods]]\nmethod = "qp_bounded"\n\n[grid]\n"pinv.Z" = [10.0, 1000.0]\n')
    out = tmp_path / "out"
    assert main(["sweep", str(spec), "--jobs", "1", "--out", str(out)]) == 0
    summary = pd.read_csv(out / "summary.csv")
    assert set(summary["problem"]) == {"elbow"} and len(summary) == 3
    assert (summary["status"] == "ok").all()


@needs_gait
def test_frame_step_keeps_the_frames_where_so_step_interval_puts_them(tmp_path):
    """Every 4th sample (SO's step_interval 4; 151 rows padded by 75 for the filter, so SO's steps
    are not every 4th sample of the file): each frame is the full problem's frame at that time (the
    splines are of every sample), at SO's own times (the SO row runs and is certified)."""
    loads = {"external_loads": GAIT / "subject01_walk_grf.xml", "actuators": GAIT / "gait10dof_Reserve_Actuators.xml"}
    full = build_terms(_gait(**loads))
    source = _gait(**loads, frame_step=4)
    step = build_terms(source)
    idx = np.searchsorted(full["t"], step["t"] - 1e-9)
    assert np.abs(full["t"][idx] - step["t"]).max() < 1e-12 and 18 <= step["t"].size <= 20
    for key in ("M", "bias", "R", "qdd", "actuator_gen_force"):
        assert np.array_equal(full[key][idx], step[key]), key
    problem = OsimProblem("gait_step", source)
    settings = default_settings().with_overrides({"opensim.so_tolerance": 1e-8})
    so = get_method("opensim_so").run(problem, "physiology_off", "open_loop", settings, tmp_path)
    assert np.abs(so.faced.t_s - step["t"]).max() < 1e-6
    assert certify_run(so)["passed"].mean() >= 0.8


def _moco_on_files(problem, tmp_path):
    settings = default_settings()
    work = tmp_path / "opensim" / f"{problem.name}_moco_inverse_degroote_fregly"
    run = get_method("moco_inverse").run(problem, "degroote_fregly", "trajectory", settings, work)
    return run, work


@needs_arm26
def test_moco_inverse_on_files_is_certified_on_the_model_it_used(tmp_path):
    """MocoInverse on arm26 (its own model, motion and filter): the frames are the processed model's
    (DeGrooteFregly2016, rigid tendon) at Moco's kinematics; with Moco's own tendon forces every
    node meets them.  Each muscle's force is affine in its activation as the frames take it:
    force = a * capacity + force at a = 0 (the capacity the bounds use), to 1e-6 of the peak."""
    from problems.opensim.io import read_storage

    problem = OsimProblem("arm26", OsimSource.make(ARM26 / "arm26.osim", ARM26 / "arm26_InverseKinematics.mot",
                                                   lowpass_hz=6.0))
    run, work = _moco_on_files(problem, tmp_path)
    assert (work / "processed.osim").is_file() and "DeGrooteFregly2016Muscle" in (work / "processed.osim").read_text()
    assert run.answer.converged and certify_run(run)["passed"].all()
    terms = np.load(work / "terms.npz")
    _, labels, _, solution = read_storage(work / "moco_inverse_solution.sto")
    _, flabels, _, forces = read_storage(work / "moco_forces.sto")
    names = [str(m) for m in terms["muscles"]]
    act = solution[:, [labels.index(f"/forceset/{m}/activation") for m in names]]
    force = forces[:, [flabels.index(f"/forceset/{m}|tendon_force") for m in names]]
    model = act * terms["active_force_N"] + terms["tendon_force_at_zero_N"]
    assert np.abs(model - force).max() <= 1e-6 * np.abs(force).max()


@needs_gait
def test_moco_inverse_on_gait_with_reserves_is_certified_and_reports_them(tmp_path):
    """gait10dof18musc with its ground reactions and reserve/residual actuators (no reserves of
    our own): certified on every node, its actuators declared (their forces reported), over the
    problem's window."""
    problem = OsimProblem("gait", _gait(external_loads=GAIT / "subject01_walk_grf.xml",
                                        actuators=GAIT / "gait10dof_Reserve_Actuators.xml"))
    run, _ = _moco_on_files(problem, tmp_path)
    assert certify_run(run)["passed"].all()
    assert len(run.faced.actuators) == 10 and np.isfinite(run.actuator_force).all()
    assert np.abs(run.faced.t_s[[0, -1]] - problem.frames().t_s[[0, -1]]).max() < 1e-6


@needs_arm26
def test_physiology_on_gives_the_physiology_on_so_row_without_naming_the_backend(tmp_path, capsys):
    """issue 44: `--physiology --solver opensim_so` had given a skipped row until `--backend physiology_on`
    was added; the default backend follows the problem."""
    import pandas as pd

    from bench.cli import main

    out = tmp_path / "so"
    code = main(["run", "--osim", str(ARM26 / "arm26.osim"), "--motion", str(ARM26 / "arm26_InverseKinematics.mot"),
                 "--physiology", "--solver", "opensim_so", "--out", str(out), "--no-plots"])
    row = pd.read_csv(out / "summary.csv").iloc[0]
    assert code in (0, 1) and row["backend"] == "physiology_on" and row["status"] != "skipped", row["message"]


JOINT_REACTION = r"""
import sys
import opensim as osim
model_path, motion, forces, out, t0, t1 = sys.argv[1:7]
osim.Logger.setLevelString("error")
analysis = ("<JointReaction name='JointReaction'><on>true</on>"
            f"<start_time>{t0}</start_time><end_time>{t1}</end_time><step_interval>1</step_interval>"
            f"<in_degrees>true</in_degrees><forces_file>{forces}</forces_file><joint_names>r_elbow</joint_names>"
            "<apply_on_bodies>child</apply_on_bodies><express_in_frame>ground</express_in_frame></JointReaction>")
setup = ("<?xml version='1.0' encoding='UTF-8' ?><OpenSimDocument Version='40000'><AnalyzeTool name='jr'>"
         f"<model_file>{model_path}</model_file><results_directory>{out}</results_directory>"
         f"<initial_time>{t0}</initial_time><final_time>{t1}</final_time>"
         f"<AnalysisSet name='Analyses'><objects>{analysis}</objects></AnalysisSet>"
         f"<coordinates_file>{motion}</coordinates_file>"
         "<lowpass_cutoff_frequency_for_coordinates>6</lowpass_cutoff_frequency_for_coordinates>"
         "</AnalyzeTool></OpenSimDocument>")
path = out + "_setup.xml"
open(path, "w").write(setup)
osim.AnalyzeTool(path).run()
"""


def _elbow_reaction(tmp_path, forces: Path, name: str, t0: float, t1: float):
    import subprocess
    import sys

    from problems.opensim.io import read_storage

    out = tmp_path / f"jr_{name}"
    subprocess.run([sys.executable, "-c", JOINT_REACTION, str(ARM26 / "arm26.osim"),
                    str(ARM26 / "arm26_InverseKinematics.mot"), str(forces), str(out), repr(t0), repr(t1)],
                   check=True, capture_output=True)
    _, labels, t, data = read_storage(next(out.glob("*JointReaction_ReactionLoads.sto")))
    cols = [labels.index(f"r_elbow_on_r_ulna_radius_hand_in_ground_f{a}") for a in "xyz"]
    return t, data[:, cols]


@needs_arm26
def test_every_rows_force_file_is_read_by_opensims_joint_reaction(tmp_path):
    """issue 44 §3 (and #40's joint loads): `--csv` writes every row's forces in OpenSim's
    StaticOptimization_force.sto layout (muscle forces in N under the model's own names); OpenSim's
    JointReaction analysis reads ours, and the elbow's reaction from our exact p = 2 forces equals the one from
    OpenSim SO's own force file (physiology off, converged to 1e-8: the same optimum) to 1 % of its peak."""
    import tarfile

    import pandas as pd

    from bench.cli import main

    out = tmp_path / "run"
    problem = _arm26_toml(tmp_path / "p.toml")
    for solver in ("qp_bounded", "opensim_so"):
        assert main(["run", "--problem-file", str(problem), "--solver", solver, "--csv", "--out", str(out / solver),
                     "--no-plots", "--set", "opensim.so_tolerance=1e-8"] if solver == "opensim_so" else
                    ["run", "--problem-file", str(problem), "--solver", solver, "--csv", "--out", str(out / solver),
                     "--no-plots"]) in (0, 1)
    ours = next((out / "qp_bounded" / "sto").glob("*_force.sto"))
    assert next((out / "opensim_so" / "sto").glob("*_force.sto"))  # the SO row has one too
    archive = next((out / "opensim_so" / "opensim").glob("*.tar.xz"))
    with tarfile.open(archive) as tar:
        member = next(m for m in tar.getmembers() if m.name.endswith("StaticOptimization_force.sto"))
        (tmp_path / "so_force.sto").write_bytes(tar.extractfile(member).read())
    rows = pd.read_csv(out / "qp_bounded" / "summary.csv")
    assert rows["status"][0] == "ok"
    t0, t1 = 0.1, 0.9
    t_ours, f_ours = _elbow_reaction(tmp_path, ours, "ours", t0, t1)
    t_so, f_so = _elbow_reaction(tmp_path, tmp_path / "so_force.sto", "so", t0, t1)
    assert len(t_ours) > 10 and np.allclose(t_ours, t_so)
    peak = np.abs(f_so).max()
    assert peak > 10  # N: the elbow carries the forearm and the muscles
    assert np.abs(f_ours - f_so).max() <= 0.01 * peak


@needs_arm26
def test_a_run_made_by_an_earlier_frame_builder_is_of_the_same_files(tmp_path):
    """review: the problem's digest also covers the frame builder's version, which moves; --rescore had
    called every earlier run on OpenSim files 'changed'.  A digest made under an earlier version of the
    same files is the same files; a changed file is still seen."""
    from problems.opensim.problem import BUILDER_VERSION
    from problems.registry import changed_since

    model = tmp_path / "arm26.osim"
    model.write_bytes((ARM26 / "arm26.osim").read_bytes())
    source = OsimSource.make(model, ARM26 / "arm26_InverseKinematics.mot", lowpass_hz=6.0)
    entry = source.as_dict()
    fields = {k: v for k, v in entry.items() if k != "digest"}
    assert changed_since("arm26", entry) is None
    older = {**entry, "digest": OsimSource.digest_of(fields, BUILDER_VERSION - 1)}
    assert older["digest"] != entry["digest"] and changed_since("arm26", older) is None
    model.write_bytes(model.read_bytes().replace(b"<max_isometric_force>", b"<max_isometric_force>1", 1))
    assert "changed since the run" in changed_since("arm26", older)


def _judged(salute_frames, scale_b: np.ndarray):
    from dataclasses import replace
    from types import SimpleNamespace

    from problems.opensim.problem import judge_start

    head = salute_frames.take(np.arange(len(scale_b)))
    frames = replace(head, b=head.b * scale_b[:, None])
    q = frames.q_rad
    terms = {"dofs": np.array(frames.dofs), "q": q, "range_min": q.min(axis=0) - 1, "range_max": q.max(axis=0) + 1,
             "rotational": np.ones(len(frames.dofs), bool)}
    return judge_start("m.mot", frames, SimpleNamespace(external_loads=None), terms)


def test_a_motion_infeasible_from_its_first_frames_is_refused_before_any_method_runs(salute_frames):
    """The first frames are judged (bounded least squares) before anything solves them all: every one of them
    beyond what the bounds reach is a UsageError naming the coordinates, what they need and the likely causes
    (gait2392's motion on the Rajagopal model had run 2 min 48 s before infeasible_frames (0/211)); some of
    them, one warning line; none, nothing."""
    assert _judged(salute_frames, np.ones(40)) == []
    (warning,) = _judged(salute_frames, np.where(np.arange(40) < 3, 50.0, 1.0))
    assert "3 of 17 frames judged (its first and some spread over it) are infeasible before any method runs" \
        in warning and "\n" not in warning
    with pytest.raises(UsageError, match=r"17 of 17 frames judged \(t = 0 to .*\) are infeasible, before any "
                                         r"method runs.*needs .*beyond reach.*likely: .*too fast") as err:
        _judged(salute_frames, np.full(40, 50.0))
    assert "\n" not in str(err.value) and "external loads" not in str(err.value)  # an arm: no floating base


@needs_arm26
def test_arm26_twenty_times_too_fast_is_refused_in_seconds(tmp_path, capsys):
    """arm26's motion with its time compressed 20-fold (accelerations 400 times larger): one line, exit 2,
    before any case runs."""
    lines, body = (ARM26 / "arm26_InverseKinematics.mot").read_text().splitlines(), 0
    out = []
    for line in lines:
        if body == 2 and line.strip():
            parts = line.split()
            line = "\t".join([repr(float(parts[0]) / 20), *parts[1:]])
        body = 2 if body == 1 else (1 if line.strip().lower() == "endheader" else body)
        out.append(line)
    fast = tmp_path / "fast.mot"
    fast.write_text("\n".join(out) + "\n")
    code = main(["run", "--osim", str(ARM26 / "arm26.osim"), "--motion", str(fast), "--solver", "qp_bounded",
                 "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "are infeasible, before any method runs" in err[0]
    assert "r_shoulder_elev" in err[0] or "r_elbow_flex" in err[0]
    assert not (tmp_path / "o" / "cases").exists()

"""Joint reaction loads of every row on problems from OpenSim files (problems.opensim.reactions).

The truth they are held to is OpenSim 4.6's own JointReaction analysis (AnalyzeTool, on child, in child) fed
the row's force file (``sto/<row>_force.sto``, the StaticOptimization_force.sto layout) and a states file of
the suite's own q and q' (so that OpenSim does not spline them again): equal to 1e-6 of the peak, on the
instrumented-knee patient (80 muscles, coupled patellae, 19 coordinate actuators, ground reactions) and on
OpenSim Moco's 3-D walker (its reserves from an actuator file).  The models are reference data in
../shared/opensim-models/ (never copied into the project): these tests skip, saying why, where it is absent.
"""

import json

import numpy as np
import pandas as pd
import pytest

from bench.cli import main
from problems.files.shared_data import WHERE, shared_root
from problems.opensim import tool as opensim_tool

pytestmark = pytest.mark.skipif(not opensim_tool.available(), reason="OpenSim is not installed (pip install opensim)")

MODELS = shared_root() / "opensim-models"
GC5 = MODELS / "gc5"
WALK3D = MODELS / "walk3d"
needs_gc5 = pytest.mark.skipif(not (GC5 / "GC5_FemAntev12Deg.osim").is_file(),
                               reason=f"the gc5 knee patient is not at {GC5} " + WHERE)
needs_walk3d = pytest.mark.skipif(not (WALK3D / "subject_walk_scaled.osim").is_file(),
                                  reason=f"the walk3d model is not at {WALK3D} " + WHERE)
COMPONENTS = ("fx", "fy", "fz", "mx", "my", "mz", "px", "py", "pz")


def _against_joint_reaction(out, source, tmp_path):
    """The row's reactions (frames.csv) and OpenSim's JointReaction on the row's force file and the problem's
    states (the row's frames are the problem's): their largest difference over the peak, per joint."""
    from problems.opensim.io import read_storage
    from problems.opensim.problem import build_terms

    row = pd.read_csv(out / "summary.csv").iloc[0]
    assert row["status"] == "ok", row["message"]
    per_joint = json.loads(row["joint_loads"])
    frames = pd.read_csv(out / "frames.csv")
    forces = next(p for p in (out / "sto").glob("*_force.sto") if not p.name.endswith("_actuator_force.sto"))
    terms = build_terms(source)
    states = tmp_path / "states.npz"
    np.savez(states, t=terms["t"], q=terms["q"], qd=terms["qd"], dofs=terms["dofs"])
    args = ["joint_reaction", "--model", source.model, "--states", str(states), "--forces", str(forces),
            "--out", str(tmp_path / "jr")]
    for flag, path in (("--external-loads", source.external_loads), ("--actuators", source.actuators)):
        if path:
            args += [flag, path]
    opensim_tool.run(*args)
    _, labels, t_jr, theirs = read_storage(tmp_path / "jr" / "model_JointReaction_ReactionLoads.sto")
    at = [int(np.argmin(np.abs(frames["t_s"].to_numpy() - t))) for t in t_jr]
    assert np.abs(frames["t_s"].to_numpy()[at] - t_jr).max() < 1e-6
    assert len(t_jr) >= len(frames) - 1  # the AnalyzeTool may leave out the last state
    exported = next((out / "sto").glob("*_JointReaction_ReactionLoads.sto"))
    _, ex_labels, _, ex_data = read_storage(exported)
    peak = max(abs(theirs).max(), 1.0)
    off = {}
    for joint, entry in per_joint.items():
        body = entry["body"]
        cols = [labels.index(f"{joint}_on_{body}_in_{body}_{c}") for c in COMPONENTS]
        ours = frames[[f"jr_{joint}_{c}_{'N' if c[0] == 'f' else 'Nm' if c[0] == 'm' else 'm'}"
                       for c in COMPONENTS]].to_numpy()[at]
        off[joint] = float(np.abs(ours - theirs[:, cols]).max() / peak)
        mine = ex_data[:, [ex_labels.index(f"{joint}_on_{body}_in_{body}_{c}") for c in COMPONENTS]]
        assert np.allclose(mine, frames[[f"jr_{joint}_{c}_{'N' if c[0] == 'f' else 'Nm' if c[0] == 'm' else 'm'}"
                                         for c in COMPONENTS]].to_numpy(), rtol=1e-7, atol=1e-6)
        resultant = frames[f"jr_{joint}_F_N"].to_numpy()
        assert np.allclose(resultant[at], np.linalg.norm(ours[:, :3], axis=1))
        assert entry["peak_N"] == pytest.approx(resultant.max())
    return off, row


@needs_gc5
def test_every_joint_of_the_knee_patient_equals_opensim_joint_reaction_fed_the_rows_forces(tmp_path):
    """The exact optimum of 0.1 s of stance on GC5 (physiology on): every joint's force and moment on its child,
    in the child's frame, equal OpenSim's JointReaction on the same forces and states to 1e-6 of the peak;
    the knee load is a multiple of body weight, BW of the model's total mass."""
    from problems.opensim.problem import OsimSource

    out = tmp_path / "o"
    files = dict(model=GC5 / "GC5_FemAntev12Deg.osim", motion=GC5 / "PS_ngait_og_ss1_kinematics.mot",
                 external_loads=GC5 / "PS_ngait_og_ss1_External_Forces.xml")
    code = main(["run", "--osim", str(files["model"]), "--motion", str(files["motion"]), "--external-loads",
                 str(files["external_loads"]), "--lowpass-hz", "6", "--start", "0.3", "--end", "0.4",
                 "--physiology", "--solver", "qp_bounded", "--csv", "--out", str(out)])
    assert code == 0
    source = OsimSource.make(files["model"], files["motion"], lowpass_hz=6.0, start_s=0.3, end_s=0.4,
                             external_loads=files["external_loads"], physiology=True)
    off, row = _against_joint_reaction(out, source, tmp_path)
    assert {"walker_knee_l", "hip_l", "ankle_l", "patellofemoral_l", "ground_pelvis"} <= set(off)
    assert max(off.values()) < 1e-6, off
    knee = json.loads(row["joint_loads"])["walker_knee_l"]
    assert knee["body"] == "tibia_l" and 1.0 < knee["peak_BW"] < 6.0  # mid-stance: a few times body weight
    assert row["body_mass_kg"] == pytest.approx(knee["peak_N"] / knee["peak_BW"] / 9.81)
    # the residual thresholds: the pelvis translations' actuators are the residual forces; the external force is
    # the left plate's alone (GRF2 and GRF3 are applied to ground), read here from the data file itself
    from problems.opensim.io import read_storage

    frames = pd.read_csv(out / "frames.csv")
    residual = frames[[c for c in frames.columns if c.startswith("actuator_pelvis_t") and c.endswith("_N")]]
    assert residual.shape[1] == 3 and row["residual_force_max_N"] == pytest.approx(residual.abs().to_numpy().max())
    _, labels, t_grf, grf = read_storage(GC5 / "PS_ngait_og_ss1_kinetics.mot")
    plate = np.column_stack([np.interp(frames["t_s"], t_grf, grf[:, labels.index(f"1_ground_force_v{c}")])
                             for c in "xyz"])
    assert row["external_force_peak_N"] == pytest.approx(np.linalg.norm(plate, axis=1).max(), rel=5e-3)
    assert row["residual_force_limit_N"] == pytest.approx(0.05 * row["external_force_peak_N"])
    assert not row["residuals_within_limits"]  # no plate under the right foot: the pelvis residuals carry it


@needs_walk3d
def test_every_joint_of_the_3d_walker_with_its_reserves_equals_opensim_joint_reaction(tmp_path):
    """walk3d through its problem file (ground reactions, reserve actuators from an actuator file), 0.1 s."""
    from problems.opensim.problem import OsimSource

    spec = tmp_path / "walk3d.toml"
    spec.write_text(f"""[[problem]]
name = "walk3d"
model = "{WALK3D / 'subject_walk_scaled.osim'}"
motion = "{WALK3D / 'coordinates.sto'}"
lowpass_hz = 6.0
start_s = 0.8
end_s = 0.9
external_loads = "{WALK3D / 'grf_walk.xml'}"
actuators = "{WALK3D / 'walk3d_reserves.xml'}"
""")
    out = tmp_path / "o"
    assert main(["run", "--problem-file", str(spec), "--solver", "qp_bounded", "--csv", "--out", str(out)]) == 0
    source = OsimSource.make(WALK3D / "subject_walk_scaled.osim", WALK3D / "coordinates.sto", lowpass_hz=6.0,
                             start_s=0.8, end_s=0.9, external_loads=WALK3D / "grf_walk.xml",
                             actuators=WALK3D / "walk3d_reserves.xml")
    off, _ = _against_joint_reaction(out, source, tmp_path)
    assert len(off) >= 10 and max(off.values()) < 1e-6, off


GC5_FILE = __import__("pathlib").Path(__file__).parents[1] / "bench" / "studies" / "problems" / "gc5.toml"


@needs_gc5
def test_sos_knee_force_on_the_whole_gc5_trial_is_opensims_and_the_exact_so_criterion_gives_it_too(tmp_path):
    """OpenSim SO (physiology on) with the suite's joint reaction on the whole trial of GC5 against the implant:
    OpenSim 4.6 SO + JointReaction on the consistent copy gives RMSE 0.360 BW, r 0.912, R² 0.781 (run by the
    data's curators, ../shared/opensim-models/SOURCES.md): the same to 0.005 BW.  The suite's so_criterion (SO's
    criterion solved exactly) gives the same knee force as SO to 1 % of the peak on every frame."""
    from bench.harness.store import Store

    rows, knees = {}, {}
    for solver, extra in (("opensim_so", ["--backend", "physiology_on"]), ("so_criterion", [])):
        out = tmp_path / solver
        assert main(["run", "--problem-file", str(GC5_FILE), "--solver", solver, *extra, "--out", str(out),
                     "--no-plots"]) == 0
        rows[solver] = pd.read_csv(out / "summary.csv").iloc[0]
        assert rows[solver]["status"] == "ok", rows[solver]["message"]
        knees[solver] = Store(out).case_frames(rows[solver]["case_id"])["jr_walker_knee_l_F_N"].to_numpy()
    so = rows["opensim_so"]
    assert so["contact_samples"] == 101
    assert so["contact_rmse_BW"] == pytest.approx(0.360, abs=0.005)
    assert so["contact_r"] == pytest.approx(0.912, abs=0.005)
    assert so["contact_r2"] == pytest.approx(0.781, abs=0.01)
    assert so["body_mass_kg"] == 75.0
    assert np.abs(knees["opensim_so"] - knees["so_criterion"]).max() < 0.01 * knees["opensim_so"].max()
    assert rows["so_criterion"]["gap_activation_p2_pct"] == pytest.approx(0.0, abs=1e-6)


def test_bw_is_of_the_models_mass_only_where_the_body_stands_on_ground_reactions():
    """A gait model's joint loads are in body weights of its total mass; a limb model without external loads
    (arm26: 3.4 kg) reports N only, or it would say "11 BW" (a declared body_mass_kg counts either way)."""
    from types import SimpleNamespace

    from problems.opensim.loads import JointLoads

    assert JointLoads(SimpleNamespace(external_loads="grf.xml")).model_is_whole_body
    assert not JointLoads(SimpleNamespace(external_loads=None)).model_is_whole_body

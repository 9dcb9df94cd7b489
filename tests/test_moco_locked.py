"""MocoInverse on a model with locked coordinates (the instrumented-knee patient's subtalar and mtp joints):
Moco supports none, so a joint whose coordinates are all locked becomes a WeldJoint holding its child where
the lock held it; a joint with a locked coordinate beside free ones is refused in one line.

The gc5 model is reference data in ../shared/opensim-models/ (never copied into the project): the tests that
need it skip, saying why, where it is absent."""

import json
import subprocess
import sys

import pandas as pd
import pytest

from bench.cli import main
from problems.files.shared_data import WHERE, shared_root
from problems.opensim import tool as opensim_tool

pytestmark = pytest.mark.skipif(not opensim_tool.available(), reason="OpenSim is not installed (pip install opensim)")

GC5 = shared_root() / "opensim-models" / "gc5"
MODEL = GC5 / "GC5_FemAntev12Deg.osim"
needs_gc5 = pytest.mark.skipif(not MODEL.is_file(), reason=f"the gc5 knee patient is not at {GC5} " + WHERE)

#: In a child process (OpenSim stays out of the test process): every body's pose in ground with the free
#: coordinates at given values, before and after weld_locked; the welded coordinates; or the refusal.
SCRIPT = r"""
import json, sys
import numpy as np
import opensim as osim
from problems.opensim.io import InputError
from solvers.opensim.tool_runs import _pose, weld_locked

model_path, edits, free = sys.argv[1], json.loads(sys.argv[2]), json.loads(sys.argv[3])
osim.Logger.setLevelString("error")

def load():
    m = osim.Model(model_path)
    for name, (locked, value) in edits.items():
        c = m.getCoordinateSet().get(name)
        c.set_default_value(value)
        c.set_locked(locked)
    return m

def poses(m):
    s = m.initSystem()
    for name, value in free.items():
        m.getCoordinateSet().get(name).setValue(s, value, False)
    m.assemble(s)
    m.realizePosition(s)
    bodies = m.getBodySet()
    return {bodies.get(i).getName(): [a.tolist() for a in _pose(bodies.get(i).getTransformInGround(s))]
            for i in range(bodies.getSize())}

m = load()
before = poses(m)
count = m.getCoordinateSet().getSize()
try:
    welded = weld_locked(m)
except InputError as exc:
    print(json.dumps({"refused": str(exc)}))
    sys.exit(0)
after = poses(m)
gap = max(float(np.abs(np.array(before[b][k]) - np.array(after[b][k])).max()) for b in before for k in (0, 1))
print(json.dumps({"welded": welded, "gap": gap, "coordinates": [count, m.getCoordinateSet().getSize()]}))
"""


def _weld(edits: dict | None = None, free: dict | None = None) -> dict:
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(MODEL), json.dumps(edits or {}), json.dumps(free or {})],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


@needs_gc5
def test_joints_whose_coordinates_are_all_locked_become_welds_that_hold_every_body_where_it_was():
    """The four locked coordinates (subtalar and mtp, both sides) go, their joints welded; every body's pose
    in ground is unchanged, at the default pose and with the free hip, knee and ankle moved."""
    free = {"hip_flexion_l": 0.4, "knee_angle_l": 0.9, "ankle_angle_l": -0.2, "hip_adduction_r": 0.1}
    out = _weld(free=free)
    assert sorted(out["welded"]) == ["mtp_angle_l", "mtp_angle_r", "subtalar_angle_l", "subtalar_angle_r"]
    before, after = out["coordinates"]
    assert after == before - 4
    assert out["gap"] < 1e-12


@needs_gc5
def test_a_weld_holds_a_locked_joint_at_its_locked_value_not_at_zero():
    """mtp_angle_r locked at 0.3 rad: the toes stay rotated by 0.3 rad after the weld (a weld at the
    joint's zero pose would move them)."""
    out = _weld(edits={"mtp_angle_r": [True, 0.3], "subtalar_angle_r": [True, -0.15]}, free={"knee_angle_r": 0.5})
    assert "mtp_angle_r" in out["welded"] and out["gap"] < 1e-12


@needs_gc5
def test_a_joint_with_a_locked_coordinate_beside_free_ones_is_refused_naming_it():
    out = _weld(edits={"hip_rotation_l": [True, 0.0]})
    assert "joint 'hip_l'" in out["refused"] and "hip_rotation_l" in out["refused"]
    assert "hip_flexion_l" in out["refused"] and "\n" not in out["refused"]


@needs_gc5
def test_moco_inverse_on_the_knee_patient_is_certified_and_says_which_joints_it_welded(tmp_path, capsys):
    """0.1 s of the trial (the whole one is the closing note's: 39/39 nodes): the row is ok, every node
    certified on the welded model Moco used, its message one line naming the welded coordinates."""
    out = tmp_path / "o"
    code = main(["run", "--osim", str(MODEL), "--motion", str(GC5 / "PS_ngait_og_ss1_kinematics.mot"),
                 "--external-loads", str(GC5 / "PS_ngait_og_ss1_External_Forces.xml"), "--lowpass-hz", "6",
                 "--start", "0.3", "--end", "0.4", "--solver", "moco_inverse", "--out", str(out), "--csv"])
    assert code == 0
    row = pd.read_csv(out / "summary.csv").iloc[0]
    assert row["status"] == "ok" and row["frames_solved"] == row["frames"] >= 4
    assert "subtalar_angle_l" in row["message"] and "WeldJoint" in row["message"] and "\n" not in row["message"]
    assert "Traceback" not in capsys.readouterr().err
    # its joint loads, at Moco's own states with Moco's own tendon forces (their passive part included), equal
    # OpenSim's JointReaction on the model with its locks (a weld holds the same joint) fed the row's force file
    _moco_against_joint_reaction(out, tmp_path)


def _moco_against_joint_reaction(out, tmp_path):
    import tarfile

    import numpy as np

    from problems.opensim.io import read_storage

    with tarfile.open(next((out / "opensim").glob("*.tar.xz"))) as tar:
        tar.extractall(tmp_path / "moco", filter="data")
    states_file = next((tmp_path / "moco").rglob("states.npz"))
    terms = dict(np.load(states_file.with_name("terms.npz")))
    states = dict(np.load(states_file))
    np.savez(tmp_path / "moco_states.npz", t=states["t"], q=states["q"], qd=states["qd"], dofs=terms["dofs"])
    forces = next(p for p in (out / "sto").glob("*_force.sto") if not p.name.endswith("_actuator_force.sto"))
    opensim_tool.run("joint_reaction", "--model", str(MODEL), "--states", str(tmp_path / "moco_states.npz"),
                     "--forces", str(forces), "--out", str(tmp_path / "jr"), "--external-loads",
                     str(GC5 / "PS_ngait_og_ss1_External_Forces.xml"))
    _, labels, t_jr, theirs = read_storage(tmp_path / "jr" / "model_JointReaction_ReactionLoads.sto")
    frames = pd.read_csv(out / "frames.csv")
    at = [int(np.argmin(np.abs(frames["t_s"].to_numpy() - t))) for t in t_jr]
    cols = [c for c in ("fx", "fy", "fz", "mx", "my", "mz")]
    ours = frames[[f"jr_walker_knee_l_{c}_{'N' if c[0] == 'f' else 'Nm'}" for c in cols]].to_numpy()[at]
    mine = theirs[:, [labels.index(f"walker_knee_l_on_tibia_l_in_tibia_l_{c}") for c in cols]]
    assert len(t_jr) >= len(frames) - 1
    assert np.abs(ours - mine).max() < 1e-6 * max(np.abs(theirs).max(), 1.0)
    passive = [c for c in frames.columns if c.startswith("passive_force_")]
    assert len(passive) == 80  # the passive part is in the force file: without it the loads would differ

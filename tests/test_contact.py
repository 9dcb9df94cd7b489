"""A measured joint contact force as problem data (problems.opensim.contact): how a row is scored on it, and
every mistake in its files refused in one line.  None of these needs OpenSim: the model file is read as XML
(its joint names), the motion as a storage file."""

import numpy as np
import pytest

from problems.errors import UsageError
from problems.files import problem_file
from problems.opensim.contact import Contact, ContactSource, model_joints, scores

MODEL = """<?xml version="1.0" encoding="UTF-8" ?>
<OpenSimDocument Version="40000"><Model name="m"><JointSet name="jointset"><objects>
<PinJoint name="hip_l"/><CustomJoint name="walker_knee_l"/></objects></JointSet></Model></OpenSimDocument>
"""


def _motion(t) -> str:
    rows = "\n".join(f"{x:.6f}\t0.1" for x in t)
    return f"m\nversion=1\nnRows={len(t)}\nnColumns=2\ninDegrees=no\nendheader\ntime\tknee_angle_l\n{rows}\n"


def _files(tmp_path, contact_text: str, table: str = ""):
    (tmp_path / "m.osim").write_text(MODEL)
    (tmp_path / "ik.mot").write_text(_motion(np.linspace(0.2, 1.2, 11)))
    (tmp_path / "knee.csv").write_text(contact_text)
    spec = tmp_path / "p.toml"
    spec.write_text('[[problem]]\nname = "gait"\nmodel = "m.osim"\nmotion = "ik.mot"\n' + table)
    return spec


CSV = "pct,F_total_N\n" + "\n".join(f"{p},{1000 + 10 * p}" for p in range(0, 101, 10)) + "\n"
KEYS = 'contact_force = "knee.csv"\ncontact_joint = "walker_knee_l"\ncontact_column = "F_total_N"\n'


def test_scores_of_a_prediction_equal_to_the_measurement_and_of_one_offset_by_a_constant():
    t = np.linspace(0.0, 1.0, 21)
    y = 1.0 + np.sin(2 * np.pi * t)
    same = scores(y, y, t)
    assert same["rmse_BW"] == 0 and same["r"] == pytest.approx(1.0) and same["r2"] == 1.0
    assert same["peak_error_BW"] == 0 and same["peak_dt_s"] == 0
    off = scores(y, y + 0.3, t)
    assert off["rmse_BW"] == pytest.approx(0.3) and off["r"] == pytest.approx(1.0)
    assert off["r2"] == pytest.approx(1 - 0.3 ** 2 / np.var(y))  # SS_res / SS_tot = c^2 / var(y)
    assert off["peak_error_BW"] == pytest.approx(0.3)
    late = scores(y, np.roll(y, 2), t)  # the peak two samples later
    assert late["peak_dt_s"] == pytest.approx(2 * (t[1] - t[0]))


def test_each_component_is_resampled_to_the_measured_times_before_the_resultant_is_taken():
    """Frames at 0 and 1 s with (1, 0, 0) and (0, 1, 0) N: at 0.5 s the components are (0.5, 0.5, 0), their
    resultant 0.7071 N (the resultants resampled would give 1 N)."""
    measured = Contact(file="f", joint="j", column="c", quantity="resultant", t_s=np.array([0.0, 0.5, 1.0, 1.5]),
                       force_N=np.ones(4))
    which, pred = measured.predicted(np.array([0.0, 1.0]), np.array([[1.0, 0, 0], [0, 1.0, 0]]))
    assert list(which) == [0, 1, 2]  # 1.5 s lies beyond the frames: not compared
    assert pred == pytest.approx([1.0, np.sqrt(0.5), 1.0])
    fy = Contact(file="f", joint="j", column="c", quantity="fy", t_s=np.array([0.5]), force_N=np.ones(1))
    assert fy.predicted(np.array([0.0, 1.0]), np.array([[1.0, 0, 0], [0, 1.0, 0]]))[1] == pytest.approx([0.5])


def test_a_percent_time_base_is_of_the_motion_files_time_range(tmp_path):
    spec = _files(tmp_path, CSV, KEYS + 'contact_time = "percent"\nbody_mass_kg = 70\nfoot_off_s = 0.8\n')
    entry = problem_file.read(spec)["gait"]
    assert entry["body_mass_kg"] == 70.0 and entry["contact"]["joint"] == "walker_knee_l"
    measured = ContactSource(**entry["contact"]).load((0.2, 1.2))
    assert measured.t_s == pytest.approx(0.2 + np.arange(0, 101, 10) / 100.0)
    assert measured.force_N[-1] == 2000 and measured.foot_off_s == 0.8
    assert model_joints(tmp_path / "m.osim") == ["hip_l", "walker_knee_l"]


@pytest.mark.parametrize("table, text, words", [
    (KEYS.replace("walker_knee_l", "knee_r"), CSV, ["no joint named 'knee_r'", "its joints: hip_l, walker_knee_l"]),
    (KEYS.replace("F_total_N", "F_medial_N"), CSV, ["no column 'F_medial_N'", "its columns: pct, F_total_N"]),
    (KEYS, CSV.replace("1100", "nan"), ["F_total_N value not finite at row 3"]),
    (KEYS, "pct,F_total_N\n0,1\n10,2\n10,3\n20,4\n", ["times do not increase (row 4)"]),
    (KEYS, "pct,F_total_N\n5,1\n6,2\n", ["0 measured sample(s) within the problem's frames", "at least 3"]),
    (KEYS + 'contact_time = "frames"\n', CSV, ["contact time base 'frames' is not one of s, percent"]),
    (KEYS + 'contact_quantity = "total"\n', CSV, ["contact quantity 'total' is not one of resultant"]),
    (KEYS + "body_mass_kg = -3\n", CSV, ["the body mass must be a positive number of kg"]),
    ('contact_joint = "walker_knee_l"\n', CSV, ["contact_joint without a contact-force file"]),
    ('contact_force = "knee.csv"\ncontact_joint = "walker_knee_l"\n', CSV, ["needs contact_column"]),
    (KEYS + 'joints = ["hip_l", "ankle_l"]\n', CSV, ["no joint named ankle_l"]),
    (KEYS, "pct;F_total_N\n0;1\n", ["knee.csv: a value is not a number"]),
])
def test_contact_mistakes_are_refused_in_one_line_naming_what_and_where(tmp_path, table, text, words):
    spec = _files(tmp_path, text, table)
    with pytest.raises(UsageError) as err:
        problem_file.read(spec)
    message = str(err.value)
    assert "\n" not in message
    assert all(w in message for w in words), message


def test_the_contact_joint_joins_the_joints_a_problem_names(tmp_path):
    entry = problem_file.read(_files(tmp_path, CSV, KEYS + 'contact_time = "percent"\njoints = ["hip_l"]\n'))["gait"]
    assert entry["joints"] == ["hip_l", "walker_knee_l"]


GC5 = __import__("problems.files.shared_data", fromlist=["shared_root"]).shared_root() / "opensim-models" / "gc5"


@pytest.mark.skipif(not (GC5 / "PS_ngait_og_ss1_External_Forces.xml").is_file(), reason="the gc5 data is absent "
                    "(reference data in ../shared/opensim-models/; docs/opensim-data.md)")
def test_without_a_foot_off_key_it_comes_from_the_measured_sides_ground_reaction():
    """GC5: the left plate (GRF1 on calcn_l; GRF2 and GRF3 act on ground) falls below 20 N within 1.5 c3d frames
    of the left foot-off that SOURCES.md gives from the c3d's events: frame 704, (704 - 618) / 120 Hz."""
    from problems.opensim.contact import foot_off_from_loads

    t = foot_off_from_loads(GC5 / "PS_ngait_og_ss1_External_Forces.xml", GC5 / "PS_ngait_og_ss1_kinetics.mot",
                            "walker_knee_l", (0.0, 1.0917))
    assert t is not None and abs(t - (704 - 618) / 120) <= 1.5 / 120
    assert foot_off_from_loads(GC5 / "PS_ngait_og_ss1_External_Forces.xml", GC5 / "PS_ngait_og_ss1_kinetics.mot",
                               "walker_knee_r", (0.0, 1.0917)) is None  # no plate under the right foot

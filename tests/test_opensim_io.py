import numpy as np
import pytest

from problems.opensim.io import read_motion, read_storage, write_motion, write_storage


def test_motion_round_trip(tmp_path, salute):
    m = salute.motion
    names = list(salute.model.data.coordinates)
    write_motion(tmp_path / "s.mot", m.t_s, m.q_rad, names)
    t, q = read_motion(tmp_path / "s.mot", names)
    assert np.allclose(t, m.t_s, rtol=0, atol=1e-12)
    assert np.abs(q - m.q_rad).max() < 1e-11  # 12 significant digits in degrees


def test_storage_round_trip_and_errors(tmp_path):
    data = np.arange(12.0).reshape(4, 3) / 7
    write_storage(tmp_path / "x.sto", np.linspace(0, 1, 4), ["a", "b", "c"], data)
    header, labels, t, back = read_storage(tmp_path / "x.sto")
    assert labels == ["a", "b", "c"] and header["inDegrees"] == "no"
    assert np.allclose(back, data, rtol=1e-11)
    with pytest.raises(ValueError, match="does not match"):
        write_storage(tmp_path / "y.sto", np.zeros(3), ["a"], data)
    with pytest.raises(ValueError, match="no column"):
        read_motion(tmp_path / "x.sto", ["elbow_flexion"])


def test_external_loads_file_carries_the_hand_force_and_point(tmp_path):
    from problems.opensim.io import write_external_loads

    t = np.linspace(0.0, 0.1, 21)
    f = np.zeros((21, 3))
    f[10:, 1] = -29.43  # a 3 kg step
    data_file = write_external_loads(tmp_path / "load.xml", t, f, "radius", np.array([0.01, -0.3, 0.02]))
    _, labels, t_back, table = read_storage(data_file)
    assert np.allclose(t_back, t)
    assert np.allclose(table[:, [labels.index(f"hand_force_v{a}") for a in "xyz"]], f)
    assert np.allclose(table[:, [labels.index(f"hand_force_p{a}") for a in "xyz"]], [0.01, -0.3, 0.02])
    xml = (tmp_path / "load.xml").read_text()
    assert "<applied_to_body>radius</applied_to_body>" in xml and str(data_file.resolve()) in xml
    with pytest.raises(ValueError, match="finite"):
        write_external_loads(tmp_path / "bad.xml", t, np.full((21, 3), np.nan), "radius", np.zeros(3))


def test_opensim_dying_on_a_file_is_one_line_naming_it(monkeypatch):
    """OpenSim's own parser can abort on a hostile .osim or .xml: it runs in a child process, and a child
    killed by a signal is one line naming the files (not a RuntimeError with OpenSim's output)."""
    import subprocess

    import pytest

    from problems.errors import UsageError
    from problems.opensim import tool

    def died(*args, **kwargs):
        return subprocess.CompletedProcess(args, -6, "", "terminate called after throwing ...\n")

    monkeypatch.setattr(tool.subprocess, "run", died)
    with pytest.raises(UsageError) as caught:
        tool.run("frames", "--model", "/x/hostile.osim", "--states", "/x/s.npz")
    text = str(caught.value)
    assert "\n" not in text and "SIGABRT" in text and "/x/hostile.osim" in text

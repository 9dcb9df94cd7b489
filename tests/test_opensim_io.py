import numpy as np
import pytest

from problems.opensim_io import read_motion, read_storage, write_motion, write_storage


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

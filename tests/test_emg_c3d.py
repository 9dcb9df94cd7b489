"""Raw EMG from C3D files (problems.emg: read_c3d, envelope, load_c3d): the envelope made the standard way,
aligned to the motion's clock by the c3d frame at t = 0, dead channels flagged, every mistake refused in one
line.  Synthetic files are written with the ``c3d`` package's own writer; the Grand Challenge trial's file is
reference data in ../shared/opensim-models/gc5/ (never copied here): its test skips, saying why, where absent."""

import warnings

import numpy as np
import pytest

from problems.emg import EmgSource, envelope, load_c3d, read_c3d
from problems.errors import UsageError
from problems.files.shared_data import WHERE, shared_root

GC5 = shared_root() / "opensim-models" / "gc5"
POINT_HZ, ANALOG_HZ, PER_FRAME, FRAMES, FIRST = 100.0, 1000.0, 10, 200, 50


def _write(path, channels: dict[str, np.ndarray], first: int = FIRST):
    import c3d

    w = c3d.Writer(point_rate=POINT_HZ, analog_rate=ANALOG_HZ)
    data = np.vstack(list(channels.values()))
    w.add_frames([(np.zeros((0, 5)), data[:, k * PER_FRAME:(k + 1) * PER_FRAME]) for k in range(FRAMES)])
    w.set_analog_labels(list(channels))
    w.set_start_frame(first)
    with open(path, "wb") as fh, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        w.write(fh)
    return path


def _signals(seed: int = 0):
    """A burst of noise centred at 1.0 s of the file, a flat channel, steady noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(FRAMES * PER_FRAME) / ANALOG_HZ
    burst = np.exp(-((t - 1.0) / 0.1) ** 2)
    return t, burst, {"burst": 0.5 * burst * rng.standard_normal(t.size) + 0.01 * rng.standard_normal(t.size),
                      "flat": 1e-4 * rng.standard_normal(t.size), "noise": 0.3 * rng.standard_normal(t.size)}


def test_the_envelope_follows_the_bursts_amplitude_and_peaks_where_it_does():
    """Band-passed white noise times a Gaussian burst: its rectified, low-passed envelope is proportional to the
    burst (r > 0.97) and peaks within 20 ms of it."""
    t, burst, sig = _signals()
    env, band = envelope(np.vstack([sig["burst"]]), ANALOG_HZ)
    assert abs(t[int(np.argmax(env[0]))] - 1.0) < 0.02
    assert np.corrcoef(env[0], burst)[0, 1] > 0.97
    assert env.min() >= 0 and abs(band.mean()) < 1e-3


def test_a_c3d_is_read_on_the_motions_clock_and_its_dead_channel_left_out(tmp_path, capsys):
    """The file starts at c3d frame 50; the motion's t = 0 is frame 57: analog sample 0 is at -70 ms and the
    burst (1.0 s into the file) at 0.93 s on the motion's clock. The flat channel is dead, named in a warning."""
    _, _, sig = _signals()
    path = _write(tmp_path / "trial.c3d", sig)
    labels, analog, rate, point_rate, first = read_c3d(path)
    assert labels == ["burst", "flat", "noise"] and (rate, point_rate, first) == (ANALOG_HZ, POINT_HZ, FIRST)
    assert np.abs(analog - np.vstack(list(sig.values()))).max() < 1e-6  # float32 in the file
    (tmp_path / "map.toml").write_text('burst = ["m1"]\nflat = ["m2"]\nnoise = ["m3"]\n')
    source = EmgSource.make(path, tmp_path / "map.toml", c3d_frame_at_t0=57)
    assert "flat look dead" in capsys.readouterr().err
    emg = source.load()
    assert emg.channels == ("burst", "noise") and emg.dead == ("flat",)
    assert emg.t_s[0] == pytest.approx(-0.07) and np.diff(emg.t_s) == pytest.approx(1 / ANALOG_HZ)
    assert abs(emg.t_s[int(np.argmax(emg.values[:, 0]))] - 0.93) < 0.02
    EmgSource.make(path, tmp_path / "map.toml")  # no frame at t = 0: aligned on the first frame, with a warning
    assert "no emg_c3d_frame_at_t0" in capsys.readouterr().err
    assert load_c3d(str(path), str(tmp_path / "map.toml"), None, (20.0, 400.0), 6.0).t_s[0] == 0.0


@pytest.mark.parametrize("case, words", [
    ("garbage", ["not a readable C3D file"]),
    ("channel", ["channel(s) soleus not in", "its analog channels: burst, flat, noise"]),
    ("key_on_sto", ["apply to raw EMG in a .c3d file only"]),
    ("bandpass", ["emg_bandpass_hz must be [low, high]"]),
    ("all_dead", ["every mapped EMG channel looks dead"]),
])
def test_c3d_mistakes_are_refused_in_one_line(tmp_path, case, words):
    _, _, sig = _signals()
    path = _write(tmp_path / "trial.c3d", sig)
    (tmp_path / "map.toml").write_text('burst = ["m1"]\nnoise = ["m3"]\n')
    kw = {}
    if case == "garbage":
        path.write_bytes(b"\x02P" + bytes(range(256)) * 4)
    elif case == "channel":
        (tmp_path / "map.toml").write_text('soleus = ["m1"]\n')
    elif case == "key_on_sto":
        path = tmp_path / "emg.sto"
        path.write_text("emg\nendheader\ntime\tburst\tnoise\n0\t1\t1\n1\t1\t1\n")
        kw["c3d_frame_at_t0"] = 3
    elif case == "bandpass":
        kw["bandpass_hz"] = [400.0, 20.0]
    elif case == "all_dead":
        sig = {"a": 1e-6 * np.ones(FRAMES * PER_FRAME), "b": np.zeros(FRAMES * PER_FRAME),
               "c": 1e-7 * np.arange(FRAMES * PER_FRAME)}
        path = _write(tmp_path / "flat.c3d", sig)
        (tmp_path / "map.toml").write_text('a = ["m1"]\nb = ["m2"]\n')
    with pytest.raises(UsageError) as err:
        EmgSource.make(path, tmp_path / "map.toml", **kw)
    assert all(w in str(err.value) for w in words), str(err.value)
    assert "\n" not in str(err.value)


@pytest.mark.skipif(not (GC5 / "PS_ngait_og_ss1.c3d").is_file(), reason=f"the gc5 c3d is not at {GC5} " + WHERE)
def test_the_grand_challenge_trials_emg_is_aligned_at_frame_618_and_its_flat_channels_are_dead():
    """ss1.c3d starts at frame 611 and IK's t = 0 is frame 618: the first analog sample is 58.3 ms before t = 0.
    gracilis and gmed are flat in this trial (SOURCES.md): found dead; the 14 others kept."""
    from pathlib import Path

    map_file = Path(__file__).parents[1] / "bench" / "studies" / "problems" / "gc5_emg_map.toml"
    emg = EmgSource.make(GC5 / "PS_ngait_og_ss1.c3d", map_file, c3d_frame_at_t0=618).load()
    assert emg.dead == ("gracilis", "gmed") and len(emg.channels) == 14
    assert emg.t_s[0] == pytest.approx(-7 / 120)
    assert emg.t_s[-1] > 1.0917  # covers the whole gait cycle

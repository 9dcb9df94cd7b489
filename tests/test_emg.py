"""Measured muscle activity (problems.emg and the ``emg`` metric): agreement on synthetic cases
with known answers, mistakes refused in one line, and a run on a problem that carries EMG
(tests/data/tiny2dof_emg.*: synthetic envelopes of our own making on the tiny 2-DOF model)."""

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bench.cli import main
from bench.harness.store import Store
from problems.emg import Emg, agreement

DATA = Path(__file__).parent / "data"


def _emg(t, *channels) -> Emg:
    names = tuple(f"ch{k}" for k in range(len(channels)))
    return Emg("synthetic", names, tuple((f"m{k}",) for k in range(len(channels))), np.asarray(t),
               np.stack(channels, axis=1))


def _bump(t, centre, width=0.08):
    return np.exp(-0.5 * ((t - centre) / width) ** 2)


def test_a_prediction_equal_to_the_emg_agrees_fully():
    t = np.arange(-0.3, 1.3, 0.001)
    emg = _emg(t, 0.05 + _bump(t, 0.5))
    frames = np.arange(0.0, 1.0, 0.01)
    a = agreement(frames, np.interp(frames, t, emg.values[:, 0]), emg, 0)
    assert a["r"] == pytest.approx(1.0, abs=1e-12) and a["r_best"] == pytest.approx(1.0, abs=1e-12)
    assert a["lag_ms"] == 0 and a["onoff_agreement"] == 1.0 and not a["silent"]
    assert a["emg_peak_t_s"] == pytest.approx(0.5) and a["pred_peak_t_s"] == pytest.approx(0.5)


def test_a_prediction_80_ms_late_is_found_at_an_80_ms_lag():
    """Prediction(t) = EMG(t - 0.08): EMG leads by 80 ms; r at zero lag is below 1, the best r is 1."""
    t = np.arange(-0.3, 1.3, 0.001)
    emg = _emg(t, 0.05 + _bump(t, 0.5))
    frames = np.arange(0.0, 1.0, 0.01)
    a = agreement(frames, 0.05 + _bump(frames - 0.08, 0.5), emg, 0)
    assert a["lag_ms"] == pytest.approx(80.0)
    assert a["r_best"] == pytest.approx(1.0, abs=1e-9) and a["r"] < 0.9
    assert a["pred_peak_t_s"] - a["emg_peak_t_s"] == pytest.approx(0.08)


def test_a_silent_prediction_is_flagged_and_disagrees_wherever_emg_is_on():
    t = np.arange(-0.3, 1.3, 0.001)
    emg = _emg(t, 0.05 + _bump(t, 0.5))
    frames = np.arange(0.0, 1.0, 0.01)
    a = agreement(frames, np.full(frames.size, 0.01), emg, 0)  # at a 0.01 activation floor throughout
    on = (0.05 + _bump(frames, 0.5)) > 0.2 * (0.05 + _bump(frames, 0.5)).max()
    assert a["silent"] and math.isnan(a["r"]) and math.isnan(a["lag_ms"])
    assert a["onoff_agreement"] == pytest.approx(1.0 - on.mean())


def test_lags_stop_where_the_emg_file_begins():
    """EMG from 0 s and frames from 0 s: no EMG leads any frame, so only lag 0 is tried."""
    t = np.arange(0.0, 1.2, 0.001)
    emg = _emg(t, 0.05 + _bump(t, 0.5))
    frames = np.arange(0.0, 1.0, 0.01)
    a = agreement(frames, 0.05 + _bump(frames - 0.08, 0.5), emg, 0)
    assert a["lag_ms"] == 0 and a["r_best"] == pytest.approx(a["r"])


def test_a_run_on_a_problem_with_emg_scores_every_row_against_it(tmp_path):
    """Summary columns, per-frame EMG and prediction, emg.csv; the channel r is Pearson's r of the
    per-frame columns (computed here independently), the means are the channels', and
    ``--rescore`` gives the same numbers."""
    out = tmp_path / "o"
    assert main(["run", "--problem-file", str(DATA / "tiny2dof_emg.toml"), "--solver", "qp_bounded", "--out",
                 str(out), "--no-plots"]) == 0
    summary = pd.read_csv(out / "summary.csv")
    row = summary.iloc[0]
    assert row["emg_channels"] == 3
    per = json.loads(row["emg_by_channel"])
    assert set(per) == {"flexors", "biarticular", "extensor"}
    table = pd.read_csv(out / "emg.csv")
    assert list(table["channel"]) == ["flexors", "biarticular", "extensor"]
    frames = Store(out).case_frames(row["case_id"])
    for channel in per:
        e, p = frames[f"emg_{channel}"].to_numpy(), frames[f"emg_pred_{channel}"].to_numpy()
        if per[channel]["silent"]:
            assert np.ptp(p) < 0.01
            continue
        assert per[channel]["r"] == pytest.approx(np.corrcoef(e, p)[0, 1], abs=1e-12)
    heard = [v["r"] for v in per.values() if not v["silent"]]
    assert row["emg_r_mean"] == pytest.approx(np.mean(heard))
    assert row["emg_onoff_mean"] == pytest.approx(np.mean([v["onoff_agreement"] for v in per.values()]))
    assert row["emg_silent_channels"] == sum(v["silent"] for v in per.values())
    assert main(["report", str(out), "--rescore", "--no-plots"]) == 0
    again = pd.read_csv(out / "summary.csv").iloc[0]
    assert json.loads(again["emg_by_channel"]) == per
    assert "Measured activity (EMG), per channel" in (out / "details.md").read_text()
    assert "| EMG r |" in (out / "report.md").read_text()  # the short page: each row's mean r


def _problem(tmp_path: Path, emg_text: str | None = None, map_text: str | None = None, extra: str = "") -> Path:
    for name in ("tiny2dof.json", "tiny2dof_reach.mot", "tiny2dof_emg.sto", "tiny2dof_emg_map.toml"):
        shutil.copy(DATA / name, tmp_path / name)
    if emg_text is not None:
        (tmp_path / "tiny2dof_emg.sto").write_text(emg_text)
    if map_text is not None:
        (tmp_path / "tiny2dof_emg_map.toml").write_text(map_text)
    path = tmp_path / "p.toml"
    path.write_text('[[problem]]\nname = "reach"\nmodel = "tiny2dof.json"\nmotion = "tiny2dof_reach.mot"\n'
                    + (extra or 'emg = "tiny2dof_emg.sto"\nemg_map = "tiny2dof_emg_map.toml"\n'))
    return path


def _emg_text(transform) -> str:
    lines = (DATA / "tiny2dof_emg.sto").read_text().splitlines()
    head = lines.index("endheader") + 2
    return "\n".join(lines[:head] + [transform(k, line) for k, line in enumerate(lines[head:])]) + "\n"


@pytest.mark.parametrize("case, words", [
    ("unknown_muscle", ["channel 'extensor' maps to muscle(s) triceps", "does not have"]),
    ("missing_channel", ["channel(s) soleus not in", "its channels: flexors"]),
    ("short", ["EMG covers", "not the problem's frames at 0-1 s"]),
    ("nan", ["value not finite", "channel 'biarticular'"]),
    ("bad_map", ["channel 'flexors' must map to a non-empty list"]),
    ("alone", ["'emg' and 'emg_map' go together"]),
])
def test_emg_mistakes_are_refused_in_one_line(tmp_path, capsys, case, words):
    kw = {}
    if case == "unknown_muscle":
        kw["map_text"] = 'flexors = ["shoulder_flexor"]\nextensor = ["triceps"]\n'
    elif case == "missing_channel":
        kw["map_text"] = 'flexors = ["shoulder_flexor"]\nsoleus = ["elbow_flexor"]\n'
    elif case == "short":
        lines = (DATA / "tiny2dof_emg.sto").read_text().splitlines()
        head = lines.index("endheader") + 2
        kw["emg_text"] = "\n".join(lines[:head] + [ln for ln in lines[head:] if float(ln.split()[0]) <= 0.8]) + "\n"
    elif case == "nan":
        kw["emg_text"] = _emg_text(lambda k, line: line if k != 50 else "\t".join(line.split("\t")[:2] + ["nan"]
                                                                                   + line.split("\t")[3:]))
    elif case == "bad_map":
        kw["map_text"] = 'flexors = "shoulder_flexor"\n'
    else:
        kw["extra"] = 'emg = "tiny2dof_emg.sto"\n'
    path = _problem(tmp_path, **kw)
    code = main(["run", "--problem-file", str(path), "--solver", "qp_bounded", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    for w in words:
        assert w in err
    assert not (tmp_path / "o").exists()

"""``bench report DIR --rescore``: the stored runs, scored again, give the rows the run wrote;
a metric added since appears; a run whose problem changed since is refused, not rescored."""

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bench import metrics
from bench.cases import Case
from bench.cli import main, run_cases
from bench.rescore import rescore
from bench.settings import default_settings
from bench.store import Store, file_metadata
from problems.opensim_io import write_motion
from problems.problem_file import read

TINY = Path(__file__).parent / "data" / "tiny2dof.json"
VM = {"collocation.intervals": 10, "collocation.derivatives": "vm"}  # no C compiler needed


def _tiny_files(folder: Path, model: Path = TINY) -> dict:
    t = np.linspace(0.0, 1.0, 101)
    s = 0.5 - 0.5 * np.cos(np.pi * t)
    write_motion(folder / "tiny.mot", t, np.c_[0.3 + 0.7 * s, 0.6 + 0.8 * s], ["shoulder", "elbow"])
    path = folder / "tiny.toml"
    path.write_text(f'[[problem]]\nname = "tiny"\nmodel = "{model}"\nmotion = "tiny.mot"\n')
    return read(path)


CASES = [Case.make("tiny", "pinv", "numpy", "open_loop"),
         Case.make("tiny", "qp_nonneg", "dual_newton", "open_loop"),  # relaxes ub: stored, not rebuilt
         Case.make("tiny", "qp_bounded", "dual_newton", "tracking"),
         Case.make("tiny", "nlp_p3", "dual_newton", "tracking"),
         Case.make("tiny", "dc_p2", "trapezoidal", "trajectory", VM),
         Case.make("salute", "qp_bounded", "dual_newton", "tracking")]


def _run(out: Path, files: dict, cases=CASES, write_stresses=True):
    settings = default_settings()
    settings = settings.with_overrides({"problem_files": files})
    run_cases(cases, out, settings, resume=False, write_stresses=write_stresses, progress=False)


def _rows(out: Path) -> pd.DataFrame:
    return pd.DataFrame(Store(out).rows()).set_index("case_id").sort_index()


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    folder = tmp_path_factory.mktemp("rescore")
    files = _tiny_files(folder)
    _run(folder / "out", files)
    return folder / "out", files


def test_rescore_gives_back_every_row_and_frame(stored, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(stored[0], out)
    before_rows, before_frames = _rows(out), Store(out).frames().sort_values(["case_id", "frame"])
    assert (before_rows["status"] == "ok").all(), before_rows["message"]
    done = rescore(out)
    assert sorted(done.rescored) == sorted(c.id for c in CASES) and not done.refused
    after_rows, after_frames = _rows(out), Store(out).frames().sort_values(["case_id", "frame"])
    pd.testing.assert_frame_equal(after_rows[before_rows.columns], before_rows, check_exact=True)
    pd.testing.assert_frame_equal(after_frames[before_frames.columns].reset_index(drop=True),
                                  before_frames.reset_index(drop=True), check_exact=True)


def test_the_stored_run_leaves_out_what_the_problem_rebuilds(stored):
    """Open loop: the frames are the problem's; tracking and trajectory: the model at the run's
    states; a relaxed bound (qp_nonneg's ub = inf) is not the problem's and is stored."""
    store = Store(stored[0])
    plans = {}
    for path in store.files():
        meta = file_metadata(path)
        plans[store.read_row(path)["case_id"]] = json.loads(meta[b"bench_run"])["rebuild"]
    assert plans["tiny/pinv[numpy]/open_loop"]["A"] == "desired"
    assert "ub" not in plans["tiny/qp_nonneg[dual_newton]/open_loop"]
    for cid in ("tiny/qp_bounded[dual_newton]/tracking", "salute/qp_bounded[dual_newton]/tracking"):
        assert plans[cid]["A"] == plans[cid]["ub"] == "states"
    dc = next(k for k in plans if k.startswith("tiny/dc_p2"))
    assert plans[dc]["A"] == "states" and plans[dc]["A_desired"] == "desired_at"


@pytest.fixture
def peak_metric():
    @metrics.metric("test_peak_stress", columns={"test_peak_stress_Ncm2": "largest muscle stress (N/cm²)"})
    def peak(ctx):
        m = ctx.run.n_muscles
        return {"test_peak_stress_Ncm2": ctx.worst_of(np.nanmax(ctx.sigma[:, :m], axis=1))}
    yield "test_peak_stress_Ncm2"
    metrics._METRICS.pop("test_peak_stress")


def test_a_metric_added_later_appears_on_rescore(stored, tmp_path, peak_metric, capsys):
    out = tmp_path / "copy"
    shutil.copytree(stored[0], out)
    assert main(["report", str(out), "--rescore", "--no-plots"]) == 0
    summary = pd.read_csv(out / "summary.csv").set_index("case_id")
    frames = Store(out).frames()
    for cid, row in summary.iterrows():  # independently: from the stored stresses of certified frames
        f = frames[(frames["case_id"] == cid) & (frames["status"] == "solved")]
        muscles = [c for c in f.columns if c.startswith("stress_") and f[c].notna().all()]
        assert row[peak_metric] == pytest.approx(f[muscles].to_numpy().max(), rel=1e-8)  # CSV: 9 digits


def test_a_duplicate_column_is_refused_when_declared():
    with pytest.raises(metrics.DuplicateColumnError, match="cost_p2"):
        metrics.metric("test_again", columns={"cost_p2": "the same name, another meaning"})(lambda ctx: {})
    assert "test_again" not in {m.name for m in metrics.metrics()}


def test_a_run_whose_model_changed_is_refused_and_keeps_its_row(tmp_path, capsys):
    model = tmp_path / "tiny.json"
    data = json.loads(TINY.read_text())
    model.write_text(json.dumps(data))
    files = _tiny_files(tmp_path, model)
    out = tmp_path / "out"
    _run(out, files, [Case.make("tiny", "qp_bounded", "dual_newton", "tracking")])
    before = _rows(out)
    data["muscles"][0]["pcsa_cm2"] *= 1.5  # the model changed after the run
    model.write_text(json.dumps(data))
    done = rescore(out)
    assert list(done.refused) == ["tiny/qp_bounded[dual_newton]/tracking"] and not done.rescored
    assert "differ from the run's" in done.refused["tiny/qp_bounded[dual_newton]/tracking"]
    assert "not rescored" in capsys.readouterr().err
    pd.testing.assert_frame_equal(_rows(out), before)


def test_rows_without_a_stored_run_are_kept_and_counted(tmp_path):
    files = _tiny_files(tmp_path)
    out = tmp_path / "out"
    _run(out, files, [Case.make("tiny", "qp_bounded", "dual_newton", "open_loop")], write_stresses=False)
    before = _rows(out)
    done = rescore(out)
    assert done.without_run == ["tiny/qp_bounded[dual_newton]/open_loop"] and not done.rescored
    pd.testing.assert_frame_equal(_rows(out), before)

"""``bench report DIR --rescore``: the stored runs, scored again, give the rows the run wrote;
a metric added since appears; a run whose problem changed since is refused, not rescored."""

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bench.cli import main
from bench.harness import metrics
from bench.harness.cases import Case
from bench.harness.rescore import rescore
from bench.harness.run import run_cases
from bench.harness.settings import default_settings
from bench.harness.store import Store, file_metadata
from problems.files.problem_file import read
from problems.opensim.io import write_motion

DATA = Path(__file__).parent / "data"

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
    states; a relaxed bound (qp_nonneg's ub = inf) is the answer's, stored with it, while its
    frames are still the problem's."""
    store = Store(stored[0])
    plans, metas = {}, {}
    for path in store.files():
        meta = json.loads(file_metadata(path)[b"bench_run"])
        plans[store.read_row(path)["case_id"]] = meta["rebuild"]
        metas[store.read_row(path)["case_id"]] = meta
    assert plans["tiny/pinv[numpy]/open_loop"]["faced"] == "desired"
    nonneg = "tiny/qp_nonneg[dual_newton]/open_loop"
    assert plans[nonneg]["faced"] == "desired" and "answer.bounds.ub" in metas[nonneg]["shapes"]
    for cid in ("tiny/qp_bounded[dual_newton]/tracking", "salute/qp_bounded[dual_newton]/tracking"):
        assert plans[cid]["faced"] == "states"
        assert "faced.A" not in metas[cid]["shapes"] and "faced.q_rad" in metas[cid]["shapes"]
    dc = next(k for k in plans if k.startswith("tiny/dc_p2"))
    assert plans[dc]["faced"] == "states" and plans[dc]["desired"] == "desired_at"


@pytest.fixture
def peak_metric():
    @metrics.metric("test_peak_stress", columns={"test_peak_stress_Ncm2": "largest muscle stress (N/cm²)"})
    def peak(ctx):
        m = ctx.run.n_muscles
        return {"test_peak_stress_Ncm2": ctx.worst_of(np.nanmax(ctx.sigma[:, :m], axis=1))}
    yield "test_peak_stress_Ncm2"
    metrics.registry._METRICS.pop("test_peak_stress")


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


@pytest.mark.parametrize("edit", ["strength", "reordered"])
def test_a_run_whose_model_changed_is_refused_and_keeps_its_row(tmp_path, capsys, edit):
    """The model file edited in place after the run (same path): a muscle made stronger, or (S9) the
    muscles reordered, which the per-frame checksum, a sum of absolute values, cannot see (an ok row had
    become `failed 0/101`, blamed on the method).  The files' content digest refuses it."""
    model = tmp_path / "tiny.json"
    data = json.loads(TINY.read_text())
    model.write_text(json.dumps(data))
    files = _tiny_files(tmp_path, model)
    out = tmp_path / "out"
    _run(out, files, [Case.make("tiny", "qp_bounded", "dual_newton", "tracking")])
    before = _rows(out)
    if edit == "strength":
        data["muscles"][0]["pcsa_cm2"] *= 1.5
    else:
        data["muscles"] = data["muscles"][::-1]
    model.write_text(json.dumps(data))
    done = rescore(out)
    assert list(done.refused) == ["tiny/qp_bounded[dual_newton]/tracking"] and not done.rescored
    assert "changed since the run" in done.refused["tiny/qp_bounded[dual_newton]/tracking"]
    assert str(model) in done.refused["tiny/qp_bounded[dual_newton]/tracking"]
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


def _tree(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_store_of_the_earlier_layout_is_refused_in_one_line_saying_how_to_rerun(tmp_path, capsys):
    """tests/data/store_format1 was written by the suite before runs were stored as faced
    frames and answer (commit 237c4a6): --rescore and --resume refuse it, naming the folder and
    how to rerun, and change nothing in it."""
    from bench.cli import main

    old = tmp_path / "old"
    shutil.copytree(DATA / "store_format1", old)
    before = _tree(old)
    for argv in (["report", str(old), "--rescore", "--no-plots"],
                 ["all", "--quick", "--problem-file", str(DATA / "tiny2dof.toml"), "--resume", "--out", str(old),
                  "--no-plots"]):
        capsys.readouterr()
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1, err
        assert str(old) in err and "earlier version" in err and "--out NEW" in err, err
        assert _tree(old) == before


def test_a_new_per_frame_quantity_round_trips_through_store_resume_and_rescore(tmp_path, monkeypatch):
    """An Answer's per-frame extra (here a made-up per-frame 'probe' the method reports) is kept by
    the store, comes back from it, survives --resume and --rescore, with no other file touched."""
    from dataclasses import replace

    import bench.harness.execute as execute
    from bench.harness.runs import restore
    from bench.harness.store import RUN_KEY
    from problems.registry import get_problem

    real = execute.run_case

    def with_probe(case, settings, problems, workdir):
        run, skipped = real(case, settings, problems, workdir)
        probe = np.arange(run.n_frames, dtype=float) ** 2 + 0.5
        return replace(run, answer=replace(run.answer, extras={**run.answer.extras, "probe": probe})), skipped
    monkeypatch.setattr(execute, "run_case", with_probe)
    case = Case("salute", "qp_bounded", "dual_newton", "open_loop")
    out = tmp_path / "out"
    run_cases([case], out, default_settings(), resume=False, progress=False, in_process=True)
    store = Store(out)

    def stored_probe():
        (path,) = store.files()
        run = restore(store.read_table(path).to_pandas(), file_metadata(path)[RUN_KEY], get_problem("salute"))
        return run.answer.extras["probe"]
    want = np.arange(get_problem("salute").frames().n_frames, dtype=float) ** 2 + 0.5
    np.testing.assert_array_equal(stored_probe(), want)
    run_cases([case], out, default_settings(), resume=True, progress=False, in_process=True)
    np.testing.assert_array_equal(stored_probe(), want)
    monkeypatch.setattr(execute, "run_case", real)
    rescore(out)
    np.testing.assert_array_equal(stored_probe(), want)

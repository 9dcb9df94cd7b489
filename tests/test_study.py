"""``bench studies``: a study runs on the sweep engine and its reading is computed from its results."""

import pandas as pd
import pytest


def test_p_study_reading_is_computed_from_its_results(tmp_path):
    pytest.importorskip("distributed")
    from bench.studies.study import studies

    studies(tmp_path, ("p_criterion",), jobs=2, problems=["salute"])
    folder = tmp_path / "p_criterion"
    summary = pd.read_csv(folder / "summary.csv")
    reading = (folder / "reading.md").read_text()
    assert len(summary) == 14 and (folder / "sweep_active_mean_vs_criterion_p.png").exists()
    p2 = summary[(summary["problem"] == "salute") & (summary["param_criterion.p"] == 2.0)]
    row = p2[p2["backend"] == "dual_newton"].iloc[0]
    # the table's p = 2 row: its active count is the summary's, and it differs from itself by nothing
    assert "| salute | 2 | dual_newton | ok | 601/601 (dual_newton 601, casadi 601) |" in reading
    assert f"| {row['cost_p2']:.3g} | {row['active_mean']:.3g} | 0 | 0 / 601 | - |" in reading  # C_2 = cost_p2
    # two exact backends agree where both certified (the column is computed from their stresses)
    line = next(x for x in reading.splitlines() if x.startswith("| salute | 3 |"))
    assert float(line.split("|")[6]) < 1e-3
    assert float(line.split("|")[8]) < 1e-6  # and their costs, relative
    assert "studies" in (tmp_path / "README.md").read_text().lower()


def test_optional_problem_files_leave_out_opensim_problems_where_opensim_is_absent(tmp_path, monkeypatch, capsys):
    """A study's ``problem_files_if_present``: where OpenSim is not installed, its OpenSim problems
    are left out with a note (as when their files are absent), its own-format problems stay; a
    required ``problem_files`` entry is not left out; ``only`` keeps the named problems alone."""
    import shutil
    from pathlib import Path

    from bench.studies.sweep import spec_problem_files
    from problems.opensim import tool as opensim_tool

    data = Path(__file__).parent / "data"
    for name in ("tiny2dof.json", "tiny2dof_reach.mot"):
        shutil.copy(data / name, tmp_path / name)
    (tmp_path / "walk.osim").write_text("<OpenSimDocument/>")
    (tmp_path / "probs.toml").write_text(
        '[[problem]]\nname = "walk"\nmodel = "walk.osim"\nmotion = "tiny2dof_reach.mot"\n\n'
        '[[problem]]\nname = "tiny_reach"\nmodel = "tiny2dof.json"\nmotion = "tiny2dof_reach.mot"\n')
    monkeypatch.setenv("REDUNDANCY_BENCH_NO_OPENSIM", "1")
    opensim_tool.available.cache_clear()
    try:
        files = spec_problem_files({"sweep": {"problem_files_if_present": ["probs.toml"]}}, tmp_path / "s.toml")
        assert list(files) == ["tiny_reach"]
        assert "problem 'walk' left out: OpenSim is not installed" in capsys.readouterr().err
        only = spec_problem_files({"sweep": {"problem_files_if_present": ["probs.toml"]}}, tmp_path / "s.toml",
                                  only=["salute"])
        assert only == {}
        from problems.errors import UsageError

        with pytest.raises(UsageError, match="OpenSim problems need OpenSim"):
            spec_problem_files({"sweep": {"problem_files": ["probs.toml"]}}, tmp_path / "s.toml")
    finally:
        monkeypatch.delenv("REDUNDANCY_BENCH_NO_OPENSIM")
        opensim_tool.available.cache_clear()


def test_emg_study_reading_is_computed_from_its_committed_results():
    """results/studies/emg_criterion: each table row of the reading is the summary's row the
    reading says it uses (for each p the backend with more certified frames), and the criterion
    it names best is the one with the largest mean r_best."""
    from bench.studies.readings.common import fmt as _fmt
    from bench.studies.readings.emg import emg_rows
    from bench.studies.study import COMMITTED

    folder = COMMITTED / "emg_criterion"
    summary = pd.read_csv(folder / "summary.csv")
    reading = (folder / "reading.md").read_text()
    rows = emg_rows(summary)
    assert len(rows) >= 7  # six exponents and SO, per problem
    for _, r in rows.iterrows():
        same = summary[(summary["problem"] == r["problem"]) & (summary["solver"] == r["solver"])]
        if r["solver"] == "nlp_p":
            same = same[same["param_criterion.p"] == r["param_criterion.p"]]
        assert r["frames_solved"] == same["frames_solved"].max()
        line = (f"| {r['criterion']} | {r['backend']} | {int(r['frames_solved'])} | {_fmt(r['emg_r_mean'])} | "
                f"{_fmt(r['emg_r_best_mean'])} | {_fmt(r['emg_lag_ms_mean'])} | {_fmt(r['emg_onoff_mean'])} |")
        assert line in reading, line
    for _, g in rows.groupby("problem"):
        best = g.loc[g["emg_r_best_mean"].idxmax()]
        assert f"Best overall by r_best: **{best['criterion']}** ({_fmt(best['emg_r_best_mean'])}" in reading
    for png in (f"emg_{p}.png" for p in rows["problem"].unique()):
        assert (folder / png).is_file() and f"]({png})" in reading


def test_gait_events_are_the_contact_changes_of_the_ground_reactions(tmp_path):
    """A synthetic loads file: the right foot in contact 0.2-0.9 s, the left 0.6-1.3 s (vertical
    force above 20 N): heel strikes and toe-offs at those times."""
    import numpy as np

    from bench.studies.readings.emg import gait_events

    t = np.round(np.arange(0.0, 1.5, 0.001), 6)
    right = np.where((t >= 0.2) & (t < 0.9), 700.0, 0.0)
    left = np.where((t >= 0.6) & (t < 1.3), 650.0, 5.0)  # 5 N of noise below the threshold
    rows = "\n".join(f"{a:.6f}\t{b:.3f}\t{c:.3f}" for a, b, c in zip(t, right, left))
    path = tmp_path / "grf.mot"
    path.write_text(f"grf\nversion=1\nnRows={t.size}\nnColumns=3\ninDegrees=no\nendheader\n"
                    f"time\tground_force_r_vy\tground_force_l_vy\n{rows}\n")
    events = gait_events(path)
    assert events == {"heel_strike_r": [0.2], "toe_off_r": [0.9], "heel_strike_l": [0.6], "toe_off_l": [1.3]}


def test_the_knee_reading_averages_each_variant_and_criterion_over_the_trials(tmp_path, monkeypatch):
    """A problem file with several trials (each its own contact file) and variants of each (physiology on/off):
    the reading gives, per variant and criterion, the mean and sample SD over the trials, never mixing a trial's
    variants as if they were trials; one trial gives no such table."""
    import json
    import re

    import numpy as np

    import bench.studies.readings.knee as study

    monkeypatch.setattr(study, "_knee_figure", lambda *a, **k: None)
    rng = np.random.default_rng(4)
    files, rows = {}, []
    for trial in ("ss1", "ss2", "ss3"):
        for physiology in (True, False):
            name = f"gc5_{trial}" + ("" if physiology else "_off")
            files[name] = {"model": "/data/gc5.osim", "motion": f"/data/{trial}.mot", "physiology": physiology,
                           "min_control": None,
                           "contact": {"file": f"/data/{trial}_eTibia.csv"}}
            for solver, backend in (("so_criterion", "dual_newton"), ("opensim_so", "opensim")):
                rows.append({"case_id": f"{name}/{solver}", "problem": name, "solver": solver, "backend": backend,
                             "status": "ok", "frames": 10, "frames_solved": 10, "contact_samples": 101,
                             "contact_rmse_BW": rng.uniform(0.2, 0.6), "contact_r": 0.9,
                             "contact_r2": rng.uniform(0.5, 0.9), "contact_peak_error_BW": 0.1,
                             "contact_peak_dt_s": 0.0, "contact_peak_BW": 3.0, "emg_r_mean": np.nan})
    summary = pd.DataFrame(rows)
    (tmp_path / "manifest.json").write_text(json.dumps({"settings": {"problem_files": files}}))
    text = "\n".join(study.read_knee(tmp_path, summary))
    assert "## Over the 3 trials (mean ± SD)" in text
    for physiology in (True, False):
        for solver, backend in (("so_criterion", "dual_newton"), ("opensim_so", "opensim")):
            sel = summary[(summary["solver"] == solver)
                          & (summary["problem"].str.endswith("_off") != physiology)]
            assert len(sel) == 3
            rmse, r2 = sel["contact_rmse_BW"], sel["contact_r2"]
            line = next(ln for ln in text.splitlines()
                        if ln.startswith(f"| physiology {'on' if physiology else 'off'} | {solver}[{backend}] |"))
            got = [float(x) for x in re.findall(r"-?\d+\.\d+", line.split("|", 4)[4])]
            assert line.split("|")[3].strip() == "3"
            want = [rmse.mean(), rmse.std(ddof=1), r2.mean(), r2.std(ddof=1)]
            assert got == pytest.approx(want, rel=6e-3)  # printed to 3 digits
    one = summary[summary["problem"].str.startswith("gc5_ss1")]
    assert "One trial: no mean ± SD" in "\n".join(study.read_knee(tmp_path, one))


def test_a_study_declares_its_question_cases_and_verdict():
    """Every study of ``bench studies`` is a Study: a question, its cases expanded from its own spec (each case
    valid), its reading, and a verdict naming the cases that gave no result."""
    from bench.harness.cases import validate_case
    from bench.harness.settings import default_settings
    from bench.studies.study import STUDIES, Study

    for name, study in STUDIES.items():
        assert study.name == name and study.question.endswith("?")
        settings, cases = study.cases(default_settings(), problems=["salute"])
        for case in cases:
            validate_case(case, settings)
    summary = pd.DataFrame({"case_id": ["a", "b", "c", "d"], "status": ["ok", "skipped", "error", "timeout"]})
    assert Study.verdict(summary) == "2/4 cases ok, partial or skipped; not: c (error), d (timeout)"

"""``bench studies``: a study runs on the sweep engine and its reading is computed from its results."""

import pandas as pd
import pytest


def test_p_study_reading_is_computed_from_its_results(tmp_path):
    pytest.importorskip("distributed")
    from bench.study import studies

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
    assert "studies" in (tmp_path / "README.md").read_text().lower()


def test_optional_problem_files_leave_out_opensim_problems_where_opensim_is_absent(tmp_path, monkeypatch, capsys):
    """A study's ``problem_files_if_present``: where OpenSim is not installed, its OpenSim problems
    are left out with a note (as when their files are absent), its own-format problems stay; a
    required ``problem_files`` entry is not left out; ``only`` keeps the named problems alone."""
    import shutil
    from pathlib import Path

    from bench.sweep import spec_problem_files
    from problems import opensim_tool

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

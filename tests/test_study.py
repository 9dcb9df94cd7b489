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

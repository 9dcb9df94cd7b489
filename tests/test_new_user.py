"""What a new user meets: a method with one mode runs without --mode, the console says what each
row's status and empty cells mean, bench run writes report.md, a relaxed answer's gap is also
given against the problem it was certified on, and a finished run leaves no lock file."""

import warnings

import numpy as np
import pandas as pd
import pytest

from bench.cli import main


def test_a_method_with_one_mode_runs_without_mode(tmp_path, capsys):
    out = tmp_path / "dc"
    assert main(["run", "--problem", "salute", "--solver", "dc_p2", "--intervals", "10",
                 "--set", "collocation.derivatives=vm", "--out", str(out), "--no-plots"]) == 0
    row = pd.read_csv(out / "summary.csv").iloc[0]
    assert row["mode"] == "trajectory" and row["status"] == "ok"
    assert (out / "report.md").exists()


def test_console_shows_certified_counts_skip_reasons_and_why_a_gap_is_empty(tmp_path, capsys):
    out = tmp_path / "r"
    capsys.readouterr()
    main(["run", "--problem", "salute", "--solver", "qp_nonneg", "--reserves", "0.001", "--out", str(out),
          "--no-plots"])
    text = capsys.readouterr().out
    row = pd.read_csv(out / "summary.csv").iloc[0]
    assert f"({int(row['frames_solved'])}/{int(row['frames'])})" in text
    assert "notes:" in text and "certificate rejected" in text and "residual" in text
    assert "None" not in text and "nan" not in text.lower().replace("nanny", "")
    assert (out / "report.md").exists()


def test_skipped_row_prints_its_reason(tmp_path, capsys):
    capsys.readouterr()
    main(["run", "--problem", "salute_loaded", "--solver", "pinv", "--set", "problem.strength_scale=0.5",
          "--mode", "tracking", "--out", str(tmp_path / "s"), "--no-plots"])
    text = capsys.readouterr().out
    row = pd.read_csv(tmp_path / "s" / "summary.csv").iloc[0]
    assert row["status"] == "skipped"
    assert "strength_scale" in text and "skipped" in text


def test_pinv_gap_is_never_below_the_optimum_of_the_problem_it_was_certified_on(tmp_path):
    """pinv's certificate admits stresses down to xi: against the bounded optimum its gap can be
    negative (it solved a wider problem); against the optimum of that wider problem it is not."""
    out = tmp_path / "x"
    assert main(["run", "--problem", "salute", "--solver", "pinv", "--xi=-1", "--out", str(out), "--no-plots"]) == 0
    row = pd.read_csv(out / "summary.csv").iloc[0]
    assert row["status"] == "ok" and row["bound_tolerance_Ncm2"] == 1.0
    assert row["gap_p2_pct"] < 0  # below the bounded optimum: another problem
    assert row["gap_p2_certified_pct"] >= -1e-7
    exact = tmp_path / "q"
    assert main(["run", "--problem", "salute", "--solver", "qp_bounded", "--out", str(exact), "--no-plots"]) == 0
    q = pd.read_csv(exact / "summary.csv").iloc[0]
    assert abs(q["gap_p2_pct"]) < 1e-7 and -1e-7 <= q["gap_p2_certified_pct"] < 1e-3


def test_a_finished_run_leaves_no_lock_file_and_osqp_says_nothing(tmp_path):
    from bench.harness.cases import Case
    from bench.harness.run import run_cases
    from bench.harness.settings import default_settings

    with warnings.catch_warnings():
        warnings.simplefilter("error", PendingDeprecationWarning)
        run_cases([Case("salute", "qp_bounded", "osqp_warm", "open_loop")], tmp_path, default_settings(),
                  resume=False, write_stresses=False, progress=False, in_process=True)
        from solvers.kernels.qp import QPSolver

        fs = __import__("problems.registry", fromlist=["get_problem"]).get_problem("salute").frames()
        solver = QPSolver(bounded=True, backend="osqp")
        solver.setup(fs.A.shape[1], fs.A.shape[2])
        sol = solver.solve_frames(fs.A[:3], fs.b[:3], fs.lb[:3], fs.ub[:3])
        assert np.isfinite(sol.sigma_Ncm2).all()
    assert not (tmp_path / ".lock").exists()
    assert pd.read_csv(tmp_path / "summary.csv")["status"].tolist() == ["ok"]


@pytest.mark.parametrize("argv", [["run", "--problem", "salute", "--solver", "nosuch"]])
def test_unknown_solver_is_one_line(argv, capsys):
    assert main(argv) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1

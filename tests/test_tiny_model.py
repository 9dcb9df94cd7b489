"""A model that is not the arm: a synthetic planar 2-DOF, 4-muscle arm in the suite's data format
(tests/data/tiny2dof.json), declared in a problem file with a motion file.  No code names it:
it runs through the same problem selector, harness and every registered method.

The conformance test runs every method x backend x mode on its first 11 frames and checks the
contract: a skip says why; a Run has the problem's shapes and names, and the harness scores it;
where the harness says "ok" the certificate passed, and an exact method's answer is the optimum."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bench.cli import main
from bench.harness.cases import Case, run_case
from bench.harness.scoring import score
from bench.harness.settings import default_settings
from problems.files.problem_file import read
from problems.opensim.io import write_motion
from solvers.registry import get_method, methods

TINY = Path(__file__).parent / "data" / "tiny2dof.json"
EXACT = {"qp_nonneg": 2, "qp_bounded": 2, "nlp_p3": 3}  # method -> the criterion it solves exactly


def _problem_file(folder: Path, end_s: float | None = None) -> Path:
    t = np.linspace(0.0, 1.0, 101)
    s = 0.5 - 0.5 * np.cos(np.pi * t)
    write_motion(folder / "tiny.mot", t, np.c_[0.3 + 0.7 * s, 0.6 + 0.8 * s], ["shoulder", "elbow"])
    window = "" if end_s is None else f"end_s = {end_s}\n"
    path = folder / "tiny.toml"
    path.write_text(f'[[problem]]\nname = "tiny"\nmodel = "{TINY}"\nmotion = "tiny.mot"\n{window}')
    return path


@pytest.fixture(scope="module")
def short_files(tmp_path_factory):
    return read(_problem_file(tmp_path_factory.mktemp("tiny"), end_s=0.1))


def _cases():
    out = []
    for name, method in methods().items():
        for backend in method.backends:
            for mode in method.modes:
                out.append((name, backend, mode))
    return out


def _meets_the_equations(A, b, lb, ub, sigma, tol) -> bool:
    """One frame checked from its definition, apart from the scoring code: finite stresses, every
    equation of A sigma = b to the relative tolerance, every bound to the bound tolerance."""
    if not (np.isfinite(sigma).all() and np.isfinite(A).all() and np.isfinite(b).all()):
        return False
    worst = max(abs(sum(A[i, j] * sigma[j] for j in range(len(sigma))) - b[i]) for i in range(len(b)))
    outside = max(max(lb[j] - sigma[j], sigma[j] - ub[j], 0.0) for j in range(len(sigma)))
    return worst <= tol.residual_rel * max(1.0, max(abs(x) for x in b)) and outside <= tol.bound_Ncm2


@pytest.mark.parametrize("solver, backend, mode", _cases())
def test_every_method_backend_and_mode_meets_the_contract(short_files, tmp_path, solver, backend, mode):
    settings = default_settings()
    settings = settings.with_overrides({"problem_files": short_files})
    settings = settings.with_overrides({"collocation.intervals": 10, "collocation.derivatives": "vm"})  # no C compiler
    case = Case.make("tiny", solver, backend, mode)
    run, skipped = run_case(case, settings, {}, tmp_path)
    if skipped:
        assert isinstance(skipped, str) and len(skipped) > 10
        return
    f = run.n_frames
    n, m = 2, 4
    assert run.faced.A.shape == (f, n, m + len(run.faced.actuators)) and run.faced.b.shape == (f, n)
    answer = run.answer
    assert answer.sigma_Ncm2.shape == (f, m + len(run.faced.actuators))
    assert run.lb.shape == run.ub.shape == answer.sigma_Ncm2.shape
    assert len(answer.method_status) == f and answer.iterations.shape == (f,) and answer.time_frame_s.shape == (f,)
    assert run.answer.time_solve_s >= 0 and np.all(run.faced.t_s[1:] > run.faced.t_s[:-1])
    if run.faced.muscles:
        assert run.faced.muscles == ("shoulder_flexor", "elbow_flexor", "biarticular_flexor", "biarticular_extensor")
    method = get_method(solver)
    tol = method.tolerances(backend, settings)
    row, frames = score(case, run, settings.active_threshold_Ncm2, ("shoulder", "elbow"), tol)
    assert len(frames) == f and row["frames"] == f
    passed = np.array([_meets_the_equations(run.faced.A[k], run.faced.b[k], run.lb[k], run.ub[k],
                                            run.answer.sigma_Ncm2[k], tol) for k in range(f)])
    assert row["frames_solved"] == int(passed.sum())
    if row["status"] == "ok":
        assert passed.all()
        if solver in EXACT:
            assert abs(row[f"gap_p{EXACT[solver]}_pct"]) < 1e-4


def test_bench_all_on_the_tiny_model(tmp_path):
    """`bench all --quick` style grid on the tiny model: every case that runs is ok (OpenSim SO
    differentiates the motion itself and may miss our certificate at the ends), and the
    results name its coordinates and muscles."""
    files = _problem_file(tmp_path)
    out = tmp_path / "out"
    code = main(["all", "--problem-file", str(files), "--quick", "--out", str(out), "--no-plots"])
    assert code == 0
    summary = pd.read_csv(out / "summary.csv")
    assert set(summary["problem"]) == {"tiny"}
    ran = summary[(summary["status"] != "skipped") & (summary["solver"] != "opensim_so")]
    assert len(ran) >= 10 and (ran["status"] == "ok").all(), ran[["case_id", "status", "message"]]
    assert {"rms_error_shoulder_deg", "max_error_elbow_deg"} <= set(summary.columns)
    tracked = summary[summary["mode"] == "tracking"]
    assert (tracked["rms_error_deg_max"] < 1.0).all()
    frames = pd.read_parquet(next((out / "cases").glob("tiny__qp_bounded__dual_newton__open_loop__*.parquet")))
    assert "stress_biarticular_extensor_Ncm2" in frames.columns


def test_a_trajectory_whose_own_solve_failed_is_never_ok(short_files, tmp_path):
    """Every node may meet its own dynamics while the whole-motion solve did not converge
    (IPOPT's status): such a row is 'unconverged'; with the solve converged it is 'ok'."""
    from dataclasses import replace

    settings = default_settings()
    settings = settings.with_overrides({"problem_files": short_files})
    case = Case.make("tiny", "qp_bounded", "dual_newton", "open_loop")
    run, _ = run_case(case, settings, {}, tmp_path)
    threshold = settings.active_threshold_Ncm2
    def status(converged):
        return score(case, replace(run, answer=replace(run.answer, converged=converged)), threshold,
                     ("shoulder", "elbow"))[0]["status"]
    assert status(True) == "ok" and status(False) == "unconverged"


def test_an_undeclared_summary_column_raises(short_files, tmp_path):
    """Every summary column is declared once (bench.harness.metrics); a method's extra
    column that is not is an error naming it, not a silently new meaning."""
    from dataclasses import replace

    from bench.harness.metrics import UndeclaredColumnError

    settings = default_settings()
    settings = settings.with_overrides({"problem_files": short_files})
    case = Case.make("tiny", "qp_bounded", "dual_newton", "open_loop")
    run, _ = run_case(case, settings, {}, tmp_path)
    with pytest.raises(UndeclaredColumnError, match="gap_pct_somehow"):
        score(case, replace(run, answer=replace(run.answer, extras={"gap_pct_somehow": 1.0})), 0.3139,
              ("shoulder", "elbow"))

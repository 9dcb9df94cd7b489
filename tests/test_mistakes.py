"""Every user mistake is answered in one line naming what and where (exit 2, no traceback, no
results folder left behind); bad solver input is refused or becomes a per-frame status."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from bench.cli import main
from bench.harness.cases import make_solver
from problems.errors import UsageError
from problems.frames import FrameError
from solvers.base import Status

MISTAKES = [
    (["run", "--problem", "salut", "--solver", "pinv"], "unknown problem 'salut'"),
    (["all", "--problems", "salut"], "unknown problem 'salut'"),
    (["run", "--problem", "salute", "--solver", "nope"], "unknown solver 'nope'"),
    (["run", "--problem", "salute", "--solver", "pinv", "--backend", "daqp"], "unknown backend 'daqp' for pinv"),
    (["run", "--problem", "salute", "--solver", "pinv", "--mode", "trajectory"], "pinv has no mode 'trajectory'"),
    (["run", "--problem", "salute", "--solver", "dc_p2", "--mode", "trajectory", "--intervals", "-5"],
     "--intervals: expected an integer >= 1"),
    (["run", "--problem", "salute", "--solver", "dc_p2", "--mode", "trajectory", "--intervals", "0"],
     "--intervals: expected an integer >= 1"),
    (["run", "--problem", "salute", "--solver", "qp_bounded", "--reserves", "-1"], "--reserves: expected a finite"),
    (["run", "--problem", "salute", "--solver", "qp_bounded", "--reserves", "0"], "--reserves: expected a finite"),
    (["run", "--problem", "salute", "--solver", "pinv", "--xi", "nan"], "--xi: expected a number, not NaN, got nan"),
    (["run", "--problem", "salute", "--solver", "pinv", "--xi=-1e9"],
     "'pinv.xi_Ncm2' = -1000000000.0: must be >= -1 and <= 0"),
    (["run", "--problem", "salute", "--solver", "pinv", "--Z", "0.5"], "'pinv.Z' = 0.5: must be > 1"),
    (["run", "--problem", "salute", "--solver", "pinv", "--set", "pinv.Zed=3"], "unknown setting 'pinv.Zed'"),
    (["run", "--problem", "salute", "--solver", "pinv", "--set", "collocation.intervals=50"],
     "does not change what pinv"),
    (["run", "--problem", "salute", "--solver", "dc_p2", "--mode", "trajectory", "--set",
      "collocation.intervals=-3"], "'collocation.intervals' = -3: must be >= 1 and <= 40000"),
    (["run", "--problem", "salute", "--solver", "pinv", "--set", "x"], "--set expects KEY=VALUE"),
    (["run", "--problem", "salute", "--solver", "pinv", "--out", "/proc/no/such"], "/proc/no/such: cannot create"),
    (["report", "nowhere"], "nowhere: no such folder"),
    (["report", "."], "no results here"),
    (["export", "--frames", "F.txt"], "F.txt should end in .npz"),
    (["export", "--frames", "no_such_dir/F.npz"], "folder no_such_dir does not exist"),
    (["export"], "give --frames"),
    (["regress", "--baseline", "typo.json"], "baseline typo.json not found"),
    (["paper", "--out", "x", "--update-committed"], "not both"),
]


@pytest.mark.parametrize("argv, words", MISTAKES, ids=[" ".join(a) for a, _ in MISTAKES])
def test_cli_mistake_is_one_line_and_leaves_nothing(argv, words, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse's own refusals
        rc = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1, err
    assert words in err[0] and "Traceback" not in err[0]
    assert not (tmp_path / "results").exists()  # no results folder left behind


def test_out_that_is_a_file(tmp_path, capsys):
    target = tmp_path / "a_file"
    target.write_text("x")
    assert main(["run", "--problem", "salute", "--solver", "pinv", "--out", str(target)]) == 2
    assert "is a file" in capsys.readouterr().err


def test_export_writes_exactly_the_path_given(tmp_path, capsys):
    target = tmp_path / "frames.npz"
    assert main(["export", "--frames", str(target)]) == 0
    assert target.exists() and not (tmp_path / "frames.npz.npz").exists()
    with np.load(target) as data:
        assert data["A"].shape[0] == data["t"].shape[0]


def test_list_into_a_closed_pipe_is_quiet():
    proc = subprocess.run(f"{sys.executable} -m bench list | head -2", shell=True, capture_output=True,
                          text=True, timeout=120)
    assert len(proc.stdout.splitlines()) == 2
    assert "Traceback" not in proc.stderr and "BrokenPipe" not in proc.stderr


def test_run_prints_where_it_wrote(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["run", "--problem", "salute", "--solver", "pinv", "--out", str(out)]) == 0
    assert f"results in {out}" in capsys.readouterr().out


# --- regress and perf: a check that can fail --------------------------------------------------

@pytest.mark.parametrize("content, words", [
    ("[1, 2]", "expected a JSON object"),
    ('{"reference_s": 0.01, "solvers": {}}', "non-empty"),
    ('{"reference_s": 0.01, "solvers": {"pinv/numba/601": {"ratio": "fast"}}}', "needs a 'ratio' > 0"),
    ('{"solvers": {"a": {"ratio": 1}}}', "'reference_s' must be a number"),
    ("{broken", "not valid JSON"),
])
def test_malformed_baseline_is_named(tmp_path, content, words):
    from bench.studies.regress import regress

    path = tmp_path / "baseline.json"
    path.write_text(content)
    with pytest.raises(UsageError, match=words) as info:
        regress(path)
    assert str(path) in str(info.value)


def test_regress_fails_on_a_baseline_solver_not_measured(tmp_path, monkeypatch):
    from bench.studies import regress as module

    fake = {"reference_s": 1.0, "solvers": {"x": {"median_s": 1.0, "ratio": 1.0}}}
    monkeypatch.setattr(module, "measure", lambda repeats: fake)
    path = tmp_path / "b.json"
    path.write_text(json.dumps({"reference_s": 1.0, "solvers": {"x": {"ratio": 1.0}, "gone": {"ratio": 1.0}}}))
    assert module.regress(path) == 1
    path.write_text(json.dumps({"reference_s": 1.0, "solvers": {"x": {"ratio": 0.2}}}))
    assert module.regress(path) == 1  # 5x slower than its baseline ratio
    path.write_text(json.dumps({"reference_s": 1.0, "solvers": {"x": {"ratio": 1.0}}}))
    assert module.regress(path) == 0


def test_regress_catches_a_first_call_cost_in_the_harness_solve_time(tmp_path, monkeypatch):
    """The harness entries are a case's time_solve_s over its kernel's time in the same job: a one-time cost
    that lands in the solve time (here 4x the kernel) fails against a baseline where it was 1.2x."""
    from bench.studies import regress as module

    kernels = {k: {"median_s": 1e-3, "ratio": 0.5} for k in module.HARNESS_CASES.values()}
    monkeypatch.setattr(module, "harness_solve_s", lambda case, repeats: [4e-3, 4e-3, 9e-3])
    entries = module.harness_entries(kernels, 3)
    assert set(entries) == {f"harness/{c}" for c in module.HARNESS_CASES}
    assert all(e["ratio"] == pytest.approx(4.0) for e in entries.values())
    now = {"reference_s": 1.0, "solvers": {**kernels, **entries}}
    monkeypatch.setattr(module, "measure", lambda repeats: now)
    path = tmp_path / "b.json"
    path.write_text(json.dumps({"reference_s": 1.0, "solvers": {**kernels, **{k: {"ratio": 1.2} for k in entries}}}))
    assert module.regress(path) == 1
    path.write_text(json.dumps({"reference_s": 1.0, "solvers": {**kernels, **{k: {"ratio": 3.0} for k in entries}}}))
    assert module.regress(path) == 0


def test_factor_has_one_default():
    import inspect

    from bench.options import build_parser
    from bench.studies.regress import DEFAULT_FACTOR, regress

    assert inspect.signature(regress).parameters["factor"].default == DEFAULT_FACTOR == 3.0
    args = build_parser().parse_args(["regress"])
    assert args.factor == DEFAULT_FACTOR


def test_perf_exits_1_when_a_target_is_missed(monkeypatch, capsys):
    from bench.studies import perf as module

    Row = module.Row
    monkeypatch.setattr(module, "measure", lambda repeats, collocation: [Row("a", 2.0, 1.0), Row("b", 0.5, 1.0)])
    assert module.perf() == 1
    assert "MISSED" in capsys.readouterr().out
    monkeypatch.setattr(module, "measure", lambda repeats, collocation: [Row("b", 0.5, 1.0)])
    assert module.perf() == 0
    at_least = [Row("speed-up", 4000.0, 5000.0, unit="x", at_least=True)]
    monkeypatch.setattr(module, "measure", lambda repeats, collocation: at_least)
    assert module.perf() == 1


def test_perf_harness_on_a_problem_file_sets_each_case_run_alone_beside_its_kernel(monkeypatch, capsys):
    """``bench perf --harness --problem-file``: both exact kernels on each problem of the file, run alone
    through the harness and timed directly; a case whose harness time is far above its kernel's (here 10 s)
    is MISSED, exit 1."""
    from pathlib import Path

    from bench.studies import perf_files as module

    path = str(Path(__file__).parent / "data" / "tiny2dof.toml")
    module.harness_on_files(path, repeats=1)
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("tiny2dof_reach/")]
    assert len(lines) == len(module.FILE_CASES)
    for line in lines:  # both ratios measured: finite and positive
        ratios = [float(x) for x in re.findall(r"\(([0-9.]+)x\)", line)]
        assert len(ratios) == 2 and all(np.isfinite(ratios)) and min(ratios) > 0
    real = module.harness_rows
    monkeypatch.setattr(module, "harness_rows", lambda case, repeats, settings=None: [
        {**row, "time_solve_s": 10.0, "time_frame_median_s": 0.1} for row in real(case, repeats, settings)])
    assert module.harness_on_files(path, repeats=1) == 1
    assert capsys.readouterr().out.count("MISSED") == len(module.FILE_CASES)


# --- solver input: refused with its name, or a per-frame status -------------------------------

@pytest.fixture(scope="module")
def few(salute_frames):
    f = salute_frames
    return (f.A[:6].copy(), f.b[:6].copy(), f.lb[:6].copy(), f.ub[:6].copy())


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_pinv_refuses_bad_shapes_and_lower_bounds(few, backend):
    A, b, lb, ub = few
    solver = make_solver("pinv", backend)
    with pytest.raises(FrameError, match="ub has shape"):
        solver.solve_frames(A, b, lb, ub[:, :-1])
    with pytest.raises(FrameError, match="b has shape"):
        solver.solve_frames(A, b[:-1], lb, ub)
    with pytest.raises(FrameError, match="lb must be 0 .* frame 2, muscle 4"):
        lb2 = lb.copy()
        lb2[2, 4] = 0.3
        solver.solve_frames(A, b, lb2, ub)
    with pytest.raises(FrameError, match="ub < lb at frame 1"):
        ub2 = ub.copy()
        ub2[1, 0] = -1.0
        solver.solve_frames(A, b, lb, ub2)


@pytest.mark.parametrize("xi", [float("nan"), -1e9, 0.5])
def test_pinv_refuses_xi_outside_its_meaning(xi):
    with pytest.raises(UsageError, match="xi_Ncm2"):
        make_solver("pinv", "numba", xi_Ncm2=xi)


@pytest.mark.parametrize("name, backend", [("pinv", "numba"), ("pinv", "numpy"), ("qp_bounded", "dual_newton"),
                                           ("qp_bounded", "daqp"), ("qp_bounded", "osqp_warm"),
                                           ("nlp_p3", "dual_newton")])
def test_empty_batch(few, name, backend):
    A, b, lb, ub = (x[:0] for x in few)
    sol = make_solver(name, backend).solve_frames(A, b, lb, ub)
    assert sol.sigma_Ncm2.shape == (0, few[0].shape[2]) and len(sol.status) == 0


@pytest.mark.parametrize("name, backend", [("pinv", "numba"), ("pinv", "numpy"), ("qp_bounded", "dual_newton"),
                                           ("qp_bounded", "daqp"), ("nlp_p3", "dual_newton")])
def test_rank_deficient_frames_get_a_status_and_the_rest_solve(few, name, backend):
    """A zero row of A, a repeated row with another target, and A = 0: those frames get a
    status (no LinAlgError for the batch); the other frames are solved; scoring's exact
    optimum copes too."""
    from bench.harness.scoring import exact_optimum
    from solvers.method import run_open_loop

    A, b, lb, ub = (x.copy() for x in few)
    A[1, 2] = 0.0
    A[2, 3] = A[2, 1]
    b[2, 3] = b[2, 1] + 1.0
    A[3] = 0.0
    sol = make_solver(name, backend).solve_frames(A, b, lb, ub)
    status = [Status(s) for s in sol.status]
    assert all(status[f] in (Status.RANK_DEFICIENT, Status.INFEASIBLE) for f in (1, 2, 3)), status
    assert all(status[f] is Status.SOLVED for f in (0, 4, 5)), status

    from problems.frames import Frames

    zeros = np.zeros((6, 5))
    frames = Frames(t_s=np.arange(6.0), q_rad=zeros, qd_rad_s=zeros, qdd_rad_s2=zeros, f_hand_N=np.zeros((6, 3)),
                    A=A, b=b, lb=lb, ub=ub)
    run = run_open_loop(make_solver(name, backend), frames)
    opt = exact_optimum(run, 2.0)
    assert np.isfinite(opt[[0, 4, 5]]).all() and np.isnan(opt[[1, 2, 3]]).all()


def test_qpsolvers_backend_names_the_frame_it_judged(few):
    A, b, lb, ub = (x.copy() for x in few)
    b[4] *= 1e4  # out of reach
    sol = make_solver("qp_bounded", "daqp").solve_frames(A, b, lb, ub)
    assert Status(sol.status[4]) is Status.INFEASIBLE
    assert sol.messages[4].startswith("frame 4:")


@pytest.mark.parametrize("name, value, words", [
    ("BENCH_THREADS", "abc", ["BENCH_THREADS", "1 to 256"]),
    ("BENCH_THREADS", "0", ["BENCH_THREADS", "1 to 256"]),
    ("REDUNDANCY_BENCH_CACHE", "", ["REDUNDANCY_BENCH_CACHE", "empty"]),
    ("REDUNDANCY_BENCH_NO_OPENSIM", "maybe", ["REDUNDANCY_BENCH_NO_OPENSIM", "1 or 0"]),
    ("REDUNDANCY_BENCH_CACHE", "~nosuchuser_here/x", ["REDUNDANCY_BENCH_CACHE", "not a user"]),
])
def test_an_environment_variable_is_checked_like_an_option(monkeypatch, capsys, name, value, words):
    """Every environment variable the suite reads (problems/environment.py): a bad value is one line and
    exit 2 at the start of any command (BENCH_THREADS=abc had been a ValueError traceback mid-run)."""
    monkeypatch.setenv(name, value)
    capsys.readouterr()
    assert main(["list"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and all(w in err for w in words), err

"""The run's estimate, said before it starts, and an ETA that moves only by what it learns
(bench.harness.estimate); a worker's stderr comes back above the progress bar, not through it."""

import json
import math

import pytest

from bench.harness import estimate
from bench.harness.cases import Case
from bench.harness.run import run_cases
from bench.harness.settings import default_settings

ONE = ("salute/pinv[numba]/open_loop", "f1")
TWO = ("salute/qp_bounded[daqp]/open_loop", "f2")
THREE = ("salute/qp_bounded[osqp]/open_loop", "f3")


def test_a_case_is_estimated_from_this_machine_then_the_reference_then_its_method():
    history = {estimate.key(*ONE): {"wall_s": 2.0, "compile_s": 0.0}}
    reference = ({"salute/qp_bounded[daqp]/open_loop": {"wall_s": 5.0, "compile_s": 0.0}}, "CPU X, 2 CPUs")
    guess = estimate.estimate([ONE, TWO, THREE], history, reference)
    assert guess.seconds == {ONE[0]: 2.0, TWO[0]: 5.0, THREE[0]: 5.0}  # THREE: qp_bounded's known case
    assert guess.source == {ONE[0]: "here", TWO[0]: "reference", THREE[0]: "method"}
    assert guess.total_s == 12.0
    text = guess.describe(30.0)
    assert text.startswith("estimate: 42 s for 3 cases, compiles 30 s")
    assert "1 timed on this machine" in text and "1 from the reference run (CPU X, 2 CPUs)" in text


def test_the_same_case_with_other_settings_is_estimated_from_its_last_time_here():
    history = {estimate.key(ONE[0], "other"): {"wall_s": 4.0, "compile_s": 0.0}}
    guess = estimate.estimate([ONE], history, ({}, ""))
    assert guess.seconds == {ONE[0]: 4.0} and guess.source[ONE[0]] == "here"


def test_nothing_known_gives_no_estimate_rather_than_a_made_up_one():
    assert estimate.estimate([ONE], {}, ({}, "")) is None


def test_the_eta_moves_only_by_what_the_finished_cases_teach():
    history = {estimate.key(*c): {"wall_s": 10.0, "compile_s": 0.0} for c in (ONE, TWO, THREE)}
    guess = estimate.estimate([ONE, TWO, THREE], history, ({}, ""))
    assert guess.remaining_s() == 30.0  # nothing learnt yet: the estimate itself
    guess.finished(ONE[0], 10.0)  # as estimated: the ETA is the rest, unchanged in rate
    assert guess.remaining_s() == pytest.approx(20.0)
    guess.finished(TWO[0], 40.0)  # 4x slower than estimated: the ratio moves, damped by the prior weight
    ratio = (50.0 + estimate.PRIOR_WEIGHT_S) / (20.0 + estimate.PRIOR_WEIGHT_S)
    assert guess.ratio() == pytest.approx(ratio) and guess.remaining_s() == pytest.approx(10.0 * ratio)
    guess.finished(THREE[0], math.nan)  # a case without a time teaches nothing
    assert guess.remaining_s() == 0.0 and guess.ratio() == pytest.approx(ratio)


def test_a_damaged_or_foreign_record_is_no_estimate_and_no_error(tmp_path):
    path = tmp_path / "case-times.json"
    for text in ("{not json", "[1, 2]", json.dumps({"a": {"wall_s": "fast"}, "b": {"wall_s": -1}, "c": 3})):
        path.write_text(text)
        assert estimate.read_history(path) == {}
    estimate.record({"x@f": {"wall_s": 1.5, "compile_s": 0.0}}, path)  # written whole over the damaged one
    assert estimate.read_history(path) == {"x@f": {"wall_s": 1.5, "compile_s": 0.0}}


def test_a_finished_row_keeps_its_time_without_its_compile():
    kept = estimate.case_time({"wall_s": 50.0, "compile_s": 45.0, "status": "ok"})
    assert kept["wall_s"] == 5.0 and kept["compile_s"] == 45.0
    assert estimate.case_time({"wall_s": 3.0, "status": "timeout"}) is None  # killed: not its time


def test_a_run_records_its_cases_times_and_prints_its_estimate(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("REDUNDANCY_BENCH_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("REDUNDANCY_BENCH_CASE_TIMES")  # the cache folder's record, as a user has it
    cases = [Case("salute", "pinv", "numpy", "open_loop")]
    run_cases(cases, tmp_path / "a", default_settings(), resume=False, write_stresses=False, progress=True)
    recorded = estimate.read_history(tmp_path / "cache" / "case-times.json")
    (entry,) = [v for k, v in recorded.items() if k.startswith("salute/pinv[numpy]/open_loop@")]
    assert entry["wall_s"] > 0
    capsys.readouterr()
    run_cases(cases, tmp_path / "b", default_settings(), resume=False, write_stresses=False, progress=True)
    err = capsys.readouterr().err
    assert "estimate: " in err and "1 timed on this machine" in err
    man = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert man["wall_time_s"] > 0 and man["cases_run"] == 1


TALKER = """
import sys

from solvers.method import BaseMethod


class Talker(BaseMethod):
    name, description, backends, modes = "talker", "talks on stderr", {"default": "talks"}, ("open_loop",)

    def run(self, problem, backend, mode, settings, workdir):
        print("compiling talker.so with gcc (once)", file=sys.stderr)
        sys.stderr.write("half a line, ")
        sys.stderr.write("then its end\\n")
        raise RuntimeError("done talking")


METHODS = [Talker()]
"""


def test_what_a_case_worker_writes_to_stderr_comes_back_line_by_line_to_the_log(tmp_path, plugin):
    from bench.harness.worker import CaseFailed, CaseRunner

    plugin("talker_methods", TALKER)
    lines = []
    with CaseRunner(log=lines.append) as runner, pytest.raises(CaseFailed, match="done talking"):
        runner.run(Case("salute", "talker", "default", "open_loop"), default_settings(), tmp_path / "w", 120)
    assert lines == ["compiling talker.so with gcc (once)", "half a line, then its end"]


def test_a_worker_line_is_written_above_the_bar_not_through_it(tmp_path):
    """A method's stderr (the collocation compiler's announcement) reaches the harness's log as whole lines,
    in order, before the case's reply."""
    import multiprocessing as mp

    from bench.harness.worker import _Lines

    parent, child = mp.Pipe()
    stream = _Lines(child, open(tmp_path / "fallback", "w"))
    assert stream.encoding == "utf-8" and stream.writable() and not stream.isatty()  # asked of a stderr
    stream.write("compiling collocation_point_x.so with gcc ")
    stream.write("(about 45 s)\nsecond line\npartial")
    stream.flush()
    stream.send(("ok", None))
    got = []
    while parent.poll(1):
        got.append(parent.recv())
    assert got == [("log", "compiling collocation_point_x.so with gcc (about 45 s)"), ("log", "second line"),
                   ("log", "partial"), ("ok", None)]


def test_cases_run_two_at_a_time_take_half_the_estimate():
    history = {estimate.key(*c): {"wall_s": 10.0, "compile_s": 0.0} for c in (ONE, TWO)}
    guess = estimate.estimate([ONE, TWO], history, ({}, ""))
    guess.lanes = 2
    assert guess.total_s == 10.0 and guess.remaining_s() == 10.0
    assert "2 cases, 2 at a time" in guess.describe()


def test_with_two_lanes_our_cases_take_at_least_their_own_time():
    """Ours run one at a time (the tools' beside them): 30 s of ours and 10 s of a tool's take 30 s, not 20."""
    history = {estimate.key(*ONE): {"wall_s": 30.0, "compile_s": 0.0},
               estimate.key(*TWO): {"wall_s": 10.0, "compile_s": 0.0}}
    guess = estimate.estimate([ONE, TWO], history, ({}, ""))
    guess.tools = {TWO[0]}
    assert guess.total_s == 30.0
    guess.tools = {ONE[0]}  # a long tool case: the two share the time
    assert guess.total_s == 20.0 and "1 of them in a lane beside ours" in guess.describe()
    # compiles run in our lane while the other lane's first case runs: 30 s of them beside its 30 s
    assert guess.with_compiles_s(30.0) == 40.0  # our 10 s after them, the other lane's 30 s done by then
    guess.tools = {TWO[0]}
    assert guess.with_compiles_s(30.0) == 60.0  # our 30 s after the compiles
    guess.tools = None
    assert guess.with_compiles_s(30.0) == 70.0  # one lane: all in a row


def test_the_newest_entry_of_a_case_wins_whatever_its_settings():
    history = {estimate.key(ONE[0], "zzz"): {"wall_s": 9.0, "at": 100},
               estimate.key(ONE[0], "aaa"): {"wall_s": 3.0, "at": 200}}
    guess = estimate.estimate([(ONE[0], "other")], history, ({}, ""))
    assert guess.seconds[ONE[0]] == 3.0


def test_the_machine_line_names_the_cpu_and_its_vector_extensions(monkeypatch):
    from bench.harness.provenance import VECTOR_FLAGS, cpu_features, machine_line

    monkeypatch.setenv("NUMBA_CPU_NAME", "generic")
    feats = cpu_features()
    assert set(feats["vector_extensions"]) <= set(VECTOR_FLAGS) and feats["numba_target"] == "generic"
    line = machine_line()
    assert line.startswith(f"machine: {feats['cpu']} ({feats['cpu_count']} CPUs); vector extensions: ")
    assert "numba target generic" in line
    flags = open("/proc/cpuinfo").read() if __import__("os").path.exists("/proc/cpuinfo") else ""
    if " avx2 " in flags:
        assert "avx2" in feats["vector_extensions"]


def test_a_case_never_run_is_scaled_by_how_long_its_problems_other_cases_take():
    """dc_p3 never ran on the user's model: its arm time times the model's median ratio over the cases known
    on both (SO and the QP: 10x and 30x the arm's) = 2 s x 20."""
    history = {estimate.key(c, "f"): {"wall_s": w, "compile_s": 0.0} for c, w in (
        ("salute/opensim_so[none]/open_loop", 1.0), ("salute/qp_bounded[daqp]/open_loop", 0.1),
        ("salute/dc_p3[trapezoidal]/trajectory", 2.0), ("knee/opensim_so[none]/open_loop", 10.0),
        ("knee/qp_bounded[daqp]/open_loop", 3.0))}
    case = ("knee/dc_p3[trapezoidal]/trajectory", "f")
    guess = estimate.estimate([case], history, ({}, ""))
    assert guess.source[case[0]] == "scaled"
    assert guess.seconds[case[0]] == pytest.approx(2.0 * 20.0)
    assert "scaled by how long their problem's other cases take" in guess.describe()


def test_the_eta_learns_each_problems_own_pace():
    """A user's model whose first case takes 10x its estimate scales its own other cases by about that, the
    arm's by what the arm's cases taught (here: as estimated)."""
    cases = [("knee/a[x]/open_loop", "f"), ("knee/b[x]/open_loop", "f"), ("salute/a[x]/open_loop", "f"),
             ("salute/b[x]/open_loop", "f")]
    history = {estimate.key(*c): {"wall_s": 10.0, "compile_s": 0.0} for c in cases}
    guess = estimate.estimate(cases, history, ({}, ""))
    guess.finished("salute/a[x]/open_loop", 10.0)
    guess.finished("knee/a[x]/open_loop", 100.0)
    w = estimate.PRIOR_WEIGHT_S
    knee = (100.0 + w * (10.0 + w) / (10.0 + w)) / (10.0 + w)  # from the arm's ratio (1) and its own case
    salute = (10.0 + w * (100.0 + w) / (10.0 + w)) / (10.0 + w)  # from the knee's ratio and its own case
    assert guess.problem_ratio("knee") == pytest.approx(knee)
    assert guess.problem_ratio("salute") == pytest.approx(salute)
    assert guess.remaining_s() == pytest.approx(10.0 * knee + 10.0 * salute)


def test_a_short_first_case_of_a_problem_does_not_undo_what_the_run_learnt():
    """Cases of the arm took 3x their estimate; a first case of the user's model that took its 0.2 s estimate
    leaves its other cases' ETA where the run had it (it moves by 0.2 s of evidence, not back to 1)."""
    cases = [("salute/a[x]/open_loop", "f"), ("knee/a[x]/open_loop", "f"), ("knee/b[x]/open_loop", "f")]
    history = {estimate.key(*cases[0]): {"wall_s": 100.0, "compile_s": 0.0},
               estimate.key(*cases[1]): {"wall_s": 0.2, "compile_s": 0.0},
               estimate.key(*cases[2]): {"wall_s": 100.0, "compile_s": 0.0}}
    guess = estimate.estimate(cases, history, ({}, ""))
    guess.finished("salute/a[x]/open_loop", 300.0)
    before = guess.remaining_s()
    guess.finished("knee/a[x]/open_loop", 0.2)
    assert guess.remaining_s() == pytest.approx(before - 0.2 * guess.ratio(), rel=0.02)


def test_cases_too_short_to_measure_a_problem_do_not_scale_its_estimates():
    history = {estimate.key(c, "f"): {"wall_s": w, "compile_s": 0.0} for c, w in (
        ("salute/qp[x]/open_loop", 0.01), ("salute/dc[x]/trajectory", 2.0), ("knee/qp[x]/open_loop", 0.0))}
    guess = estimate.estimate([("knee/dc[x]/trajectory", "f")], history, ({}, ""))
    assert guess.source["knee/dc[x]/trajectory"] == "method" and guess.seconds["knee/dc[x]/trajectory"] == 2.0


@pytest.mark.parametrize("seconds, text", [(44.4, "44 s"), (89.4, "89 s"), (89.6, "1 min 30 s"), (119.6, "2 min 00 s"),
                                           (125.0, "2 min 05 s"), (3599.7, "60 min 00 s")])
def test_a_duration_is_rounded_before_it_is_split_into_minutes_and_seconds(seconds, text):
    """The bar once read '~1 min 60 s left' (119.6 s split first, then rounded)."""
    assert estimate.duration(seconds) == text

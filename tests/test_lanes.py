"""Two lanes (bench.harness.run): our cases one at a time, the cases of methods that declare ``runs_beside``
(OpenSim's tools, our collocation) beside them in a worker of their own; every case's row kept, each once."""

import json
import os

import pandas as pd
import pytest

from bench.harness.cases import Case
from bench.harness.run import TWO_LANES, lanes, run_cases
from bench.harness.settings import default_settings
from problems.errors import UsageError

TOOLS = '''
import json
import os
import time
from pathlib import Path

from solvers.method import BaseMethod
from solvers.registry import get_method


class SlowTool(BaseMethod):
    """An external program's stand-in: it waits (a process of its own), then answers as the exact QP does."""

    name, description, backends, modes = "slow_tool", "waits, then the exact QP", {"default": "waits"}, ("open_loop",)
    runs_beside = True

    def run(self, problem, backend, mode, settings, workdir):
        start = time.time()
        Path(os.environ["SLOW_TOOL_LOG"], problem.name + ".started").touch()
        time.sleep(4.0)
        Path(os.environ["SLOW_TOOL_LOG"], problem.name + ".json").write_text(json.dumps([start, time.time()]))
        return get_method("qp_bounded").run(problem, "dual_newton_numpy", mode, settings, workdir)


class EveryCpu(BaseMethod):
    """A solver that takes every CPU (MocoInverse's stand-in): it waits, then answers as the exact QP does."""

    name, description, backends, modes = "every_cpu", "waits alone", {"default": "waits"}, ("open_loop",)
    takes_every_cpu = True

    def run(self, problem, backend, mode, settings, workdir):
        start = time.time()
        time.sleep(2.0)
        Path(os.environ["SLOW_TOOL_LOG"], "alone_" + problem.name + ".json").write_text(
            json.dumps([start, time.time()]))
        return get_method("qp_bounded").run(problem, "dual_newton_numpy", mode, settings, workdir)


METHODS = [SlowTool(), EveryCpu()]
'''


@pytest.fixture
def slow_tool(plugin):
    plugin("slow_tool_methods", TOOLS)


CASES = [Case("salute", "slow_tool", "default", "open_loop"), Case("salute", "pinv", "numba", "open_loop"),
         Case("salute_loaded", "slow_tool", "default", "open_loop"),
         Case("salute_load_step", "slow_tool", "default", "open_loop")]
two_cpus = pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="one CPU: the harness runs one lane")


@two_cpus
def test_the_tools_lane_runs_beside_ours_and_every_row_is_kept_once(tmp_path, slow_tool, monkeypatch):
    monkeypatch.setenv("SLOW_TOOL_LOG", str(tmp_path))
    assert lanes([(c, "") for c in CASES], in_process=False) == 2
    df = run_cases(CASES, tmp_path / "o", default_settings(), resume=False, write_stresses=False, progress=False)
    summary = pd.read_csv(tmp_path / "o" / "summary.csv")
    assert sorted(summary["case_id"]) == sorted(c.id for c in CASES) and len(df) == len(CASES)
    assert (summary["status"] == "ok").all() and (summary["timing"] == TWO_LANES).all()
    # 12 s of the tools' waits: our lane, done with its one case well before, took one of them, so that two
    # waits overlapped in time (one lane alone would have run them one after another)
    spans = sorted(json.loads((tmp_path / f"{p}.json").read_text())
                   for p in ("salute", "salute_loaded", "salute_load_step"))
    assert any(later[0] < earlier[1] for earlier, later in zip(spans, spans[1:])), spans


@two_cpus
def test_one_lane_when_asked_in_process_or_with_nothing_to_put_beside(monkeypatch, slow_tool):
    pending = [(c, "") for c in CASES]
    assert lanes(pending, in_process=True) == 1
    assert lanes([p for p in pending if p[0].solver != "slow_tool"], in_process=False) == 1  # ours alone
    assert lanes([p for p in pending if p[0].solver == "slow_tool"], in_process=False) == 1
    monkeypatch.setenv("REDUNDANCY_BENCH_LANES", "1")
    assert lanes(pending, in_process=False) == 1
    monkeypatch.setenv("REDUNDANCY_BENCH_LANES", "3")
    with pytest.raises(UsageError, match="REDUNDANCY_BENCH_LANES='3': expected 1"):
        lanes(pending, in_process=False)


def test_one_lane_runs_one_case_at_a_time(tmp_path, slow_tool, monkeypatch):
    monkeypatch.setenv("REDUNDANCY_BENCH_LANES", "1")
    monkeypatch.setenv("SLOW_TOOL_LOG", str(tmp_path))
    run_cases(CASES[:2], tmp_path / "o", default_settings(), resume=False, write_stresses=False, progress=False)
    assert (pd.read_csv(tmp_path / "o" / "summary.csv")["timing"] == "exclusive").all()


@two_cpus
def test_the_compiles_run_in_our_lane_while_the_other_lanes_first_case_runs(tmp_path, slow_tool, monkeypatch):
    """On a fresh machine the numba compiles take a minute; with two lanes they run in ours, beside the other
    lane's first case (which needs them only when it is scored), not before every case."""
    import time

    import bench.harness.run as run

    monkeypatch.setenv("SLOW_TOOL_LOG", str(tmp_path))
    spans = {}

    def compiling(needed, progress, log=None):
        spans["compile"] = [time.time()]
        # "compiles" until the other lane's first case has started (a minute at most: then the test fails)
        while not list(tmp_path.glob("*.started")) and time.time() - spans["compile"][0] < 60:
            time.sleep(0.05)
        spans["compile"].append(time.time())
        return {"a kernel": 3.0}

    monkeypatch.setattr(run, "_compile_first", compiling)
    run_cases(CASES, tmp_path / "o", default_settings(), resume=False, write_stresses=False, progress=False)
    waits = [json.loads((tmp_path / f"{p}.json").read_text()) for p in ("salute", "salute_loaded", "salute_load_step")]
    first_start = min(w[0] for w in waits)
    assert first_start < spans["compile"][1], (spans, waits)  # a tool's case ran while the compiles did
    manifest = json.loads((tmp_path / "o" / "manifest.json").read_text())
    assert manifest["compile_s"] == {"a kernel": 3.0}


@two_cpus
def test_a_case_that_takes_every_cpu_runs_alone(tmp_path, slow_tool, monkeypatch):
    """MocoInverse takes every CPU: with two lanes its case waits for the other lane's running case and the other
    lane starts none until it is done, so no case runs beside it."""
    monkeypatch.setenv("SLOW_TOOL_LOG", str(tmp_path))
    cases = [Case("salute", "slow_tool", "default", "open_loop"), Case("salute", "pinv", "numba", "open_loop"),
             Case("salute", "every_cpu", "default", "open_loop"),
             Case("salute_loaded", "slow_tool", "default", "open_loop")]
    run_cases(cases, tmp_path / "o", default_settings(), resume=False, write_stresses=False, progress=False)
    assert (pd.read_csv(tmp_path / "o" / "summary.csv")["status"] == "ok").all()
    alone = json.loads((tmp_path / "alone_salute.json").read_text())
    for name in ("salute", "salute_loaded"):
        start, end = json.loads((tmp_path / f"{name}.json").read_text())
        assert end <= alone[0] or start >= alone[1], (name, (start, end), alone)

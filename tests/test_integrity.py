"""Nothing lost, nothing corrupted: time limits that stop only the method's work (in a worker
process the harness kills), crashes that become rows, interruptions at any moment of writing,
damaged files named and repaired."""

import os
import subprocess
import sys
import textwrap
import threading
import time

import pandas as pd
import pytest

from bench.cases import Case
from bench.cli import run_cases
from bench.settings import default_settings
from bench.store import Store
from solvers import registry

MISBEHAVING = '''
import os
import signal
import subprocess
import sys
import time

from solvers.method import BaseMethod


class Sleeper(BaseMethod):
    name, description, backends, modes = "sleeper", "sleeps", {"default": "sleeps"}, ("open_loop",)

    def run(self, problem, backend, mode, settings, workdir):
        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
        (workdir / "grandchild.pid").write_text(str(child.pid))
        time.sleep(120)


class Crasher(BaseMethod):
    name, description, backends, modes = "crasher", "bus error", {"default": "dies"}, ("open_loop",)

    def run(self, problem, backend, mode, settings, workdir):
        os.kill(os.getpid(), signal.SIGBUS)


class Raiser(BaseMethod):
    name, description, backends, modes = "raiser", "raises", {"default": "raises"}, ("open_loop",)

    def run(self, problem, backend, mode, settings, workdir):
        raise RuntimeError("a bug in the method")


METHODS = [Sleeper(), Crasher(), Raiser()]
'''


@pytest.fixture
def misbehaving(tmp_path, monkeypatch):
    (tmp_path / "misbehaving_methods.py").write_text(MISBEHAVING)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(registry, "_METHODS", dict(registry.methods()))
    registry.register_module("misbehaving_methods")
    yield
    sys.modules.pop("misbehaving_methods", None)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as fh:  # a zombie is not running
        return fh.read().split()[2] != "Z"


def test_time_limit_below_a_second_stops_the_method_and_what_it_started(tmp_path, misbehaving):
    settings = default_settings()
    settings["case_time_limit_s"] = 0.4
    cases = [Case("salute", "sleeper", "default", "open_loop"),
             Case("salute", "crasher", "default", "open_loop"),
             Case("salute", "raiser", "default", "open_loop"),
             Case("salute", "qp_bounded", "dual_newton", "open_loop")]
    out = tmp_path / "out"
    t0 = time.perf_counter()
    run_cases(cases, out, settings, resume=False, write_stresses=False, progress=False)
    elapsed = time.perf_counter() - t0
    s = pd.read_csv(out / "summary.csv").set_index("case_id")
    sleeper, crasher, raiser, qp = (s.loc[c.id] for c in cases)
    assert sleeper["status"] == "timeout" and "0.4 s" in sleeper["message"]
    assert crasher["status"] == "error" and "SIGBUS" in crasher["message"]
    assert raiser["status"] == "error" and "RuntimeError: a bug in the method" in raiser["message"]
    assert qp["status"] == "ok"  # the run goes on, in a fresh worker
    assert elapsed < 60  # the 120 s sleep was stopped
    pid = int((out / "grandchild.pid").read_text())
    deadline = time.monotonic() + 5
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(pid), "the method's own child process outlived the time limit"
    # the timed-out case left a row only: no frames, nothing half written
    assert not list(Store(out).dir.glob(".*tmp*"))
    frames = pd.read_csv(out / "frames.csv")
    assert set(frames["case_id"]) == {cases[3].id}


def test_time_limit_works_off_the_main_thread(tmp_path, misbehaving):
    settings = default_settings()
    settings["case_time_limit_s"] = 0.3
    box = {}

    def work():
        box["df"] = run_cases([Case("salute", "sleeper", "default", "open_loop")], tmp_path, settings,
                              resume=False, write_stresses=False, progress=False)

    thread = threading.Thread(target=work)
    thread.start()
    thread.join(60)
    assert not thread.is_alive()
    assert list(box["df"]["status"]) == ["timeout"]


KILLER = '''
import os, signal, sys
from pathlib import Path
import pyarrow.parquet as pq

from bench.cases import Case
from bench.cli import run_cases
from bench.settings import default_settings

out, kill_at = Path(sys.argv[1]), int(sys.argv[2])
calls = []
real = pq.write_table


def write_then_die(table, where, *args, **kwargs):
    calls.append(where)
    if len(calls) == kill_at:  # half a file written under its temporary name, then SIGKILL
        with open(where, "wb") as fh:
            fh.write(b"PAR1" + b"x" * 1000)
        os.kill(os.getpid(), signal.SIGKILL)
    return real(table, where, *args, **kwargs)


pq.write_table = write_then_die
cases = [Case(p, s, "dual_newton", "open_loop") for p in ("salute", "salute_loaded")
         for s in ("qp_nonneg", "qp_bounded")]
run_cases(cases, out, default_settings(), resume=False, write_stresses=True, progress=False)
'''


def _cases():
    return [Case(p, s, "dual_newton", "open_loop") for p in ("salute", "salute_loaded")
            for s in ("qp_nonneg", "qp_bounded")]


def _tables(out):
    summary = pd.read_csv(out / "summary.csv")
    frames = pd.read_csv(out / "frames.csv")
    store = Store(out).frames()
    timing = [c for c in summary.columns if c.startswith("time") or c == "wall_s"]
    return (summary.drop(columns=timing), frames.drop(columns=["time_s"]),
            store.drop(columns=["time_s"]))


@pytest.mark.parametrize("kill_at", [1, 3])
def test_sigkill_while_writing_then_resume_gives_a_clean_runs_rows(tmp_path, kill_at):
    clean = tmp_path / "clean"
    run_cases(_cases(), clean, default_settings(), resume=False, write_stresses=True, progress=False)
    out = tmp_path / "killed"
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(KILLER), str(out), str(kill_at)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == -9, proc.stderr
    stored = list((out / "cases").glob("*.parquet"))
    assert len(stored) == kill_at - 1  # the case being written is not there, even in part
    ran = run_cases(_cases(), out, default_settings(), resume=True, write_stresses=True, progress=False)
    assert len(ran) == len(_cases()) - (kill_at - 1)
    assert not list((out / "cases").glob(".*tmp*")), "resume leaves no temporary files behind"
    for got, want in zip(_tables(out), _tables(clean)):
        pd.testing.assert_frame_equal(got.reset_index(drop=True), want.reset_index(drop=True),
                                      check_exact=False, rtol=1e-12)

"""Nothing lost, nothing corrupted: time limits that stop only the method's work (in a worker
process the harness kills), crashes that become rows, interruptions at any moment of writing,
damaged files named and repaired."""

import os
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pandas as pd
import pytest

from bench.harness.cases import Case
from bench.harness.run import run_cases
from bench.harness.settings import default_settings
from bench.harness.store import Store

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
        workdir.mkdir(parents=True, exist_ok=True)  # the case's own folder (bench.harness.output.case_workdir)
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
def misbehaving(plugin):
    plugin("misbehaving_methods", MISBEHAVING)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as fh:  # a zombie is not running
        return fh.read().split()[2] != "Z"


def test_time_limit_below_a_second_stops_the_method_and_what_it_started(tmp_path, misbehaving):
    settings = default_settings()
    settings = settings.with_overrides({"case_time_limit_s": 0.4})
    cases = [Case("salute", "sleeper", "default", "open_loop"),
             Case("salute", "crasher", "default", "open_loop"),
             Case("salute", "raiser", "default", "open_loop"),
             # its own limit: a fresh worker first builds the problem, which takes longer than 0.4 s
             Case.make("salute", "qp_bounded", "dual_newton", "open_loop", {"case_time_limit_s": 120.0})]
    out = tmp_path / "out"
    run_cases(cases, out, settings, resume=False, write_stresses=False, progress=False)
    s = pd.read_csv(out / "summary.csv").set_index("case_id")
    sleeper, crasher, raiser, qp = (s.loc[c.id] for c in cases)
    assert sleeper["status"] == "timeout" and "0.4 s" in sleeper["message"]
    assert crasher["status"] == "error" and "SIGBUS" in crasher["message"]
    assert raiser["status"] == "error" and "RuntimeError: a bug in the method" in raiser["message"]
    assert qp["status"] == "ok"  # the run goes on, in a fresh worker
    import tarfile

    with tarfile.open(next(out.glob("opensim/salute__sleeper__*.tar.xz"))) as tar:  # its folder, packed after the run
        pid = int(tar.extractfile(next(m for m in tar.getmembers() if m.name.endswith("grandchild.pid"))).read())
    deadline = time.monotonic() + 5
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(pid), "the method's own child process outlived the time limit"
    # the timed-out case left a row only: no frames, nothing half written
    assert not list(Store(out).dir.glob(".*tmp*"))
    frames = Store(out).frames_table()
    assert set(frames["case_id"]) == {cases[3].id}


def test_time_limit_works_off_the_main_thread(tmp_path, misbehaving):
    settings = default_settings()
    settings = settings.with_overrides({"case_time_limit_s": 0.3})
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

from bench.harness.cases import Case
from bench.harness.run import run_cases
from bench.harness.settings import default_settings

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
    frames = Store(out).frames_table()
    store = Store(out).frames()
    timing = [c for c in summary.columns if c.startswith("time") or c == "wall_s"]
    return (summary.drop(columns=timing), frames.drop(columns=["time_s"]),
            store.drop(columns=["time_s", "run:answer.time_frame_s"]))  # the run's own per-frame times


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


# --- damaged files: named, repaired from the store, or rerun ---------------------------------

def _two_cases():
    return [Case("salute", "qp_bounded", "dual_newton", "open_loop"),
            Case("salute", "pinv", "numpy", "open_loop")]


def test_cut_summary_is_rebuilt_from_the_store_with_a_warning(tmp_path, capsys):
    from bench.report import build

    run_cases(_two_cases(), tmp_path, default_settings(), resume=False, write_stresses=False, progress=False)
    whole = pd.read_csv(tmp_path / "summary.csv")
    text = (tmp_path / "summary.csv").read_text()
    (tmp_path / "summary.csv").write_text(text[: len(text) - len(text.splitlines()[-1]) // 2 - 1])
    capsys.readouterr()
    build(tmp_path, with_plots=False)
    assert str(tmp_path / "summary.csv") in capsys.readouterr().err
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "summary.csv"), whole)
    # cut after the key: resume does not take the case for done; the store decides
    (tmp_path / "summary.csv").write_text(text.splitlines()[0] + "\n" + whole["case_id"][0] + ",salute\n")
    ran = run_cases(_two_cases(), tmp_path, default_settings(), resume=True, write_stresses=False,
                    progress=False)
    assert len(ran) == 0
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "summary.csv").drop(columns="wall_s"),
                                  whole.drop(columns="wall_s"))


def test_damaged_case_file_is_named_and_rerun_by_resume(tmp_path, capsys):
    from bench.report import build

    cases = _two_cases()
    run_cases(cases, tmp_path, default_settings(), resume=False, write_stresses=False, progress=False)
    victim = Store(tmp_path).path(cases[1])
    victim.write_bytes(victim.read_bytes()[:200])
    capsys.readouterr()
    build(tmp_path, with_plots=False)
    err = capsys.readouterr().err
    assert str(victim) in err and "--resume" in err
    ran = run_cases(cases, tmp_path, default_settings(), resume=True, write_stresses=False, progress=False)
    assert list(ran["case_id"]) == [cases[1].id]
    assert list(pd.read_csv(tmp_path / "summary.csv")["case_id"]) == [c.id for c in cases]


@pytest.mark.parametrize("field", [b'"gap_p2_pct": ', b'"status": "', b"stress_"])
def test_one_changed_byte_in_a_case_files_footer_is_seen_and_rerun(tmp_path, capsys, field):
    """C7: a digit of the summary row in a case file's footer (no page checksum covers it) changed: it had
    shown in summary.csv as valid (gap_p2_pct 0.0654 -> 7.0654) and --resume kept it.  The footer's digest
    (row, kept run, column names and types) names the file, leaves it out and --resume reruns its case;
    summary.csv then says what the rerun found."""
    from bench.report import build

    cases = _two_cases()
    run_cases(cases, tmp_path, default_settings(), resume=False, write_stresses=True, progress=False)
    whole = pd.read_csv(tmp_path / "summary.csv")
    victim = Store(tmp_path).path(cases[1])
    data = bytearray(victim.read_bytes())
    k = data.rindex(field) + len(field)  # the footer's copy (the last one)
    while not chr(data[k]).isalnum():
        k += 1
    data[k] = ord("7") if data[k] != ord("7") else ord("8")
    victim.write_bytes(bytes(data))
    capsys.readouterr()
    build(tmp_path, with_plots=False)
    err = capsys.readouterr().err
    assert str(victim) in err and "digest" in err
    ran = run_cases(cases, tmp_path, default_settings(), resume=True, write_stresses=True, progress=False)
    assert list(ran["case_id"]) == [cases[1].id]
    again = pd.read_csv(tmp_path / "summary.csv")
    pd.testing.assert_series_equal(again["gap_p2_pct"], whole["gap_p2_pct"])
    assert list(again["status"]) == list(whole["status"])


def test_damaged_summary_without_a_store_is_an_error_naming_it(tmp_path):
    from bench.report import build
    from problems.errors import UsageError

    run_cases(_two_cases(), tmp_path, default_settings(), resume=False, write_stresses=False, progress=False)
    import shutil

    shutil.rmtree(tmp_path / "cases")
    (tmp_path / "summary.csv").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(UsageError, match=str(tmp_path / "summary.csv")):
        build(tmp_path, with_plots=False)


def test_damaged_manifest_is_named_and_the_report_goes_on(tmp_path, capsys):
    from bench.report import build

    run_cases(_two_cases(), tmp_path, default_settings(), resume=False, write_stresses=False, progress=False)
    (tmp_path / "manifest.json").write_text("{not json")
    capsys.readouterr()
    assert build(tmp_path, with_plots=False).exists()
    assert str(tmp_path / "manifest.json") in capsys.readouterr().err


# --- one output folder, one run; resume keeps the history -------------------------------------

def test_second_run_on_a_locked_folder_refuses_in_one_line(tmp_path, capsys):
    from bench.cli import main
    from bench.harness import output

    out = tmp_path / "out"
    out.mkdir()
    with output.locked(out):
        rc = main(["run", "--problem", "salute", "--solver", "pinv", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "in use by another run" in err[0]
    assert not (out / "cases").exists()


def test_concurrent_processes_on_one_out(tmp_path):
    """Two real `bench run` processes on one folder: one runs, the other refuses (exit 2)."""
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "bench", "run", "--problem", "salute", "salute_loaded", "salute_load_step",
           "--solver", "qp_bounded", "--backend", "daqp", "--mode", "tracking", "--out", str(out)]
    first = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (out / "manifest.json").exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    second = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    first.communicate(timeout=600)
    assert first.returncode == 0
    assert second.returncode == 2 and "in use by another run" in second.stderr
    assert len(pd.read_csv(out / "summary.csv")) == 3
    assert len(Store(out).frames_table()) == 3 * 601


def test_new_folders_never_collide(tmp_path):
    from bench.harness.output import default_out_dir

    made = {default_out_dir(tmp_path) for _ in range(3)}
    assert len(made) == 3


def test_resume_without_out_takes_the_latest_run_or_refuses(tmp_path, monkeypatch, capsys):
    from bench.cli import main
    from bench.harness import output

    monkeypatch.chdir(tmp_path)
    assert main(["all", "--resume", "--problem", "salute", "--quick", "--no-plots"]) == 2
    assert "no earlier run" in capsys.readouterr().err
    assert not (tmp_path / "results").exists() or not any((tmp_path / "results").iterdir())
    first = output.default_out_dir(tmp_path / "results")
    run_cases(_two_cases(), first, default_settings(), resume=False, write_stresses=False, progress=False)
    assert output.latest_out_dir(tmp_path / "results") == first


def test_resume_appends_to_the_manifest_history(tmp_path):
    import json

    run_cases(_two_cases()[:1], tmp_path, default_settings(), resume=False, write_stresses=False, progress=False)
    original = json.loads((tmp_path / "manifest.json").read_text())
    run_cases(_two_cases(), tmp_path, default_settings(), resume=True, write_stresses=False, progress=False)
    now = json.loads((tmp_path / "manifest.json").read_text())
    assert now["date"] == original["date"] and now["command"] == original["command"]
    assert len(now["history"]) == 2 and now["history"][1]["resumed"]
    assert now["cases"] == [c.id for c in _two_cases()]


# --- the compile cache: a damaged library is rebuilt, an unwritable cache falls back ----------

def _tiny_build():
    import casadi as ca

    x = ca.SX.sym("x", 2)
    return [ca.Function("tiny_f", [x], [ca.sin(x) * x[0]])]


@pytest.fixture
def cache(tmp_path, monkeypatch):
    from solvers.trajectory import compiled

    if compiled.compiler() is None:
        pytest.skip("no C compiler on this machine")
    monkeypatch.setenv("REDUNDANCY_BENCH_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty", "no_checksum"])
def test_damaged_cached_library_is_rebuilt(cache, damage, capsys):
    from solvers.trajectory.compiled import compile_functions

    first, reason = compile_functions(_tiny_build, ["tiny_f"], b"tiny", "tiny")
    assert first is not None and not first.from_cache, reason
    lib = first.library
    data = lib.read_bytes()
    # Damage as an interrupted copy would: a new file under the name (this process still maps
    # the old one; cutting a mapped library in place would kill this very process).
    bad = {"truncate": data[: len(data) // 3], "garbage": b"\x7fELF" + b"\x00" * 64, "empty": b""}
    if damage in bad:
        tmp = lib.with_name("damaged.tmp")
        tmp.write_bytes(bad[damage])
        os.replace(tmp, lib)
    else:
        lib.with_name(lib.name + ".sha256").unlink()
    capsys.readouterr()
    again, reason = compile_functions(_tiny_build, ["tiny_f"], b"tiny", "tiny")
    assert again is not None and not again.from_cache, reason
    assert str(lib) in capsys.readouterr().err
    assert float(again.functions["tiny_f"]([1.0, 2.0])[1]) == pytest.approx(np.sin(2.0))
    third, _ = compile_functions(_tiny_build, ["tiny_f"], b"tiny", "tiny")
    assert third.from_cache


def test_unwritable_cache_falls_back_with_the_reason(cache, monkeypatch):
    from solvers.trajectory.compiled import compile_functions

    cache.mkdir()
    cache.chmod(0o500)
    try:
        if not os.access(cache, os.W_OK):  # read-only folder (not for root, who writes anyway)
            result, reason = compile_functions(_tiny_build, ["tiny_f"], b"tiny", "tiny")
            assert result is None and "cannot write the cache directory" in reason
    finally:
        cache.chmod(0o700)
    blocker = cache / "a_file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("REDUNDANCY_BENCH_CACHE", str(blocker / "cache"))  # cannot be created, even by root
    result, reason = compile_functions(_tiny_build, ["tiny_f"], b"tiny", "tiny")
    assert result is None and "cannot write the cache directory" in reason and str(blocker) in reason


def test_report_of_a_run_with_nothing_to_plot(tmp_path):
    from bench.report import build

    run_cases([Case("salute_heavy_reserves", "pinv", "numba", "open_loop")], tmp_path, default_settings(),
              resume=False, write_stresses=False, progress=False)
    text = build(tmp_path, with_plots=True).read_text()
    assert "skipped" in text and "no per-frame results to plot" in text


def test_damaged_frames_csv_without_a_store_is_named(tmp_path, capsys):
    import shutil

    from bench.report import build

    run_cases(_two_cases(), tmp_path, default_settings(), resume=False, write_stresses=False, progress=False)
    shutil.rmtree(tmp_path / "cases")
    (tmp_path / "frames.csv").write_bytes(b"\x00\xff\xfe")
    capsys.readouterr()
    assert build(tmp_path, with_plots=True).exists()
    assert str(tmp_path / "frames.csv") in capsys.readouterr().err

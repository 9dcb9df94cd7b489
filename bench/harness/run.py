"""The harness: runs cases into a results store, one after another or on a Dask engine.

:func:`run_cases` locks the output folder, writes the manifest, compiles the numba kernels where
this machine has none yet (announced), runs each pending case (its method in a worker process
the time limit kills, or on the engine), stores each whole case as it finishes, and derives
``summary.csv`` from the store.  The command line (``bench.cli``), the studies and the tests call
it; it imports no front end (CLI, report's plots)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import pandas as pd
from tqdm import tqdm

from bench.harness import estimate, output, provenance
from bench.harness.cases import Case
from bench.harness.execute import Job, Outcome, key_row, one_case
from bench.harness.metrics import summary_columns
from bench.harness.settings import Settings
from bench.harness.store import Store
from bench.harness.worker import CaseRunner
from problems.errors import UsageError


def run_cases(cases: list[Case], out: Path, settings: Settings, resume: bool, write_stresses: bool = True,
              progress: bool = True, in_process: bool = False, engine=None, csv: bool = False) -> pd.DataFrame:
    """Run cases, each method's own work in a worker process that is killed when the case's
    time limit passes (``bench.harness.worker``; ``in_process`` runs it here instead), one after
    another, or on ``engine`` (``bench.harness.engine.DaskEngine``: cases in parallel on a cluster).
    The output folder is locked for the run; this process alone writes the store, one whole
    case at a time (``bench.harness.store``); ``summary.csv`` (and with ``csv``, ``frames.csv`` and the
    OpenSim ``.sto`` files) are derived from it."""
    # absolute before anything is sent: a Dask worker runs in a folder of its own, maybe on another machine
    out = Path(out).absolute()
    output.check_run_folder(out)  # cases/ a file, summary.csv a folder: said now, not after the cases ran
    out.mkdir(parents=True, exist_ok=True)
    with output.locked(out):
        return _run_locked(cases, out, settings, resume, write_stresses, progress, in_process, engine, csv)


def _run_locked(cases, out: Path, settings: Settings, resume, write_stresses, progress, in_process, engine,
                csv: bool = False) -> pd.DataFrame:
    from problems.registry import model_names

    started = time.perf_counter()
    files = settings.problem_files
    models = {p: model_names(p, files) for p in dict.fromkeys(c.problem for c in cases)}
    dofs = {p: m["dofs"] for p, m in models.items()}
    muscles = {p: m["muscles"] for p, m in models.items()}
    man = provenance.manifest(settings.to_dict(), sys.argv)
    man["models"] = models  # each problem's coordinates, muscles and PCSA
    # every problem's names together (the columns of summary.csv and the plots' labels)
    man["dofs"] = list(dict.fromkeys(d for m in models.values() for d in m["dofs"]))
    man["muscles"] = list(dict.fromkeys(mu for m in models.values() for mu in m["muscles"]))
    man["pcsa_cm2"] = {k: v for m in models.values() for k, v in m["pcsa_cm2"].items()}
    man["engine"] = engine.describe() if engine is not None else "serial (one case at a time)"
    ids = [c.id for c in cases]
    if resume:
        Store(out).check_runs_format()  # before anything is written into it
        man = output.resumed_manifest(out, man)
        ids += [i for i in man.get("cases", []) if i not in set(ids)]
    man["cases"] = ids
    output.write_manifest(out, man)
    store = Store(out)
    store.remove_temporaries()
    if not resume:
        store.clear()
        for name in ("summary.csv", "frames.csv", "stresses.csv"):
            (out / name).unlink(missing_ok=True)
        output.clear_derived(out)  # an earlier run's sto/, emg.csv, archives and plots: not this run's
    rows = []

    def keep(case, fingerprint, outcome: Outcome, wall_s) -> None:
        row = outcome.row
        for key, value in case.params:  # a sweep's parameters as columns
            row[f"param_{key}"] = value
        row["settings_fingerprint"] = fingerprint
        row["wall_s"] = wall_s
        row.setdefault("timing", "exclusive")
        store.write(case, row, outcome.frames, outcome.run_meta)
        rows.append(row)

    pending = []
    for case in cases:
        try:
            fingerprint = case.fingerprint(settings)
        except Exception as exc:  # unknown method or setting: a row that says so
            failed = {**key_row(case), "status": "error", "message": f"{type(exc).__name__}: {exc}"}
            keep(case, "", Outcome(failed), 0.0)
            continue
        if not (resume and store.done(case, fingerprint)):
            pending.append((case, fingerprint))
    needed = _kernels_needed(cases)
    guess = estimate.estimate([(c.id, f) for c, f in pending]) if pending else None
    if guess is not None and engine is not None:
        guess.lanes = int(getattr(engine, "jobs", 1) or 1) if getattr(engine, "scheduler", None) is None else 1
    elif engine is None and lanes(pending, in_process) == 2:
        beside = sorted({c.solver for c, _ in pending if runs_beside(c)})
        man["engine"] = (f"two lanes: our cases one at a time, the single-threaded programs of {', '.join(beside)} "
                         "beside them on the other CPU (REDUNDANCY_BENCH_LANES=1: one case at a time)")
        if guess is not None:
            guess.tools = {c.id for c, _ in pending if runs_beside(c)}
    compiles = estimate.case_compiles([c.id for c, _ in pending]) if guess is not None else {}
    if guess is not None:
        guess.add_seconds(compiles)  # the collocation's C compile: in its case's lane, not before every case
        compiles_s = estimate.compile_estimate(needed, [c.id for c, _ in pending], collocation=False)
        man["estimate_s"] = round(guess.with_compiles_s(compiles_s), 1)  # kept: the estimate against what it took
        if progress:
            print(guess.describe(compiles_s), file=sys.stderr, flush=True)
    two = engine is None and lanes(pending, in_process) == 2
    man["compile_s"] = {}
    if not two:
        man["compile_s"] = _compile_first(needed, progress)
    timed: dict[str, dict] = {}

    def learn(case, row, wall_s) -> None:
        kept = estimate.case_time({**row, "wall_s": wall_s})
        if kept is not None:
            timed[estimate.key(case.id, row.get("settings_fingerprint", ""))] = kept
        if guess is not None:
            guess.finished(case.id, wall_s)

    def running(case) -> str:
        """The bar's postfix: the time left by the estimate as learnt so far, and the case running."""
        return case.id if guess is None else f"~{estimate.duration(guess.remaining_s())} left; {case.id}"

    bar = _bar(len(pending), progress)
    try:
        if engine is not None:
            for case, fingerprint, outcome, wall_s in engine.run(pending, settings, out, write_stresses, dofs,
                                                                  muscles, False):  # the bar is ours
                keep(case, fingerprint, outcome, wall_s)
                learn(case, outcome.row, wall_s)
                bar.set_postfix_str(running(case) + " done", refresh=False)  # in parallel: the last to finish
                bar.update(1)
        elif two:  # the compiles in our lane, while the other lane's first case runs beside them
            _two_lanes(pending, settings, out, write_stresses, dofs, muscles, bar, running,
                       lambda case, fingerprint, outcome, wall_s: (keep(case, fingerprint, outcome, wall_s),
                                                                    learn(case, outcome.row, wall_s)),
                       cost=(lambda case: guess.seconds.get(case.id, 0.0)) if guess is not None else None,
                       first_in_lane=set(compiles),
                       first=lambda: man["compile_s"].update(_compile_first(
                           needed, progress, log=lambda line: bar.write(line, file=sys.stderr))))
        else:
            problems: dict = {}
            with CaseRunner(log=lambda line: bar.write(line, file=sys.stderr)) as runner:
                for case, fingerprint in pending:
                    bar.set_postfix_str(running(case))
                    t0 = time.perf_counter()
                    job = Job(case, settings, out, write_stresses, tuple(dofs[case.problem]),
                              tuple(muscles[case.problem]))
                    outcome = one_case(job, problems, runner, in_process)
                    wall_s = time.perf_counter() - t0
                    keep(case, fingerprint, outcome, wall_s)
                    learn(case, outcome.row, wall_s)
                    bar.update(1)
    finally:  # what was timed is kept, an interrupted run's too; the bar ends its line (a message follows)
        bar.close()
        estimate.record(timed | {f"compile:{k}": {"wall_s": 0.0, "compile_s": round(v, 1)}
                                 for k, v in man["compile_s"].items()})
    export_tables(store, summary_columns(man["dofs"]), ids, csv)
    output.archive_opensim(out, [case for case, _ in pending])
    # how long this command took, set-up (compiles) and archives included: what report.md and the docs quote
    man["wall_time_s"] = round(time.perf_counter() - started, 1)
    man["cases_run"] = len(pending)
    output.write_manifest(out, man)
    return pd.DataFrame(rows)


def export_tables(store: Store, columns: list[str], order: list[str] | None, csv: bool) -> pd.DataFrame:
    """``summary.csv`` from the store; with ``csv`` also ``frames.csv`` and, for the cases of the
    backends that stand for their method, OpenSim ``.sto``/``.mot`` files (``out/sto/``)."""
    summary = store.export(columns, order=order, csv=csv)
    emg = emg_table(summary)
    path = store.out / "emg.csv"
    if len(emg):
        emg.to_csv(path, index=False)
        output.record_derived(store.out, [path])
    elif path.is_file() and output.is_run_folder(store.out):
        path.unlink()  # an earlier run's: no row carries EMG now
    if csv:  # every row (every method and backend), with its forces in OpenSim's layout
        try:
            man = output.read_manifest(store.out)
        except UsageError:
            man = {}
        models = man.get("models") or {}
        loads = summary["joint_loads"] if "joint_loads" in summary else pd.Series([None] * len(summary))
        for case_id, per_joint in zip(summary["case_id"], loads):
            case = Case.parse(case_id)
            try:
                frames = store.case_frames(case_id)
            except KeyError:
                continue
            bodies = ({j: v["body"] for j, v in json.loads(per_joint).items()} if isinstance(per_joint, str)
                      else None)
            # the force file with the problem's own PCSA in full (two models may name a muscle alike)
            pcsa = (models.get(case.problem) or {}).get("pcsa_cm2") or man.get("pcsa_cm2") or None
            if len(frames) and "t_s" in frames:
                output.write_sto(store.out, case, frames, pcsa, bodies)
    return summary


def emg_table(summary: pd.DataFrame) -> pd.DataFrame:
    """One row per case and EMG channel (``emg.csv``), from the summary's ``emg_by_channel``."""
    import json

    rows = []
    if "emg_by_channel" in summary:
        for _, row in summary.iterrows():
            text = row["emg_by_channel"]
            if not isinstance(text, str) or not text:
                continue
            for channel, values in json.loads(text).items():
                rows.append({k: row[k] for k in ("case_id", "problem", "solver", "backend", "mode")}
                            | {"channel": channel} | values)
    return pd.DataFrame(rows)


def runs_beside(case) -> bool:
    """Whether a case's method runs beside ours in a lane of its own: its case is one single-threaded
    program whose time is its own (OpenSim's SO and CMC, our collocation's IPOPT: the method says so,
    ``runs_beside``); an unknown method does not."""
    from solvers.registry import get_method

    try:
        return bool(getattr(get_method(case.solver), "runs_beside", False))
    except Exception:  # an unknown method: its row says so
        return False


def takes_every_cpu(case) -> bool:
    """Whether a case's method takes every CPU (MocoInverse's solver: ``takes_every_cpu``): with two lanes it
    runs alone."""
    from solvers.registry import get_method

    try:
        return bool(getattr(get_method(case.solver), "takes_every_cpu", False))
    except Exception:  # an unknown method: its row says so
        return False


def lanes(pending, in_process: bool) -> int:
    """2 where this machine has two CPUs or more, cases that run beside ours and others are both pending, and
    the cases run in worker processes (``REDUNDANCY_BENCH_LANES=1``: one case at a time); else 1."""
    import os

    from problems.environment import lanes_wanted

    wanted = lanes_wanted()  # a bad value is refused on every machine
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if in_process or cpus < 2 or wanted == 1:
        return 1
    tools = sum(runs_beside(case) for case, _ in pending)
    return 2 if 0 < tools < len(pending) else 1


#: The ``timing`` of every row of a two-lane run.
TWO_LANES = "two_lanes"



def _two_lanes(pending, settings, out: Path, write_stresses: bool, dofs, muscles, bar, running, done,
               cost=None, first=None, first_in_lane=frozenset()) -> None:
    """Two lanes, each with a worker process of its own: our cases one at a time in this thread, the cases
    of methods that run beside them (``runs_beside``: OpenSim's SO and CMC and our collocation, each one
    single-threaded program whose time is its own; MocoInverse, which takes every CPU, does not, and runs
    in our lane) in another, on the other CPU; when ours are done this lane takes the other lane's cases
    from the end of its queue.  So one per-frame case of ours runs at a time, beside at most one such
    program (measured: the exact QP's solve time on the salute, 1.41-1.51 ms beside CMC against
    1.57-1.65 ms alone).  ``first()``, if given, runs in this lane before its cases, once the other lane
    has started (the numba compiles: the other lane's cases do not need them until they are scored, and
    numba's compiler lock makes a scoring that comes first wait for them).
    ``done(case, fingerprint, outcome, wall_s)`` is called under a lock (the store has one writer at a
    time); an interruption stops both lanes, and a case cut short is not kept.  ``cost(case)``: its
    estimated time; the other lane's longest go first (and the shortest are left for this lane to take),
    so the lanes end together, but for ``first_in_lane`` (the cases that will compile the collocation's C
    code), which go before them."""
    import threading
    from collections import deque

    ours = deque(p for p in pending if not runs_beside(p[0]))
    tools = [p for p in pending if runs_beside(p[0])]
    # a case that compiles the collocation's C code first (its lane's other collocation cases then load the
    # library, and this lane never takes one while it compiles), then the longest
    tools.sort(key=lambda p: (p[0].id not in first_in_lane, -cost(p[0]) if cost is not None else 0.0))
    tools = deque(tools)
    lock, stop = threading.Lock(), threading.Event()
    cond = threading.Condition(lock)
    # a case of a method that takes every CPU (MocoInverse) runs alone: once one is due, the other lane starts
    # no new case, ours runs its other cases until the other lane's running one is done, then that case, so
    # that neither its time nor another's is shared (and neither lane waits idle while the other has work)
    every_cpu = {case.id for case, _ in pending if takes_every_cpu(case)}
    state = {"tools_busy": False, "want_alone": False}
    runners = {kind: CaseRunner(log=lambda line: bar.write(line, file=sys.stderr)) for kind in ("ours", "tools")}
    failure: list[BaseException] = []

    def take(kind: str):
        """(case, fingerprint) and whether it runs alone; (None, False) when this lane is done."""
        with cond:
            if kind == "tools":
                while state["want_alone"] and not stop.is_set():
                    cond.wait(0.2)
                if tools and not stop.is_set():
                    state["tools_busy"] = True
                    return tools.popleft(), False
                return None, False
            while not stop.is_set():
                alone = next((i for i, p in enumerate(ours) if p[0].id in every_cpu), None)
                if alone is None:
                    if ours:
                        return ours.popleft(), False
                    return (tools.pop(), False) if tools else (None, False)
                state["want_alone"] = True  # the other lane starts nothing new
                if not state["tools_busy"]:
                    item = ours[alone]
                    del ours[alone]
                    return item, True
                other = next((i for i, p in enumerate(ours) if p[0].id not in every_cpu), None)
                if other is not None:
                    item = ours[other]
                    del ours[other]
                    return item, False
                cond.wait(0.2)  # only cases that take every CPU left: the other lane's case finishes first
            return None, False

    def lane(kind: str) -> None:
        problems: dict = {}
        while not stop.is_set():
            item, alone = take(kind)
            if item is None:
                return
            case, fingerprint = item
            if kind == "ours":
                bar.set_postfix_str(running(case))
            t0 = time.perf_counter()
            job = Job(case, settings, out, write_stresses, tuple(dofs[case.problem]), tuple(muscles[case.problem]))
            try:
                outcome = one_case(job, problems, runners[kind])
            finally:
                with cond:
                    if alone:
                        state["want_alone"] = False
                    if kind == "tools":
                        state["tools_busy"] = False
                    cond.notify_all()
            wall_s = time.perf_counter() - t0
            if stop.is_set():  # cut short by an interruption: not this case's answer
                return
            outcome.row["timing"] = TWO_LANES
            with lock:
                done(case, fingerprint, outcome, wall_s)
                bar.update(1)

    def tool_lane() -> None:
        try:
            lane("tools")
        except BaseException as exc:  # kept for the main thread, which raises it; this lane's cases stop
            failure.append(exc)
            stop.set()
        finally:
            runners["tools"].stop()

    thread = threading.Thread(target=tool_lane, name="bench-tool-lane", daemon=True)
    thread.start()
    interrupted = True
    try:
        if first is not None:
            first()
        lane("ours")
        thread.join()
        interrupted = False
    finally:
        stop.set()
        if interrupted:  # Ctrl-C or an error here: both workers killed at once, the tool lane cleans up its own
            runners["tools"].kill_now()
        runners["ours"].stop(kill=interrupted)
        thread.join(30)
    if failure:
        raise failure[0]


def _kernels_needed(cases) -> tuple:
    """The compiled kernels (``solvers.kernels.precompile.Kernel``) the cases' methods declare for their
    backends, and what scoring needs for every case."""
    from solvers.kernels.precompile import SCORING
    from solvers.registry import get_method

    needed = {k.module: k for k in SCORING}
    for solver, backend in sorted({(c.solver, c.backend) for c in cases}):
        try:
            method = get_method(solver)
        except UsageError:
            continue  # an unknown method: its row says so
        needed.update((k.module, k) for k in getattr(method, "kernels", lambda _backend: ())(backend))
    return tuple(needed.values())


def _compile_first(needed: tuple, progress: bool, log=None) -> dict[str, float]:
    """On a new machine, compile the numba kernels here, announced and timed, before any case of our
    lane starts; the case processes then load them from the cache.  Returns each compile's time (s).
    ``log``: where the announcements go (above a running progress bar); standard error by default."""
    from solvers.kernels.precompile import compile_kernels

    def say(msg: str) -> None:  # always: a minute's compile is announced, progress bar or not
        print(msg, file=sys.stderr, flush=True)

    return compile_kernels(needed, log=log or say)


def _bar(total: int, progress: bool):
    """The cases' progress bar: cases done, time so far and, in its postfix, the estimate of the time left
    (``bench.harness.estimate``) and the case running."""
    return tqdm(total=total, desc="cases", disable=not progress, file=sys.stderr, dynamic_ncols=True,
                bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}]{postfix}")

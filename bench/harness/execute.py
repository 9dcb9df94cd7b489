"""Running one case, anywhere: in the harness's process loop, or in a Dask worker.

:func:`one_case` runs a :class:`Job` (a case's method, in a :class:`~bench.harness.worker.CaseRunner`
child that is killed at the time limit, or in this process), scores it, and returns an
:class:`Outcome`: the summary row, the per-frame table and the stored run's metadata; every
failure is a row.  It writes nothing to the results store: the store's single writer (the
harness) does.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
import threading
import traceback
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from bench.harness.cases import run_case
from bench.harness.output import case_workdir, is_run_folder
from bench.harness.runs import columns
from bench.harness.scoring import score
from bench.harness.worker import CaseFailed, CaseTimeout, WorkerDied
from problems.emg import emg_of
from problems.registry import joint_loads_of
from solvers.registry import get_method, importable


@dataclass(frozen=True)
class Job:
    """One case to run and score, as the harness sends it (to its own loop or a Dask worker).
    ``dofs``/``muscles``: the names of the problem's model, where the run does not carry them."""

    case: object  # bench.harness.cases.Case
    settings: object  # bench.harness.settings.Settings
    out: Path
    write_stresses: bool = True
    dofs: tuple[str, ...] = ()
    muscles: tuple[str, ...] = ()


@dataclass
class Outcome:
    """What one case gives the store: its summary row, its per-frame table (None for a row
    alone) and its run kept for rescoring (``bench.harness.runs``: JSON metadata, or None)."""

    row: dict
    frames: pd.DataFrame | None = None
    run_meta: bytes | None = None


def keep_run(frames: pd.DataFrame, run, muscles) -> tuple[pd.DataFrame, bytes]:
    """The per-frame table with the run's own columns (each muscle's stress, the arrays its
    problem cannot rebuild) and per-muscle activations for display, and the run's metadata."""
    cols, meta = columns(run, run.rebuildable, muscles)
    display = {f"activation_{mu}": run.answer.activation[:, j] for j, mu in enumerate(muscles)}
    return pd.concat([frames, pd.DataFrame({**cols, **display})], axis=1), meta


def key_row(case) -> dict:
    return {"case_id": case.id, "problem": case.problem, "solver": case.solver, "backend": case.backend,
            "mode": case.mode}


def _time_limit(case, settings) -> float:
    """The case's limit: its own ``case_time_limit_s`` override, else its method's
    (``Method.time_limit_s``; CMC has its own), else the harness's."""
    own = dict(case.params)
    if "case_time_limit_s" in own:
        return float(own["case_time_limit_s"])
    method_limit = getattr(get_method(case.solver), "time_limit_s", None)
    limit = method_limit(settings) if method_limit is not None else None
    return float(settings.case_time_limit_s if limit is None else limit)


_FIRED: list[bool] = []


def _alarm(signum, frame):
    # A solver may catch the exception (IPOPT turns it into "NonIpopt_Exception_Thrown"),
    # so the flag records that the limit passed whatever happens to the exception.
    _FIRED.append(True)
    raise CaseTimeout()


def _run_in_process(case, settings, problems: dict, out: Path, limit_s: float):
    """A method registered as an object only (no module a worker could import), or
    ``in_process=True``: run here, under an interval timer where one can be used."""
    use_alarm = hasattr(signal, "setitimer") and threading.current_thread() is threading.main_thread()
    if use_alarm:
        old = signal.signal(signal.SIGALRM, _alarm)
        signal.setitimer(signal.ITIMER_REAL, limit_s)
    _FIRED.clear()
    try:
        result = run_case(case, settings, problems, out)
    finally:
        if use_alarm:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old)
    if _FIRED:
        raise CaseTimeout()
    return result


def one_case(job: Job, problems: dict, runner, in_process: bool = False) -> Outcome:
    """One case run and scored (``problems``: the problems this process built, reused; ``runner``:
    the CaseRunner whose child runs the method, unless ``in_process``); every failure is a row."""
    case, settings, out = job.case, job.settings, job.out
    limit = _time_limit(case, settings)
    if not is_run_folder(out):  # a worker on another machine, or in another folder: say so, write nothing
        return Outcome({**key_row(case), "status": "error",
                        "message": f"this worker ({socket.gethostname()}, in {os.getcwd()}) cannot see the run folder "
                                   f"{out}: the folder must be shared with every worker at that path "
                                   f"(docs/sweeps-and-studies.md)"})
    workdir = case_workdir(out, case)  # the case's own folder for the files its method writes
    try:
        if in_process or not importable(case.solver):
            run, skipped = _run_in_process(case, settings, problems, workdir, limit)
        else:
            run, skipped = runner.run(case, settings, workdir, limit)
        if skipped:
            return Outcome({**key_row(case), "status": "skipped", "message": skipped})
        method = get_method(case.solver)
        dofs, muscles = run.faced.dofs or job.dofs, run.faced.muscles or job.muscles  # the problem's model's names
        own = case.settings(settings)  # the case's overrides (e.g. its active threshold) apply to its score too
        tol = method.tolerances(case.backend, own)
        row, frames = score(case, run, own.active_threshold_Ncm2, dofs, tol, emg_of(own.problem_files, case.problem),
                            muscles, joint_loads_of(case.problem, own.section("problem"), own.problem_files))
        if job.write_stresses:  # the stresses, and the run kept for `bench report --rescore`
            frames, meta = keep_run(frames, run, muscles)
            return Outcome(row, frames, meta)
        return Outcome(row, frames)
    except CaseTimeout:
        return Outcome({**key_row(case), "status": "timeout",
                        "message": f"exceeded its time limit ({limit:g} s); stopped"})
    except WorkerDied as exc:
        return Outcome({**key_row(case), "status": "error", "message": str(exc)})
    except CaseFailed as exc:  # raised in the worker: its traceback, then a row
        print(exc.trace, file=sys.stderr)
        return Outcome({**key_row(case), "status": "error", "message": str(exc)})
    except Exception as exc:  # a crash is a row with its message; the run goes on
        traceback.print_exc(file=sys.stderr)
        return Outcome({**key_row(case), "status": "error", "message": f"{type(exc).__name__}: {exc}"})

"""Running one case, anywhere: in the harness's process loop, or in a Dask worker.

:func:`one_case` runs a case's method (in a :class:`~bench.worker.CaseRunner` child that is
killed at the time limit, or in this process), scores it, and returns the summary row and
the per-frame table; every failure is a row.  It writes nothing to the results store: the
store's single writer (the harness) does.
"""

from __future__ import annotations

import signal
import sys
import threading
import traceback
from pathlib import Path

import pandas as pd

from bench.cases import run_case
from bench.runs import columns
from bench.scoring import score
from bench.store import RUN_KEY
from bench.worker import CaseFailed, CaseTimeout, WorkerDied
from problems.emg import emg_of
from solvers.registry import get_method, importable


def keep_run(frames: pd.DataFrame, run, muscles) -> pd.DataFrame:
    """The per-frame table with the run's own columns (each muscle's stress, the arrays its
    problem cannot rebuild) and per-muscle activations for display; the run's metadata rides in
    ``frames.attrs`` to the store."""
    cols, meta = columns(run, run.rebuildable, muscles)
    display = {f"activation_{mu}": run.activation[:, j] for j, mu in enumerate(muscles)}
    out = pd.concat([frames, pd.DataFrame({**cols, **display})], axis=1)
    out.attrs[RUN_KEY.decode()] = meta
    return out


def key_row(case) -> dict:
    return {"case_id": case.id, "problem": case.problem, "solver": case.solver, "backend": case.backend,
            "mode": case.mode}


def _time_limit(case, settings) -> float:
    """The case's limit: its own ``case_time_limit_s`` override, else the harness's (CMC: its own)."""
    own = dict(case.params)
    if "case_time_limit_s" in own:
        return float(own["case_time_limit_s"])
    if case.solver == "opensim_cmc":
        return float(settings.opensim.cmc_time_limit_s)
    return float(settings.case_time_limit_s)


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


def one_case(case, settings, out, problems, runner, in_process, write_stresses, dofs, muscles):
    """(summary row, per-frame table or None) for one case; every failure is a row."""
    frames = None
    limit = _time_limit(case, settings)
    try:
        if in_process or not importable(case.solver):
            run, skipped = _run_in_process(case, settings, problems, out, limit)
        else:
            run, skipped = runner.run(case, settings, out, limit)
        if skipped:
            return {**key_row(case), "status": "skipped", "message": skipped}, None
        method = get_method(case.solver)
        dofs, muscles = run.dofs or dofs, run.muscles or muscles  # the problem's own model's names
        own = case.settings(settings)  # the case's overrides (e.g. its active threshold) apply to its score too
        tol = method.tolerances(case.backend, own)
        row, frames = score(case, run, own.active_threshold_Ncm2, dofs, tol, emg_of(own.problem_files, case.problem),
                            muscles)
        if write_stresses:  # the stresses, and the run kept for `bench report --rescore`
            frames = keep_run(frames, run, muscles)
        return row, frames
    except CaseTimeout:
        return {**key_row(case), "status": "timeout",
                "message": f"exceeded its time limit ({limit:g} s); stopped"}, None
    except WorkerDied as exc:
        return {**key_row(case), "status": "error", "message": str(exc)}, None
    except CaseFailed as exc:  # raised in the worker: its traceback, then a row
        print(exc.trace, file=sys.stderr)
        return {**key_row(case), "status": "error", "message": str(exc)}, None
    except Exception as exc:  # a crash is a row with its message; the run goes on
        traceback.print_exc(file=sys.stderr)
        return {**key_row(case), "status": "error", "message": f"{type(exc).__name__}: {exc}"}, None



"""Cases in parallel on Dask (``dask.distributed``).

:class:`DaskEngine` sends each pending case to a worker (an embedded ``LocalCluster`` by
default, or any cluster by its scheduler address), where :func:`bench.harness.execute.one_case` runs
the method in a child process that is killed at the case's time limit and scores it; the
summary row and per-frame table come back to the harness, the store's single writer.  One
thread per worker, and numba, BLAS and OpenMP capped at one thread inside it, so that the
workers do not oversubscribe the cores.  A worker that dies loses nothing: the scheduler
gives its cases to another worker, and a case that kills workers repeatedly becomes an
``error`` row saying so.  Rows run with more than one worker say ``timing: contended`` (the
timed benchmarks, ``perf``, ``regress`` and ``bench all`` by default, run one case at a time).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

#: Environment for the workers (and the case processes they start): one thread each.
WORKER_ENV = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
              "MKL_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}

#: Per worker process: the case runner and the problems it built (reused across cases).
_STATE: dict = {}


def _run_on_worker(job, modules=()):
    """A task: one :class:`~bench.harness.execute.Job` on a Dask worker -> (Outcome, wall_s).
    ``modules``: the harness's plugin modules (``--plugin``), registered here too (entry points
    load by themselves)."""
    from bench.harness.execute import one_case
    from bench.harness.worker import CaseRunner
    from solvers import registry

    registry.methods()
    for name in modules:
        registry.load_plugin(name)

    try:
        from distributed import get_worker

        where = get_worker().address
    except (ImportError, ValueError):
        where = "local"
    runner = _STATE.setdefault("runner", CaseRunner())
    problems = _STATE.setdefault("problems", {})
    t0 = time.perf_counter()
    outcome = one_case(job, problems, runner)
    outcome.row["worker"] = where
    return outcome, time.perf_counter() - t0


class DaskEngine:
    """Run cases on ``jobs`` local worker processes, or on the cluster at ``scheduler``."""

    def __init__(self, jobs: int = 2, scheduler: str | None = None, retries: int = 1):
        if scheduler is None and jobs < 1:
            raise ValueError(f"jobs must be >= 1, got {jobs}")
        self.jobs, self.scheduler, self.retries = jobs, scheduler, retries
        self.client = None
        self.cluster = None

    def describe(self) -> str:
        if self.scheduler:
            return f"dask cluster at {self.scheduler}"
        return f"dask LocalCluster, {self.jobs} worker process(es), 1 thread each"

    def start(self):
        if self.client is not None:
            return self.client
        import dask
        from distributed import Client, LocalCluster

        for key, value in WORKER_ENV.items():  # inherited by local workers' processes
            os.environ.setdefault(key, value)
        # Workers start the case processes that time limits kill: they may not be daemons.
        dask.config.set({"distributed.worker.daemon": False,
                         "distributed.nanny.pre-spawn-environ": dict(WORKER_ENV),
                         "distributed.scheduler.allowed-failures": 2})
        if self.scheduler:
            self.client = connect(self.scheduler)
        else:
            # ":0": a free port (with None the scheduler's HTTP server still takes 8787 and warns where
            # another cluster holds it, e.g. two runs at once)
            self.cluster = LocalCluster(n_workers=self.jobs, threads_per_worker=1, processes=True,
                                        dashboard_address=":0", silence_logs=40)
            self.client = Client(self.cluster)
        self.client.run(_prepare_worker, list(sys.path))
        return self.client

    def workers(self) -> int:
        return len(self.start().scheduler_info()["workers"])

    def run(self, pending, settings, out: Path, write_stresses: bool, dofs, muscles, progress: bool):
        """Yield (case, fingerprint, Outcome, wall_s) as cases finish, in any order; ``dofs`` and
        ``muscles``: the names of each problem's model, by problem."""
        from distributed import as_completed
        from tqdm import tqdm

        from bench.harness.execute import Job, Outcome, key_row

        if not pending:
            return
        client = self.start()
        contended = self.scheduler is not None or self.jobs > 1
        from solvers.registry import extra_modules

        modules = tuple(extra_modules())
        futures = {}
        for case, fingerprint in pending:
            job = Job(case, settings, Path(out), write_stresses, tuple(dofs[case.problem]),
                      tuple(muscles[case.problem]))
            fut = client.submit(_run_on_worker, job, modules,
                                key=f"case-{case.slug}-{fingerprint}", pure=False,
                                retries=self.retries)
            futures[fut] = (case, fingerprint)
        bar = tqdm(total=len(futures), desc="cases", disable=not progress, file=sys.stderr)
        for fut in as_completed(futures):
            case, fingerprint = futures.pop(fut)
            try:
                outcome, wall_s = fut.result()
            except Exception as exc:  # the worker died running it, more than once, or the task failed
                outcome = Outcome({**key_row(case), "status": "error",
                                   "message": f"on the cluster: {type(exc).__name__}: {exc}"[:500]})
                wall_s = float("nan")
            outcome.row["timing"] = "contended" if contended else "exclusive"
            bar.update(1)
            bar.set_postfix_str(case.id)
            yield case, fingerprint, outcome, wall_s
        bar.close()

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()
        self.client = self.cluster = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


#: How long to wait for a scheduler at ``--scheduler`` to answer, s.
CONNECT_TIMEOUT_S = 10.0


def connect(address: str):
    """A Client of the scheduler at ``address`` (``tcp://host:port``, or ``host:port``); an address
    that is not one, or one where no scheduler answers within :data:`CONNECT_TIMEOUT_S`, is a
    UsageError naming it."""
    from distributed import Client
    from distributed.comm import parse_address
    from distributed.comm.addressing import parse_host_port

    from problems.errors import UsageError

    try:
        scheme, location = parse_address(address if "://" in address else f"tcp://{address}")
        host_port = parse_host_port(location) if scheme in ("tcp", "tls") else None  # raises without a port
    except (ValueError, TypeError) as exc:
        raise UsageError(f"--scheduler {address!r}: not a Dask scheduler address like tcp://host:8786 "
                         f"({exc})") from None
    if host_port is not None:  # nothing listening there: say so at once (Dask would retry until its timeout)
        import socket

        try:
            socket.create_connection(host_port, timeout=CONNECT_TIMEOUT_S).close()
        except OSError as exc:
            raise UsageError(f"--scheduler {address}: cannot connect ({exc.strerror or type(exc).__name__}); "
                             "start one with `dask scheduler` or check the address") from None
    try:
        return Client(address, timeout=CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError) as exc:
        raise UsageError(f"--scheduler {address}: no Dask scheduler answered within {CONNECT_TIMEOUT_S:g} s "
                         f"({type(exc).__name__}); start one with `dask scheduler` or check the address") from None


def _prepare_worker(path: list[str]) -> None:
    """On every worker: the harness's import path (for methods registered from user files)."""
    for entry in path:
        if entry not in sys.path:
            sys.path.append(entry)

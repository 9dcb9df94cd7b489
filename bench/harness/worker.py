"""Each case's own work in a child process that the harness can stop.

:class:`CaseRunner` keeps one worker process (``spawn``, in its own process group) and sends
it one case at a time; the worker builds the problem, runs the method and sends the
:class:`~solvers.method.Run` back.  Everything else (scoring, writing) stays in the harness,
the store's single writer.  When a case's time limit passes, the harness kills the worker's
whole process group (OpenSim tools run in grandchildren) and starts a fresh worker for the
next case; a worker that dies (a crash in compiled code, a bus error) becomes a row that says
so.  Limits below a second work, and the runner works off the main thread and inside other
worker processes (where ``signal.alarm`` cannot be used).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import time
import traceback
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # for the hints: the modules import the settings where they use them
    from bench.harness.settings import Settings


class CaseTimeout(Exception):
    """The case's own work exceeded its time limit (and was stopped)."""


class WorkerDied(RuntimeError):
    """The worker process ended while running a case (no result)."""


class CaseFailed(RuntimeError):
    """The case raised in the worker: ``kind`` is the exception type, ``trace`` its traceback."""

    def __init__(self, kind: str, message: str, trace: str):
        super().__init__(f"{kind}: {message}")
        self.kind, self.trace = kind, trace


#: How long a new worker may take to import the suite before the harness gives up.
STARTUP_LIMIT_S = 300.0


def _serve(conn, path: list[str], modules: list[str], env: dict | None = None) -> None:
    """The worker's loop: receive (case, settings, workdir), send ("ok", result) or ("error", kind,
    message, traceback); stop on None (a skip is a result: run_case returns its reason)."""
    from problems.lifeline import die_with_parent

    die_with_parent()  # a killed harness (or Dask worker) leaves no orphan behind
    os.environ.update(env or {})  # e.g. OpenSim Moco on one thread in a lane beside ours
    os.setpgrp()  # its own process group: the harness can kill it with what it started
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the harness's to handle
    sys.path[:] = path
    from bench.harness.cases import run_case
    from solvers import registry

    registry.methods()
    for name in modules:
        registry.register_module(name)
    conn.send(("ready",))
    sys.stderr = lines = _Lines(conn, sys.stderr)
    problems: dict = {}
    while True:
        job = conn.recv()
        if job is None:
            return
        case, settings, workdir = job
        try:
            result = run_case(case, settings, problems, Path(workdir))
        except Exception as exc:  # sent back whole; the harness writes the row
            lines.flush()
            lines.send(("error", type(exc).__name__, str(exc), traceback.format_exc()))
        else:
            lines.flush()
            lines.send(("ok", result))


class _Lines:
    """The worker's ``sys.stderr``: each whole line sent to the harness as ("log", line), so that it is
    written above the progress bar, not through it (the original stream where the pipe is gone)."""

    def __init__(self, conn, fallback):
        import threading

        self.conn, self.fallback, self.buffer = conn, fallback, ""
        self.lock = threading.RLock()  # a thread's warning never lands inside a reply being sent

    def send(self, message) -> None:
        with self.lock:
            self.conn.send(message)

    def write(self, text: str) -> int:
        with self.lock:
            self.buffer += text
            *lines, self.buffer = self.buffer.split("\n")
            for line in lines:
                self._send(line)
        return len(text)

    def _send(self, line: str) -> None:
        try:
            self.send(("log", line))
        except (OSError, ValueError):
            self.fallback.write(line + "\n")

    def flush(self) -> None:
        with self.lock:
            if self.buffer:
                self._send(self.buffer)
                self.buffer = ""

    encoding, errors, closed = "utf-8", "replace", False  # what code that writes to stderr may ask of it

    def writable(self) -> bool:
        return True

    def isatty(self) -> bool:
        return False

    def fileno(self) -> int:
        return self.fallback.fileno()


def _signal_name(code: int | None) -> str:
    if code is None:
        return "still running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


class CaseRunner:
    """One worker process, reused across cases until a case times out or kills it.  What the worker
    writes to ``sys.stderr`` (a compile's announcement, a warning) comes back line by line and is given to
    ``log`` (the harness writes it above its progress bar); default: this process's stderr."""

    def __init__(self, log=None, env: dict | None = None):
        self._proc = None
        self._conn = None
        self.log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        self.env = dict(env or {})

    def _start(self) -> None:
        from solvers.registry import extra_modules

        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_serve, args=(child, list(sys.path), extra_modules(), self.env),
                           name="bench-case-worker", daemon=True)
        me = mp.current_process()
        daemonic = me._config.get("daemon", False)
        # A Dask worker started by `dask worker` runs tasks in a daemonic process, where
        # multiprocessing refuses to start children (it could not clean them up at exit). Ours
        # dies with its parent by itself (problems.lifeline), so the rule's reason does not apply.
        me._config["daemon"] = False
        try:
            proc.start()
        finally:
            me._config["daemon"] = daemonic
        child.close()
        self._proc, self._conn = proc, parent
        if not parent.poll(STARTUP_LIMIT_S):
            self.stop()
            raise WorkerDied(f"the case worker did not start within {STARTUP_LIMIT_S:g} s")
        try:
            parent.recv()
        except EOFError:
            proc.join(5)
            code = proc.exitcode
            self._proc = self._conn = None
            raise WorkerDied(f"the case worker failed to start ({_signal_name(code)})") from None

    def run(self, case, settings: Settings, workdir: Path, limit_s: float):
        """(Run | None, skip reason) as :func:`bench.harness.cases.run_case` returns it; raises
        :class:`CaseTimeout`, :class:`WorkerDied` or :class:`CaseFailed`."""
        if not (limit_s > 0):
            raise ValueError(f"time limit must be > 0 s, got {limit_s}")
        if self._proc is None or not self._proc.is_alive():
            self._start()
        t_end = time.monotonic() + limit_s
        proc, conn = self._proc, self._conn  # kept: another thread may stop this runner (an interruption)
        conn.send((case, settings, str(workdir)))
        while True:
            try:
                ready = conn.poll(max(0.0, t_end - time.monotonic()))
                reply = conn.recv() if ready else None
            except (EOFError, OSError, ValueError):  # the worker died, or its pipe was closed under us
                proc.join(5)
                code = proc.exitcode
                self.stop(kill=True)
                raise WorkerDied(f"the case's worker process died ({_signal_name(code)})") from None
            if not ready:
                self.stop(kill=True)
                raise CaseTimeout()
            if reply[0] != "log":
                break
            self.log(reply[1])
        kind = reply[0]
        if kind == "ok":
            return reply[1]
        raise CaseFailed(reply[1], reply[2], reply[3])

    def kill_now(self) -> None:
        """Kill the worker's process group at once, from any thread (the thread using the runner then gets
        WorkerDied and cleans up): how an interruption stops a lane."""
        proc = self._proc
        if proc is not None and proc.pid is not None:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass

    def stop(self, kill: bool = False) -> None:
        """End the worker: politely, or (``kill``) its whole process group at once."""
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        if proc is None:
            return
        if not kill and proc.is_alive():
            try:
                conn.send(None)
                proc.join(5)
            except (BrokenPipeError, OSError):
                pass
        if proc.is_alive() or kill:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                proc.kill()
            proc.join(5)
        if conn is not None:
            conn.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop(kill=exc[0] is not None)
        return False

"""Child processes that end with their parent (Linux: the kernel's parent-death signal).

The harness runs each case in a worker process of its own process group (so that a time limit
can kill the worker with everything it started); such a worker would not receive a signal sent
to the harness, and would go on as an orphan when the harness is killed.  Each process the suite
starts therefore asks the kernel for SIGKILL when its parent ends: the case worker, and the
OpenSim tools it starts in turn, so that a killed harness leaves nothing running.  Where the
call does not exist (not Linux), a watcher thread checks the parent instead.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading

_PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """End this process (SIGKILL) when its parent ends; call it first thing in the child."""
    parent = os.getppid()
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0:
                if os.getppid() != parent:  # the parent ended before the call took effect
                    os.kill(os.getpid(), signal.SIGKILL)
                return
        except (OSError, AttributeError):
            pass
    _watch(parent)


def _watch(parent: int) -> None:
    def loop():
        while True:
            if os.getppid() != parent:
                os.kill(os.getpid(), signal.SIGKILL)
            threading.Event().wait(0.5)

    threading.Thread(target=loop, name="lifeline", daemon=True).start()


def preexec() -> None:
    """For ``subprocess`` (``preexec_fn=``): the child dies with the process that started it."""
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):
            pass

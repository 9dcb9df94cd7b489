"""Every environment variable the suite reads, with its type and range, checked like an option: once, at
the start of every command (``bench.cli.main``), a bad value refused in one line naming the variable.

(Variables the suite only *sets* for its workers -- thread counts, ``OMP_WAIT_POLICY`` -- and the C
compiler ``CC`` the user's own toolchain names are not here.)"""

from __future__ import annotations

import os
from pathlib import Path

from problems.errors import UsageError

#: name -> what it means (for the message and the docs).
VARIABLES = {
    "REDUNDANCY_BENCH_CACHE": "the folder of what the suite can rebuild (compiled derivatives, OpenSim frames)",
    "REDUNDANCY_BENCH_SHARED": "the reference-data folder (OpenSim's example models)",
    "REDUNDANCY_BENCH_NO_OPENSIM": "any value but empty or 0: behave as if OpenSim were not installed",
    "BENCH_THREADS": "threads for a large batch of the compiled kernels, an integer from 1 to 256",
    "REDUNDANCY_BENCH_CASE_TIMES": "the file of this machine's case times, the run estimates' record (default: "
                                   "case-times.json in the cache folder)",
    "REDUNDANCY_BENCH_LANES": "1: one case at a time; 2 (the default on two CPUs or more): OpenSim's tools in a lane "
                              "beside ours",
}

MAX_THREADS = 256


def bench_threads() -> int | None:
    """``$BENCH_THREADS`` as an integer in [1, MAX_THREADS], or None where it is not set."""
    value = os.environ.get("BENCH_THREADS", "").strip()
    if not value:
        return None
    try:
        threads = int(value)
    except ValueError:
        threads = 0
    if not 1 <= threads <= MAX_THREADS:
        raise UsageError(f"environment variable BENCH_THREADS={value!r}: expected an integer from 1 to {MAX_THREADS}")
    return threads


def _folder(name: str) -> None:
    value = os.environ.get(name)
    if value is None:
        return
    if not value.strip():
        raise UsageError(f"environment variable {name} is set but empty: unset it or name {VARIABLES[name]}")
    try:
        path = Path(value).expanduser()
    except RuntimeError:  # ~user of no such user
        raise UsageError(f"environment variable {name}={value!r}: its ~user is not a user here") from None
    if path.exists() and not path.is_dir():
        raise UsageError(f"environment variable {name}={value!r}: not a folder ({VARIABLES[name]})")


def check_environment() -> None:
    """Every variable above, as its reader takes it; a UsageError naming the first that is wrong."""
    _folder("REDUNDANCY_BENCH_CACHE")
    _folder("REDUNDANCY_BENCH_SHARED")
    flag = os.environ.get("REDUNDANCY_BENCH_NO_OPENSIM")
    if flag is not None and flag.strip().lower() not in ("", "0", "1", "yes", "no", "true", "false"):
        raise UsageError(f"environment variable REDUNDANCY_BENCH_NO_OPENSIM={flag!r}: expected 1 or 0")
    bench_threads()
    lanes_wanted()
    record = os.environ.get("REDUNDANCY_BENCH_CASE_TIMES", "").strip()
    if record and Path(record).expanduser().is_dir():
        raise UsageError(f"environment variable REDUNDANCY_BENCH_CASE_TIMES={record!r}: a folder, not a file "
                         f"({VARIABLES['REDUNDANCY_BENCH_CASE_TIMES']})")


def lanes_wanted() -> int:
    """``$REDUNDANCY_BENCH_LANES`` (1 or 2; 2 where it is not set)."""
    value = os.environ.get("REDUNDANCY_BENCH_LANES", "").strip()
    if value in ("", "2"):
        return 2
    if value == "1":
        return 1
    raise UsageError(f"environment variable REDUNDANCY_BENCH_LANES={value!r}: expected 1 (one case at a time) or 2")


def no_opensim() -> bool:
    """Whether ``$REDUNDANCY_BENCH_NO_OPENSIM`` asks the suite to behave as if OpenSim were absent."""
    return os.environ.get("REDUNDANCY_BENCH_NO_OPENSIM", "").strip().lower() not in ("", "0", "no", "false")

"""Where the suite keeps what it can rebuild (compiled derivatives, frames built by OpenSim):
``$REDUNDANCY_BENCH_CACHE`` or ``~/.cache/redundancy_bench``."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    root = os.environ.get("REDUNDANCY_BENCH_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "redundancy_bench"

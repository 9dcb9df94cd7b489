"""How the compiled kernels share a batch among threads: one thread below :data:`PARALLEL_FROM_FRAMES` frames,
fixed chunks of :data:`CHUNK_FRAMES` handed out one at a time above it (the answer does not depend on the thread
count: the serial path walks the same chunks)."""

from __future__ import annotations

import os

#: Below this many frames one thread does the batch.  Measured on the 2-core machine (601
#: salute frames, beside one busy process): two threads cost 1.0-11.7x their idle time, varying
#: from run to run (``BENCH_THREADS=2 python -m bench perf --busy``), since a thread preempted
#: mid-chunk holds the others at the barrier for a scheduler time slice (ms), as long as the
#: whole batch; one thread costs 1.0-1.08x.  Above
#: this size (>= ~50 ms of work) a time slice is small beside the batch.
PARALLEL_FROM_FRAMES = 50000
#: Frames per chunk: the unit of parallel work (many chunks per thread, so that a thread
#: slowed by another process leaves its share to the others) and of warm starts.  The
#: serial path walks the same chunks, so the answer does not depend on the thread count.
CHUNK_FRAMES = 64


def threads_for(frames: int) -> int:
    """Threads for a batch: one below PARALLEL_FROM_FRAMES, else the cores this process may
    use (``$BENCH_THREADS`` overrides)."""
    from problems.environment import bench_threads

    forced = bench_threads()
    if forced:
        return forced
    if frames < PARALLEL_FROM_FRAMES:
        return 1
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)


def run_batched(serial, parallel, args: tuple, frames: int, threads: int | None) -> None:
    """Call ``serial(*args)`` on one thread, or ``parallel(*args)`` with the thread count
    :func:`threads_for` picks (restored afterwards)."""
    import numba

    k = min(threads or threads_for(frames), numba.config.NUMBA_NUM_THREADS)
    if k <= 1:
        serial(*args)
        return
    previous = numba.get_num_threads()
    numba.set_num_threads(k)
    try:
        # chunks handed out one at a time (dynamic scheduling): a thread that shares its core
        # with another process takes fewer chunks instead of holding everyone up
        with numba.parallel_chunksize(1):
            parallel(*args)
    finally:
        numba.set_num_threads(previous)

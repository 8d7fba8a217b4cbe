"""How many threads one library call (a KD-tree query, a batch of collision
checks) may use in this process."""

from __future__ import annotations

import os


def worker_threads() -> int:
    """OMP_NUM_THREADS if set, else the cores this process may run on.

    A benchmark job sets OMP_NUM_THREADS=1: the jobs are the parallelism, one per
    core, and scipy starts its query threads afresh on every call, so more would
    only fight the other jobs (a trial's planning took 3.8 s with two threads on
    a 2-core machine running two trials, 2.2 s with one)."""
    threads = os.environ.get("OMP_NUM_THREADS", "")
    if threads.isdigit() and int(threads) > 0:
        return int(threads)
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)

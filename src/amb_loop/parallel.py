"""Independent offline runs on worker processes: the Monte-Carlo's and the scans' one pool."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

__all__ = ["default_jobs", "parallel_map"]


def default_jobs() -> int:
    """One worker per core this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def parallel_map(fn: Callable, work: Iterable, jobs: int | None = None) -> list:
    """``[fn(w) for w in work]``, in order, on `jobs` worker processes (None: one per core; 1:
    in this process). `fn` must be a module-level function and `work` picklable. The workers
    are spawned, not forked: the caller may hold threads (rclpy, executors) that a fork would
    copy in whatever state they are."""
    work = list(work)
    jobs = default_jobs() if jobs is None else int(jobs)
    if jobs < 1:
        raise ValueError(f"parallel_map: jobs must be at least 1, got {jobs}")
    jobs = min(jobs, len(work)) or 1
    if jobs == 1:
        return [fn(w) for w in work]
    with ProcessPoolExecutor(max_workers=jobs, mp_context=get_context("spawn")) as pool:
        return list(pool.map(fn, work, chunksize=max(1, len(work) // (4 * jobs))))

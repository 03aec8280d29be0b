"""How many torch / OpenMP / BLAS threads a task uses: the one place that decides it.

Each busy thread wants a core. A process that runs several tasks at once (chunk tasks mapped in
threads, a Dask worker with several threads, several runs started side by side) must split the
cores among them, or the threads of every task fight over the same cores and the whole machine
slows down many times over (two `harvest bench ps` at two threads each on two cores: 1.3 frames/s
together instead of 14). The rule is Dask's: cores // tasks running at once, at least 1; inside
a Dask worker, one thread per worker thread (its nanny already sets OMP_NUM_THREADS=1).
"""

from __future__ import annotations

import os
import sys

# The variables OpenMP, OpenBLAS and MKL read once, when they load.
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity, which taskset and cpusets narrow)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def threads_per_task(concurrent_tasks: int, cores: int | None = None) -> int:
    """cores // concurrent_tasks, at least 1: the threads each of `concurrent_tasks` tasks
    running at once on `cores` cores (default: this process's) may use without oversubscribing."""
    cores = available_cores() if cores is None else cores
    return max(1, cores // max(1, int(concurrent_tasks)))


def in_dask_worker() -> bool:
    # A worker has imported distributed. Importing it only to learn that this is no worker cost
    # the first task of every thread-pool run 0.3 s (distributed brings tornado and dask along).
    if "distributed" not in sys.modules:
        return False
    try:
        from distributed import get_worker
    except ImportError:
        return False
    try:
        get_worker()
    except ValueError:  # not called from a worker
        return False
    return True


def thread_env(threads: int) -> dict[str, str]:
    """The environment that gives a process started with it `threads` OpenMP / BLAS threads."""
    return {name: str(threads) for name in THREAD_ENV}


def use_threads(threads: int) -> int:
    """Limit torch's intra-op pool (its OpenMP threads) in this process to `threads`; returns
    `threads`. The pool is per process, so tasks running at once in one process must ask for the
    same count, which threads_for_tasks gives them. numpy's own BLAS pool is set by thread_env
    only, at process start (it matters little here: the heavy work runs in torch)."""
    import torch

    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    return threads


def threads_for_tasks(concurrent_tasks: int) -> int:
    """Apply and return the thread count of a task that runs beside `concurrent_tasks - 1`
    others in this process (1 in a Dask worker, by Dask's convention)."""
    return use_threads(1 if in_dask_worker() else threads_per_task(concurrent_tasks))

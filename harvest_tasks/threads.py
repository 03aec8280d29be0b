"""How many torch / OpenMP / BLAS threads a task uses: the one place that decides it.

Each busy thread wants a core. A process that runs several tasks at once (chunk tasks mapped in
threads, a Dask worker with several threads, several runs started side by side) must split the
cores among them, or the threads of every task fight over the same cores and the whole machine
slows down many times over (two `harvest bench ps` at two threads each on two cores: 1.3 frames/s
together instead of 14). The rule is Dask's, over the whole machine: cores // (tasks running at
once in this process x harvest processes running on the machine), at least 1; inside a Dask
worker, one thread per worker thread (its nanny already sets OMP_NUM_THREADS=1).

Processes know of each other through their claims (harvest_tasks.claims): a process takes part
once it calls share_cores (the `harvest` command does, first thing), and so do the processes it
starts, once they decide their threads. One that takes no part (a test, a notebook calling the
flow) keeps the rule within itself. The count is taken again whenever a task starts, so a run
started beside a long one makes the long one give up its share at its next task.
"""

from __future__ import annotations

import os
import sys

from harvest_tasks import claims

# The variables OpenMP, OpenBLAS and MKL read once, when they load.
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity, which taskset and cpusets narrow)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


# Set in a process that takes part, and so inherited by the processes it starts (a served
# deployment's flow runs, the `harvest run`s of a benchmark).
SHARE_ENV = "HARVEST_SHARE_CORES"


def threads_per_task(concurrent_tasks: int, cores: int | None = None, processes: int = 1) -> int:
    """cores // (concurrent_tasks x processes), at least 1: the threads each of
    `concurrent_tasks` tasks running at once in each of `processes` processes on `cores` cores
    (default: this process's) may use without oversubscribing."""
    cores = available_cores() if cores is None else cores
    return max(1, cores // (max(1, int(concurrent_tasks)) * max(1, int(processes))))


def share_cores() -> None:
    """Make this process, and the processes it starts, harvests that share the machine's cores:
    claim its place now. Call it at process start: a process that claimed only once it computes
    could count before a neighbour started a moment later has claimed.

    OpenMP's wait policy is left as it is. With the claims, runs side by side get one thread each,
    which never spin; a passive wait only slowed a run alone (idle 2-core VM, bench_concurrency
    --only ps: one run 5.12 frames/s passive against 6.72 with libgomp's spinning, two runs at one
    thread each 9.27 against 9.48 together; docs/measurements.md, Runs side by side)."""
    os.environ[SHARE_ENV] = "1"
    claims.take_claim()


def harvests_running() -> int:
    """The harvest processes this process shares the machine's cores with, itself included: the
    live claims where it takes part (claiming its own place first if it inherited the part and
    has not claimed yet), else 1."""
    if os.environ.get(SHARE_ENV) == "1":
        claims.take_claim()
    if not claims.holds_claim():
        return 1
    return max(1, claims.running_harvests())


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
    """Limit torch's intra-op threads (OpenMP's) to `threads` for the work this thread starts;
    returns `threads`. The count is the calling thread's own (OpenMP keeps it per thread: one set
    in another thread, a watcher's say, leaves this one's as it was), so each task sets it in its
    own thread as it starts, and tasks running at once in one process ask for the same count,
    which threads_for_tasks gives them. numpy's own BLAS pool is set by thread_env only, at
    process start (it matters little here: the heavy work runs in torch)."""
    import torch

    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    return threads


def threads_for_tasks(concurrent_tasks: int) -> int:
    """Apply and return the thread count of a task that runs beside `concurrent_tasks - 1`
    others in this process and the other harvests on this machine (1 in a Dask worker, by
    Dask's convention). Cheap enough (a folder listing) to call as every task starts."""
    if in_dask_worker():
        return use_threads(1)
    # torch first: on the first call its import takes seconds, in which harvests started at the
    # same moment claim their places and so are counted.
    import torch  # noqa: F401

    return use_threads(threads_per_task(concurrent_tasks, processes=harvests_running()))

"""The solve pool: a task that has several cores to itself computes its many small, pure, CPU-bound
solves (the PS of its person-frames) in its own thread and in worker processes at one torch thread
each, instead of in one process at several threads.

Why processes: one PS solve at 64^3 splits badly over torch's threads (on the 2-core VM 112 ms a
person-frame at one thread, 99 ms at two), and two Python threads at one torch thread each are
held back by the GIL (75 ms); this thread and one worker process come near half the one-thread
time (docs/measurements.md, Single-person demo through harvest run).

The workers are the standard library's `ProcessPoolExecutor` over a forkserver: each worker is a
fork of a small server process started fresh (a fork of this process, which runs OpenMP's pool
and Prefect's threads, would not be safe). A worker runs one torch thread, takes no claim of its
own (it is a part of its harvest, whose claim counts for it: harvest_tasks/threads.py), sends
what a solve prints to stderr, and watches its parent: when this process ends in any way, SIGKILL
included, the workers exit, and the forkserver with them. A worker that dies (killed, out of
memory) breaks its pool: the items it held are solved in the task's own thread, and the next map
starts a new pool, so a worker can only make a task faster.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import os
import sys
import threading
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, CancelledError, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from typing import Any

from harvest_tasks.threads import SHARE_ENV, thread_env

# Each worker holds torch and a solve's buffers (about 0.3 GB); beyond a few, a machine's cores are
# better left to other tasks than filled with copies of the same process.
MAX_WORKERS = 7
IN_FLIGHT_PER_WORKER = 2  # items handed to each worker ahead of its answers (shared_map)


def workers_for(device, threads: int | None = None) -> int:
    """How many worker processes a task that may use `threads` threads (default: the torch threads
    its task was given, harvest_tasks/threads.py) on `device` runs beside its own thread:
    threads - 1 on the CPU (at most MAX_WORKERS), none on an accelerator."""
    if getattr(device, "type", str(device)) != "cpu":
        return 0
    if threads is None:
        import torch

        threads = torch.get_num_threads()
    return max(0, min(int(threads) - 1, MAX_WORKERS))


@contextmanager
def beside_workers(workers: int) -> Iterator[None]:
    """This thread at one torch thread while `workers` worker processes work beside it, restored
    after; unchanged with none."""
    import torch

    before = torch.get_num_threads()
    if workers > 0:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


def _exit_with_parent() -> None:
    multiprocessing.connection.wait([multiprocessing.parent_process().sentinel])
    os._exit(0)


def _start_worker() -> None:
    """A worker's set-up, before its first item: one OpenMP / BLAS thread (set before torch loads),
    no claim, nothing printed on the parent's stdout, and an exit when the parent is gone."""
    os.environ.pop(SHARE_ENV, None)
    os.environ.update(thread_env(1))
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    threading.Thread(target=_exit_with_parent, name="harvest-worker-watch", daemon=True).start()
    import torch

    torch.set_num_threads(1)


def _pid(_: Any = None) -> int:
    return os.getpid()


class SolvePool:
    """The process's pool of workers, started on first use and replaced once broken."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._executor: ProcessPoolExecutor | None = None
        self._size = 0

    def executor(self, workers: int) -> ProcessPoolExecutor | None:
        """A running pool of at least `workers` workers (a smaller one is replaced), or None where
        no process can be had (a process limit)."""
        with self._lock:
            if self._executor is not None and self._size >= workers:
                return self._executor
            self._shutdown()
            context = multiprocessing.get_context("forkserver")
            # Not the default ['__main__']: a worker imports what its items need, nothing more.
            context.set_forkserver_preload([])
            try:
                self._executor = ProcessPoolExecutor(workers, mp_context=context, initializer=_start_worker)
            except OSError:
                return None
            self._size = workers
            return self._executor

    def start(self, workers: int) -> None:
        """Have `workers` workers starting now (each imports torch on its own while this process
        goes on), for a task that will use them."""
        executor = self.executor(workers) if workers > 0 else None
        if executor is not None:
            for _ in range(workers):
                executor.submit(_pid)

    def broken(self, executor: ProcessPoolExecutor) -> None:
        """Drop `executor` (one of its workers died): the next use starts a new pool."""
        with self._lock:
            if self._executor is executor:
                self._shutdown()

    def worker_pids(self) -> list[int]:
        """The PIDs of the running pool's workers (for diagnostics and tests)."""
        with self._lock:
            processes = getattr(self._executor, "_processes", None) or {}
            return sorted(processes)

    def _shutdown(self) -> None:
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
        self._executor, self._size = None, 0


POOL = SolvePool()


def start_workers(workers: int) -> None:
    """POOL.start: the workers a task will solve with, started ahead of it."""
    POOL.start(workers)


def shared_map(function: Callable[[Any], Any], items: Sequence[Any], workers: int) -> Iterator[tuple[int, Any]]:
    """Yield (index, function(items[index])) for every item, in the order they finish: computed in
    this thread and by `workers` worker processes (none: here, in order). `function` and the items
    must pickle (plain arrays rather than tensors); an exception `function` raises, anywhere, is
    raised here. While it works beside workers, this thread runs one torch thread.

    The workers take items from the front, this thread from the back, so nobody waits while work is
    left, and a first call does not wait for its workers to start (this thread works meanwhile).
    Each worker has two items in flight: with one, it idled while its answer went back through the
    pool's queues and threads, and Shelf's small solves (about 35 ms) lost 15 % of their speed
    against the hand-written helpers (docs/measurements.md, The solve pool)."""
    pending = deque(range(len(items)))
    executor = POOL.executor(workers) if workers > 0 and len(items) > 1 else None
    if executor is None:
        while pending:
            index = pending.popleft()
            yield index, function(items[index])
        return
    in_flight: dict[Future, int] = {}

    def submit() -> None:
        nonlocal executor
        while executor is not None and pending and len(in_flight) < IN_FLIGHT_PER_WORKER * workers:
            index = pending.popleft()
            try:
                in_flight[executor.submit(function, items[index])] = index
            except (BrokenProcessPool, RuntimeError):  # broken, or shut down by another map's loss
                pending.appendleft(index)
                executor = None

    try:
        with beside_workers(workers):
            submit()
            while pending or in_flight:
                finished = [future for future in in_flight if future.done()]
                if not finished and pending:
                    index = pending.pop()
                    yield index, function(items[index])
                    continue
                if not finished:
                    finished = list(wait(in_flight, return_when=FIRST_COMPLETED).done)
                for future in finished:
                    index = in_flight.pop(future)
                    try:
                        value = future.result()
                    except (BrokenProcessPool, CancelledError) as lost:
                        # A worker died, or another map replaced the pool: this thread solves it.
                        if executor is not None and isinstance(lost, BrokenProcessPool):
                            POOL.broken(executor)
                        executor = None
                        pending.append(index)
                        continue
                    yield index, value
                submit()
    finally:
        for future in in_flight:
            future.cancel()

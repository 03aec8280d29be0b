"""Helper processes: a task that has several cores to itself computes its many small, pure, CPU-bound
solves (the PS of its person-frames) in its own thread and in helper processes at one torch thread
each, instead of in one process at several threads.

Why processes: one PS solve at 64^3 splits badly over torch's threads (on the 2-core VM 112 ms a
person-frame at one thread, 99 ms at two), and two Python threads at one torch thread each are
held back by the GIL (75 ms); this thread and one helper process come near half the one-thread
time (docs/measurements.md, Single-person demo through harvest run).

A helper is `python -m harvest_tasks.helpers`: a fresh interpreter (a fork of a process that runs
OpenMP's pool and Prefect's threads is not safe, and multiprocessing's spawn imports the main
module again, a script or a notebook included). It reads pickled (function, item) pairs on its
stdin and writes pickled results on its stdout, runs one torch thread, and takes no claim of its own
(it is a part of its harvest, whose claim counts for it: harvest_tasks/threads.py). Only this
process holds its stdin's write end, so when this process ends in any way, SIGKILL included, the
helper reads end-of-file and exits: none is left behind. A helper that dies (killed, out of memory)
is dropped and its item is solved in the task's own thread: a helper can only make a task faster.
"""

from __future__ import annotations

import atexit
import os
import pickle
import subprocess
import sys
import threading
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from queue import Empty, SimpleQueue
from typing import Any

from harvest_tasks.threads import SHARE_ENV, thread_env

# Each helper holds torch and a solve's buffers (about 0.3 GB); beyond a few, a machine's cores are
# better left to other tasks than filled with copies of the same process.
MAX_HELPERS = 7


def helpers_for(device, threads: int | None = None) -> int:
    """How many helper processes a task that may use `threads` threads (default: the torch threads
    its task was given, harvest_tasks/threads.py) on `device` runs beside its own thread:
    threads - 1 on the CPU (at most MAX_HELPERS), none on an accelerator."""
    if getattr(device, "type", str(device)) != "cpu":
        return 0
    if threads is None:
        import torch

        threads = torch.get_num_threads()
    return max(0, min(int(threads) - 1, MAX_HELPERS))


@contextmanager
def beside_helpers(helpers: int) -> Iterator[None]:
    """This thread at one torch thread while `helpers` helper processes work beside it, restored
    after; unchanged with none."""
    import torch

    before = torch.get_num_threads()
    if helpers > 0:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


def _write_frame(fd: int, data: bytes) -> None:
    """One length-prefixed message, written with plain write(2) calls until every byte is out."""
    view = memoryview(len(data).to_bytes(8, "little") + data)
    while view:
        view = view[os.write(fd, view):]


def _read_exactly(fd: int, size: int) -> bytes:
    buffer = bytearray(size)
    view, done = memoryview(buffer), 0
    while done < size:
        count = os.readv(fd, [view[done:]])
        if count == 0:
            raise EOFError("end of stream")
        done += count
    return bytes(buffer)


def _read_frame(fd: int) -> bytes:
    """One length-prefixed message; EOFError where the stream ends before it does.

    Plain read(2) calls on the descriptor rather than a buffered file object: under a tracer that
    stops the processes (py-spy), Python's buffered pipe reader and writer lost part of a reply and
    both ends then waited on each other (docs/measurements.md, Throughput of harvest run)."""
    size = int.from_bytes(_read_exactly(fd, 8), "little")
    return _read_exactly(fd, size)


class HelperDied(RuntimeError):
    """A helper process ended before it answered."""


class Helper:
    """One helper process; `call` sends it one item at a time (a lock keeps callers in turn)."""

    def __init__(self) -> None:
        env = {k: v for k, v in os.environ.items() if k != SHARE_ENV} | thread_env(1)
        # Functions are pickled by reference: the helper imports what this process can import.
        env["PYTHONPATH"] = os.pathsep.join(path for path in sys.path if path)
        self.process = subprocess.Popen([sys.executable, "-m", "harvest_tasks.helpers"], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, env=env)
        self.lock = threading.Lock()

    @property
    def alive(self) -> bool:
        return self.process.poll() is None

    def call(self, function: Callable[[Any], Any], item: Any) -> tuple[bool, Any]:
        """(True, function(item)) computed by the helper, or (False, the exception it raised)."""
        request = pickle.dumps((function, item), protocol=pickle.HIGHEST_PROTOCOL)
        with self.lock:
            try:
                _write_frame(self.process.stdin.fileno(), request)
                reply = _read_frame(self.process.stdout.fileno())
            except (OSError, EOFError) as err:
                self.stop()
                raise HelperDied(f"helper process {self.process.pid} ended: {err}") from None
        return pickle.loads(reply)

    def stop(self) -> None:
        try:
            self.process.stdin.close()
        except OSError:
            pass
        try:
            self.process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()


_helpers: list[Helper] = []
_helpers_lock = threading.Lock()


def _running_helpers(count: int) -> list[Helper]:
    with _helpers_lock:
        _helpers[:] = [helper for helper in _helpers if helper.alive]
        while len(_helpers) < count:
            try:
                _helpers.append(Helper())
            except OSError:  # no process to be had (a process limit): fewer helpers
                break
        return _helpers[:count]


def start_helpers(count: int) -> None:
    """Have `count` helpers running (started now where fewer are), for a task that will use them:
    each starts (imports torch) on its own while this process goes on."""
    _running_helpers(count)


@atexit.register
def _stop_helpers() -> None:
    with _helpers_lock:
        for helper in _helpers:
            helper.stop()
        _helpers.clear()


def shared_map(function: Callable[[Any], Any], items: Sequence[Any], helpers: int) -> Iterator[tuple[int, Any]]:
    """Yield (index, function(items[index])) for every item, in the order they finish: computed in
    this thread and by `helpers` helper processes (none: here, in order). `function` and the items
    must pickle (plain arrays rather than tensors); an exception `function` raises, anywhere, is
    raised here. While it works beside helpers, this thread runs one torch thread.

    The helpers take items from the front, this thread from the back, so nobody waits while work is
    left, and a first call does not wait for its helpers to start (this thread works meanwhile)."""
    pending = deque(range(len(items)))
    if helpers < 1 or len(items) < 2:
        while pending:
            index = pending.popleft()
            yield index, function(items[index])
        return
    finished: SimpleQueue = SimpleQueue()  # (index, ok, value) from the helpers' threads
    stop = threading.Event()
    taken = threading.Lock()

    def take(front: bool) -> int | None:
        with taken:
            if stop.is_set() or not pending:
                return None
            return pending.popleft() if front else pending.pop()

    def feed(helper: Helper) -> None:
        while (index := take(front=True)) is not None:
            try:
                ok, value = helper.call(function, items[index])
            except HelperDied:
                with taken:
                    pending.appendleft(index)  # for this thread to solve
                return
            finished.put((index, ok, value))

    feeders = [threading.Thread(target=feed, args=(helper,), name="harvest-helper-feed", daemon=True)
               for helper in _running_helpers(helpers)]
    for feeder in feeders:
        feeder.start()
    outstanding = len(items)
    try:
        with beside_helpers(helpers):
            while outstanding:
                index = take(front=False)
                if index is not None:
                    yield index, function(items[index])
                    outstanding -= 1
                # The helpers' results so far; with nothing left to take here, wait for the next.
                wait = index is None
                while outstanding:
                    try:
                        index, ok, value = finished.get(timeout=0.5) if wait else finished.get_nowait()
                    except Empty:
                        if wait and not pending and not any(feeder.is_alive() for feeder in feeders) \
                                and finished.empty():
                            raise RuntimeError("shared_map: items lost") from None  # a bug, never a state to wait in
                        break
                    if not ok:
                        raise value
                    outstanding -= 1
                    wait = False
                    yield index, value
    finally:
        stop.set()


def serve() -> None:
    """A helper process's loop: pickled (function, item) pairs from stdin, (ok, result or
    exception) to stdout, each a length-prefixed message, until stdin ends. Anything printed
    goes to stderr, off the protocol's pipe."""
    # The protocol keeps descriptors of its own; the usual 0 and 1 then point elsewhere, so that
    # nothing else a solve prints or reads, from Python or from C, can reach the protocol's pipes.
    requests, replies = os.dup(0), os.dup(1)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.dup2(2, 1)
    os.close(null)
    sys.stdout = sys.stderr
    import torch

    torch.set_num_threads(1)
    while True:
        try:
            request = _read_frame(requests)
        except EOFError:
            return
        try:
            function, item = pickle.loads(request)
            reply = (True, function(item))
        except Exception as err:  # noqa: BLE001 - the task raises it, with its own traceback
            reply = (False, err)
        try:
            data = pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL)
        except (pickle.PicklingError, TypeError, AttributeError) as err:
            data = pickle.dumps((False, RuntimeError(f"{reply[1]!r} (not picklable: {err})")))
        _write_frame(replies, data)


if __name__ == "__main__":
    try:
        serve()
    except (BrokenPipeError, KeyboardInterrupt):  # the harvest is gone, or Ctrl-C reached the group
        pass

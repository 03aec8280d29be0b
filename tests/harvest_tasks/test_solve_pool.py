"""The solve pool (harvest_tasks/solve_pool.py): the same results as in this thread, the workers'
errors raised here, a killed worker's work done anyway, and no process outliving its harvest."""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
import torch

from harvest_tasks import solve_pool
from harvest_tasks.solve_pool import beside_workers, shared_map, workers_for
from tests.conftest import REPO_ROOT


def _square_sum(item):
    """A pure function of a plain array, picklable by reference."""
    values, seed = item
    return float(np.sum(values.astype(np.float64) ** 2)) + seed, os.getpid()


def _fails(item):
    raise ValueError(f"bad item {item}")


def _slow_pid(item):
    time.sleep(0.2)
    return os.getpid()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except OSError:
        return False
    # A zombie (ended, not yet reaped by its parent) counts as gone.
    with open(f"/proc/{pid}/stat") as stat:
        return stat.read().rsplit(")", 1)[1].split()[0] != "Z"


def test_workers_follow_the_task_threads_on_the_cpu_only():
    assert workers_for(torch.device("cpu"), 1) == 0
    assert workers_for(torch.device("cpu"), 2) == 1
    assert workers_for(torch.device("cpu"), 64) == solve_pool.MAX_WORKERS
    assert workers_for(torch.device("cuda"), 8) == 0
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        assert workers_for(torch.device("cpu")) == 1  # the threads the task was given
    finally:
        torch.set_num_threads(before)


def test_beside_workers_runs_one_thread_and_restores_the_count():
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with beside_workers(1):
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
        with beside_workers(0):
            assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def _threads_pid(_):
    return torch.get_num_threads(), os.getpid()


def test_this_thread_runs_one_torch_thread_beside_workers_only():
    _ready_worker()
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        beside = list(shared_map(_threads_pid, list(range(8)), workers=1))
        assert {threads for _, (threads, pid) in beside if pid == os.getpid()} == {1}
        assert torch.get_num_threads() == 2  # restored once the map is done
        assert {threads for _, (threads, _) in shared_map(_threads_pid, list(range(8)), workers=0)} == {2}
    finally:
        torch.set_num_threads(before)


def test_shared_map_gives_every_item_once_with_the_same_values_as_here():
    rng = np.random.default_rng(0)
    items = [(rng.normal(size=(50, 50)).astype(np.float32), seed) for seed in range(12)]
    here = dict(shared_map(_square_sum, items, workers=0))
    shared = list(shared_map(_square_sum, items, workers=1))
    assert sorted(index for index, _ in shared) == list(range(len(items)))
    assert {index: value for index, (value, _) in shared} == {index: value for index, (value, _) in here.items()}
    pids = {pid for _, (_, pid) in shared}
    assert os.getpid() in pids  # this thread worked too


def _ready_worker() -> int:
    """A running worker that has answered (started, imported torch): its pid. A worker still
    starting takes no part, and on a loaded machine it may start slower than a test's items run."""
    pid = solve_pool.POOL.executor(1).submit(_slow_pid, None).result(timeout=120)
    assert pid != os.getpid()
    return pid


@pytest.mark.slow
def test_a_worker_does_part_of_the_work():
    # Each item takes 0.2 s: while this thread sleeps through one, the worker answers others.
    _ready_worker()
    items = list(range(16))
    pids = [pid for _, pid in shared_map(_slow_pid, items, workers=1)]
    assert len(pids) == len(items)
    assert len(set(pids)) == 2


def _prints_below_python(item):
    """Writes to descriptor 1 and reads descriptor 0 as C code would (os.write, os.read, not
    print), then returns a reply larger than a pipe's buffer."""
    os.write(1, b"noise on stdout\n")
    # Only where something waits there: the items this test's own process solves must not block
    # on a terminal's stdin.
    if select.select([0], [], [], 0)[0]:
        try:
            os.read(0, 1)
        except OSError:
            pass
    return np.full((17, 16, 16, 16), item, np.float32), os.getpid()


def test_what_a_solve_prints_does_not_reach_the_protocol():
    worker_pid = _ready_worker()
    results = dict(shared_map(_prints_below_python, list(range(8)), workers=1))
    assert sorted(results) == list(range(8))
    for item, (values, _) in results.items():
        assert values.shape == (17, 16, 16, 16) and (values == item).all()
    assert worker_pid in {pid for _, pid in results.values()}
    assert _ready_worker() == worker_pid  # the same worker, still in step with this process


def test_an_error_in_a_worker_is_raised_here():
    with pytest.raises(ValueError, match="bad item"):
        list(shared_map(_fails, list(range(6)), workers=1))


@pytest.mark.slow
def test_a_killed_worker_loses_no_item_and_is_replaced():
    _ready_worker()
    items = list(range(10))
    killed = []

    def kill_a_worker():
        for pid in solve_pool.POOL.worker_pids():
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
            return

    done = []
    for index, pid in shared_map(_slow_pid, items, workers=1):
        done.append(index)
        if len(done) == 2:
            kill_a_worker()
    assert sorted(done) == items
    assert killed
    replacement = _ready_worker()
    assert replacement != killed[0]
    pids = {pid for _, pid in shared_map(_slow_pid, items, workers=1)}
    assert pids == {os.getpid(), replacement}  # the new worker took part


def _descendants(pid: int) -> set[int]:
    """Every live process below `pid` (its children, theirs, ...), from /proc."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as stat:
                    parent = int(stat.read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            children.setdefault(parent, []).append(int(entry))
    found, frontier = set(), [pid]
    while frontier:
        for child in children.get(frontier.pop(), []):
            found.add(child)
            frontier.append(child)
    return found


@pytest.mark.slow
def test_no_process_outlives_a_killed_harvest(tmp_path):
    script = textwrap.dedent("""
        import time
        from harvest_tasks import solve_pool
        from tests.harvest_tasks.test_solve_pool import _slow_pid
        pool = solve_pool.POOL.executor(2)
        # Two items at once, each 0.2 s: both workers are up when both have answered.
        while len(set(f.result() for f in [pool.submit(_slow_pid, None) for _ in range(2)])) < 2:
            pass
        print(" ".join(str(pid) for pid in solve_pool.POOL.worker_pids()), flush=True)
        time.sleep(60)
    """)
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                              cwd=REPO_ROOT)
    try:
        line = parent.stdout.readline()
        worker_pids = [int(pid) for pid in line.split()]
        below = _descendants(parent.pid)
        assert len(worker_pids) == 2 and set(worker_pids) <= below
        assert len(below) > len(worker_pids)  # the forkserver they came from too
    finally:
        parent.kill()
        parent.wait()
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(_pid_alive(pid) for pid in below):
        time.sleep(0.1)
    assert [pid for pid in below if _pid_alive(pid)] == []


@pytest.mark.slow
@pytest.mark.model
def test_person_frames_solved_by_workers_equal_those_solved_here(multiperson_demo_round):
    from harvest_tasks.device import default_device
    from harvest_tasks.evidence.person_frames import harvest_person_frames
    from harvest_tasks.store.reads import read_array

    ctx = multiperson_demo_round
    frames = np.arange(ctx.plan.num_frames)
    limb_lengths = read_array(ctx.round["limb_lengths"])
    here = {(f, p): frame for f, p, frame in harvest_person_frames(ctx, frames, limb_lengths, default_device(), 0)}
    shared = {(f, p): frame for f, p, frame in harvest_person_frames(ctx, frames, limb_lengths, default_device(), 1)}
    assert len(here) > ctx.plan.num_frames  # several people
    assert shared.keys() == here.keys()
    for key, frame in here.items():  # both at one torch thread: the same arithmetic
        np.testing.assert_array_equal(shared[key].mean, frame.mean)
        np.testing.assert_array_equal(shared[key].window, frame.window)
        np.testing.assert_array_equal(shared[key].window_origin, frame.window_origin)

"""The local Dask cluster of `--runner dask`: its workers allocate memory, take threads and end as a
`harvest run` process does, and the PS chunks are separate tasks there (issue 30: a Dask worker
solved the PS at half the speed of the threads runner's processes)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flows.harvest_session import plan_session
from flows.runners import task_runner
from harvest_tasks.synthetic.scenes import make_synthetic_session
from storage_schemas.configs import PipelineConfig
from tests.conftest import REPO_ROOT

PAGE = 4096
BUFFER = 1 << 20  # a PS solve's buffers are of this order (a 64^3 float32 grid is 1 MiB)
ROUNDS = 100


def _refaults() -> int:
    """Minor page faults of ROUNDS buffers of BUFFER bytes, each filled and freed: with glibc's
    sliding mmap threshold the freed buffer is reused (a few hundred faults in all); with any
    MALLOC_TRIM_THRESHOLD_ in the environment each is mapped afresh, every page faulted in
    (ROUNDS x BUFFER / PAGE)."""
    import resource

    import numpy as np

    def faults() -> int:
        return resource.getrusage(resource.RUSAGE_SELF).ru_minflt

    np.ones(2 * BUFFER // 8)
    before = faults()
    for _ in range(ROUNDS):
        np.ones(BUFFER // 8)
    return faults() - before


def _worker_state() -> dict:
    from prefect.settings import PREFECT_API_URL

    from harvest_tasks.solve_pool import workers_for
    from harvest_tasks.threads import threads_for_tasks

    return {"trim": os.environ.get("MALLOC_TRIM_THRESHOLD_"), "refaults": _refaults(),
            "threads": threads_for_tasks(1), "pool_workers": workers_for("cpu"),
            "preloaded": "flows.dask_workers" in sys.modules, "parent": os.getppid(),
            "forked_with_torch": "flows.dask_forkserver" in sys.modules and "torch" in sys.modules,
            "api_url": PREFECT_API_URL.value()}


def worker_states(api_url: str) -> dict:
    """What each worker of a local cluster reports from a task: the cluster made as `harvest run`
    makes it, in a process of its own (the forkserver is one per process: in this one, another
    test's solve pool may have started it already), the run's API URL set once the workers'
    forkserver runs, as a temporary server's is."""
    from multiprocessing import forkserver

    runner = task_runner("dask", 2)
    os.environ["PREFECT_API_URL"] = api_url
    with runner:
        client = runner.client
        workers = list(client.scheduler_info()["workers"])
        # As a task, in the worker's task thread, where a stage task would decide its threads.
        states = client.gather([client.submit(_worker_state, pure=False, workers=[address], allow_other_workers=False)
                                for address in workers])
    return {"forkserver": forkserver._forkserver._forkserver_pid, "workers": states}


@pytest.mark.slow
def test_local_dask_workers_allocate_and_thread_as_a_harvest_process():
    api_url = "http://127.0.0.1:9/api"
    code = ("import json, sys; from tests.flows.test_dask_runner import worker_states; "
            f"print(json.dumps(worker_states({api_url!r})))")
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO_ROOT, env=env,
                          timeout=300)
    assert done.returncode == 0, done.stderr
    reported = json.loads(done.stdout.splitlines()[-1])
    states = reported["workers"]
    assert len(states) == 2
    for state in states:
        # Dask's nanny default (MALLOC_TRIM_THRESHOLD_=65536) made every freed buffer go back to the
        # kernel: 30x the page faults and twice the time of a PS chunk.
        assert state["trim"] is None
        assert state["refaults"] < ROUNDS * BUFFER // PAGE // 10, state
        # One torch thread per worker thread and no solve pool beside it: the two workers are the cores.
        assert state["threads"] == 1
        assert state["pool_workers"] == 0
        assert state["preloaded"]
        # A fork of the forkserver that imported the workers' modules once, for all of them...
        assert state["parent"] == reported["forkserver"]
        assert state["forked_with_torch"]
        # ...reporting to the API its run was given after that forkserver had started.
        assert state["api_url"] == api_url


def test_the_workers_forkserver_exits_without_the_teardown():
    """It holds the command's output streams: a teardown of torch and Prefect kept a pipe reading
    them open for 1.7 s past the command's end."""
    code = ("import atexit; atexit.register(print, 'teardown ran'); import flows.dask_forkserver; "
            "import sys; print('imported', 'torch' in sys.modules, 'harvest_tasks.stages.ps' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO_ROOT, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["imported", "True", "True"]


def test_a_closed_worker_sends_prefects_queues_and_exits_before_the_other_exit_handlers():
    """Dask awaits the teardown in the worker's event loop: Prefect's queues are drained there and
    then, outside any loop (inside one, the drain hands back a coroutine that nothing awaits), and
    the exit comes before the interpreter's teardown."""
    code = ("import asyncio, atexit; atexit.register(print, 'teardown ran')\n"
            "from prefect.events.worker import EventsWorker\n"
            "from prefect.logging.handlers import APILogWorker\n"
            "def drain(timeout=None):\n"
            "    print('drained', 'in-a-loop' if asyncio._get_running_loop() else 'outside-a-loop')\n"
            "APILogWorker.drain_all = EventsWorker.drain_all = staticmethod(drain)\n"
            "from flows.dask_workers import dask_teardown\n"
            "asyncio.run(dask_teardown(None)); print('closed')\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO_ROOT, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["drained", "outside-a-loop"] * 2 + ["closed"] + ["drained", "outside-a-loop"] * 2


@pytest.mark.slow
def test_with_dask_the_ps_chunks_are_tasks_of_their_own(tmp_path):
    """A process with a thread pool runs its PS as one task through its chunks (over its cores through
    the solve pool); the Dask runner (parallel_tasks None) maps them, one task per chunk, so that its
    one-thread workers solve chunks side by side."""
    session = make_synthetic_session(tmp_path / "walk", num_frames=8, seed=3).path
    config = PipelineConfig(chunk_frames=4)
    dask = plan_session.fn(str(session), str(tmp_path / "dask"), config, None, 0, None)
    threads = plan_session.fn(str(session), str(tmp_path / "threads"), config, None, 0, 2)
    assert dask.num_chunks == 2
    assert not dask.whole_stage("ps")
    assert dask.tasks_at_once("ps") == 1
    assert threads.whole_stage("ps")


def _descendants(pid: int) -> dict[int, str]:
    """{pid: command line} of every live process below `pid`."""
    from tests.flows.test_orchestration import children

    found, frontier = {}, [pid]
    while frontier:
        below = children(frontier.pop())
        found.update(below)
        frontier.extend(below)
    return found


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds the workers' processes in /proc")
def test_a_killed_dask_run_leaves_no_process(tmp_path):
    """kill -9 of the command once its workers run: its forkserver, the workers forked from it, the
    temporary server and its watchdog all go."""
    from tests.flows.test_orchestration import alive, children, harvest_to_kill

    harvest, _ = harvest_to_kill(tmp_path, "--runner", "dask", "--workers", "2")
    started: dict[int, str] = {}
    try:
        deadline = time.monotonic() + 300
        while True:  # until the cluster's workers run: forks of the forkserver, the command's child
            assert harvest.poll() is None, (tmp_path / "harvest.log").read_text()
            assert time.monotonic() < deadline
            forkservers = [pid for pid, cmdline in children(harvest.pid).items() if "forkserver" in cmdline]
            if forkservers and len(children(forkservers[0])) >= 2:
                break
            time.sleep(0.2)
        started = _descendants(harvest.pid)
        assert sum("uvicorn" in cmdline for cmdline in started.values()) == 1, started
        harvest.send_signal(signal.SIGKILL)
        harvest.wait(timeout=60)
        deadline = time.monotonic() + 30
        while any(alive(pid) for pid in started) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert {pid: cmdline for pid, cmdline in started.items() if alive(pid)} == {}
    finally:
        harvest.kill()
        for pid in started:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)

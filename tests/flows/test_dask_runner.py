"""The local Dask cluster of `--runner dask`: its workers allocate memory, take threads and end as a
`harvest run` process does, and the PS chunks are separate tasks there (issue 30: a Dask worker
solved the PS at half the speed of the threads runner's processes)."""

from __future__ import annotations

import os
import subprocess
import sys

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
    from harvest_tasks.solve_pool import workers_for
    from harvest_tasks.threads import threads_for_tasks

    return {"trim": os.environ.get("MALLOC_TRIM_THRESHOLD_"), "refaults": _refaults(),
            "threads": threads_for_tasks(1), "pool_workers": workers_for("cpu"),
            "preloaded": "flows.dask_workers" in sys.modules}


@pytest.mark.slow
def test_local_dask_workers_allocate_and_thread_as_a_harvest_process():
    with task_runner("dask", 2) as runner:
        client = runner.client
        workers = list(client.scheduler_info()["workers"])
        # As a task, in the worker's task thread, where a stage task would decide its threads.
        states = client.gather([client.submit(_worker_state, pure=False, workers=[address], allow_other_workers=False)
                                for address in workers])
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


def test_a_closed_worker_exits_before_the_other_exit_handlers_and_the_teardown():
    code = ("import atexit; atexit.register(print, 'teardown ran'); "
            "from flows.dask_workers import dask_teardown; dask_teardown(None); print('closed')")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO_ROOT, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["closed"]


@pytest.mark.slow
def test_with_dask_the_ps_chunks_are_tasks_of_their_own(tmp_path):
    """A process with a thread pool runs its PS chunks one after the other (each over its cores through
    the solve pool); the Dask runner (parallel_tasks None) maps them, one task per chunk, so that its
    one-thread workers solve chunks side by side."""
    session = make_synthetic_session(tmp_path / "walk", num_frames=8, seed=3).path
    config = PipelineConfig(chunk_frames=4)
    dask = plan_session.fn(str(session), str(tmp_path / "dask"), config, None, 0, None)
    threads = plan_session.fn(str(session), str(tmp_path / "threads"), config, None, 0, 2)
    assert dask.num_chunks == 2
    assert not dask.sequential("ps") and not dask.whole_stage("ps")
    assert dask.tasks_at_once("ps") == 1
    assert threads.sequential("ps")

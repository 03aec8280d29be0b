"""The Prefect layer's own behaviour: cache identity, rounds, run names and logs, threads per
task, retries, one-line user errors, the temporary server's life and the Dask address check."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import zarr
from prefect.states import Failed

from flows.failures import is_transient, retry_transient
from flows.harvest_session import (
    STAGE_CACHE_POLICY,
    HarvestRequest,
    StageCall,
    harvest_session,
    merge_chunk_results,
    run_stage,
)
from flows.progress import report, reporting_to
from flows.runners import check_dask_address
from harvest_tasks import stages
from storage_schemas.errors import HarvestError
from harvest_tasks.synthetic.scenes import make_synthetic_session
from harvest_tasks.threads import threads_per_task
from storage_schemas.configs import PipelineConfig
from tests.conftest import REPO_ROOT

CONFIG = PipelineConfig(chunk_frames=4)
CALL = StageCall(stage="ps", key="0123456789abcdef", store_instance="a" * 32, round_index=0, chunk=1, frames=(4, 7))
CHANGED = {"stage": "limbs", "key": "fedcba9876543210", "store_instance": "b" * 32, "round_index": 1, "chunk": 0,
           "frames": (0, 3)}


def request(**changes) -> HarvestRequest:
    fields = {"session_path": "/sessions/walk", "store_uri": "/stores/a", "config": CONFIG,
              "stage_keys": dict.fromkeys(stages.STAGES, "0123456789abcdef"), "store_instance": "a" * 32,
              "frame_start": 0, "frame_stop": 8, "num_chunks": 2, "parallel_tasks": 4}
    return HarvestRequest(**{**fields, **changes})


def cache_key(call: StageCall, req: HarvestRequest) -> str:
    return STAGE_CACHE_POLICY.compute_key(task_ctx=SimpleNamespace(task=run_stage), inputs={"call": call, "request": req},
                                          flow_parameters={})


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory):
    return make_synthetic_session(tmp_path_factory.mktemp("orchestration") / "walk", num_frames=8, seed=3).path


def chunk_result(computed: int, seconds: float, cached: bool = False) -> stages.StageResult:
    return stages.StageResult(stage="ps", uri="/stores/a/walk.zarr", key="0123456789abcdef", chunks_total=2,
                              chunks_computed=computed, seconds=seconds, cached=cached)


def test_a_stage_of_chunk_tasks_reports_its_wall_time_not_the_sum_of_its_tasks():
    # Two tasks of 3 s each, side by side: the stage took 3.2 s, not 6.
    merged = merge_chunk_results("ps", [chunk_result(1, 3.0), chunk_result(1, 3.0)], seconds=3.2)
    assert (merged.chunks_computed, merged.seconds, merged.cached) == (2, 3.2, False)
    # A cache hit computed nothing in this run: no seconds, whatever the flow spent asking.
    cached = merge_chunk_results("ps", [chunk_result(0, 0.0, cached=True)] * 2, seconds=0.4)
    assert (cached.chunks_computed, cached.seconds, cached.cached) == (0, 0.0, True)
    partly = merge_chunk_results("ps", [chunk_result(0, 0.0, cached=True), chunk_result(1, 2.5)], seconds=2.7)
    assert (partly.chunks_computed, partly.seconds, partly.cached) == (1, 2.7, False)


def test_changed_fields_cover_every_field_of_a_stage_call():
    assert set(CHANGED) == set(StageCall.model_fields)


@pytest.mark.parametrize("field", sorted(CHANGED))
def test_changing_any_field_of_a_stage_call_changes_its_cache_key(field):
    assert getattr(CALL, field) != CHANGED[field]
    assert cache_key(CALL.model_copy(update={field: CHANGED[field]}), request()) != cache_key(CALL, request())


def test_how_the_context_is_rebuilt_is_not_part_of_the_key():
    moved = request(session_path="/elsewhere/walk", store_uri="s3://bucket/a", parallel_tasks=1)
    assert cache_key(CALL, moved) == cache_key(CALL, request())


def test_a_request_derives_each_call_from_its_own_fields():
    req = request(round_index=3, frame_start=10, frame_stop=17, config=PipelineConfig(chunk_frames=4))
    call = req.call("ps", 1)
    assert call.round_index == 3
    assert call.store_instance == req.store_instance
    assert call.key == req.stage_keys["ps"]
    assert call.frames == (14, 16)  # the last chunk is short
    assert req.call("cubes").frames == (10, 16)
    assert call.label() == "ps frames 14-16"


def test_tasks_at_once_follows_the_thread_pool_and_the_chunks():
    assert request(parallel_tasks=4).tasks_at_once("ps") == 2  # only 2 chunks
    assert request(parallel_tasks=1).tasks_at_once("ps") == 1
    assert request(parallel_tasks=4).tasks_at_once("cubes") == 1  # one task for the stage
    assert request(parallel_tasks=4, sequential_evidence=True).tasks_at_once("evidence") == 1
    assert request(parallel_tasks=4, sequential_ps=True).tasks_at_once("ps") == 1
    assert request(parallel_tasks=None).tasks_at_once("ps") == 1  # Dask: decided in the worker


def test_video_evidence_runs_as_one_task_that_reports_its_chunks(monkeypatch):
    from flows import harvest_session

    assert request(sequential_evidence=True).whole_stage("evidence")
    assert not request().whole_stage("evidence")  # heatmaps.zarr sessions: a task per chunk
    assert not request(sequential_evidence=True).whole_stage("ps")  # Dask maps the PS chunks
    assert request(sequential_ps=True).whole_stage("ps")  # PS in this process, over its workers
    # The whole stage's task forwards its chunk counts to the run's printer, which a chunk task
    # leaves to the flow.
    seen = []
    monkeypatch.setattr(harvest_session, "report_progress", lambda *args: seen.append(args))
    monkeypatch.setattr(harvest_session, "load_session", lambda *args: None)
    monkeypatch.setattr(harvest_session.stages, "HarvestContext", lambda *args, progress, **kwargs: progress)
    progress = request(sequential_evidence=True).context(whole_stage=True)
    progress("evidence", 2, 7)
    progress("heatmaps frames 16-31", 4, 16)
    assert seen == [("evidence", 2, 7), ("heatmaps frames 16-31", 4, 16)]
    assert request().context() is harvest_session.report_within_chunk


def test_threads_per_task_splits_the_cores():
    assert threads_per_task(1, cores=16) == 16
    assert threads_per_task(2, cores=16) == 8
    assert threads_per_task(3, cores=16) == 5
    assert threads_per_task(4, cores=2) == 1
    assert threads_per_task(0, cores=2) == 2


@pytest.mark.slow
def test_a_task_outside_dask_does_not_import_distributed_to_find_out():
    code = ("import sys; from harvest_tasks.threads import threads_for_tasks; threads_for_tasks(2); "
            "print('distributed' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                          cwd=REPO_ROOT)
    assert done.stdout.strip() == "False"


def test_a_task_in_a_dask_worker_knows_it_is_in_one():
    from distributed import Client, LocalCluster

    from harvest_tasks.threads import in_dask_worker

    assert not in_dask_worker()
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        assert client.submit(in_dask_worker, pure=False).result(timeout=60) is True


def test_progress_goes_to_the_listener_of_its_context_only():
    seen = []
    with reporting_to(lambda stage, done, total: seen.append((stage, done, total))):
        report("ps", 1, 2)
    report("ps", 2, 2)
    assert seen == [("ps", 1, 2)]


@pytest.mark.parametrize("exc, transient", [
    (ConnectionResetError("peer reset"), True),
    (TimeoutError("read timed out"), True),
    (OSError(5, "Input/output error"), True),
    (HarvestError("heatmaps.zarr chunk 3 is corrupt"), False),
    (FileNotFoundError(2, "No such file", "x.zarr"), False),
    (PermissionError(13, "Permission denied", "store"), False),
    (TypeError("a bug"), False),
])
def test_only_transient_errors_are_retried(exc, transient):
    assert is_transient(exc) is transient
    assert retry_transient(None, None, Failed(data=exc)) is transient


@pytest.fixture(scope="module")
def two_rounds(session_dir, tmp_path_factory, prefect_harness):
    """Round 0, then round 1 with round 0's config, into one store; the threads each stage's
    tasks ran with."""
    store = tmp_path_factory.mktemp("rounds") / "store"
    threads: dict[str, set[int]] = {}

    def recording(stage, function):
        def run(ctx, **kwargs):
            import torch

            threads.setdefault(stage, set()).add(torch.get_num_threads())
            return function(ctx, **kwargs)
        return run

    with pytest.MonkeyPatch.context() as patch:
        for stage, function in list(stages.STAGE_FUNCTIONS.items()):
            patch.setitem(stages.STAGE_FUNCTIONS, stage, recording(stage, function))
        first = harvest_session(str(session_dir), str(store), CONFIG, report=False, return_state=True)
        second = harvest_session(str(session_dir), str(store), CONFIG, round_index=1, report=False, return_state=True)
    return store, first, second, threads


@pytest.mark.slow
def test_round_1_with_round_0s_config_is_computed(two_rounds):
    store, _, second, _ = two_rounds
    results = second.result()
    assert [r.cached for r in results] == [False] * len(stages.STAGES)
    assert [r.chunks_computed for r in results] == [2, 1, 1, 1, 2, 1]
    group = zarr.open_group(str(store / "walk.zarr" / "round-1"), mode="r")
    for stage in stages.STAGES:
        assert np.asarray(group[f"done/{stage}"][:]).all(), stage
    assert np.isfinite(group["mean"][:]).all()


def test_stage_tasks_use_the_threads_of_their_concurrency(two_rounds):
    threads = two_rounds[3]
    assert threads["evidence"] == {threads_per_task(2)}  # heatmaps.zarr evidence: two chunks mapped at once
    # PS is one task through its chunks, with every core (spent on worker processes)
    assert threads["ps"] == {threads_per_task(1)}
    assert threads["cubes"] == {threads_per_task(1)}


def test_runs_are_named_after_session_round_stage_and_frames(two_rounds):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import FlowRunFilter, FlowRunFilterId

    second = two_rounds[2]
    flow_run_id = second.state_details.flow_run_id
    with get_client(sync_client=True) as client:
        assert client.read_flow_run(flow_run_id).name == "walk round 1"
        names = {t.name for t in client.read_task_runs(flow_run_filter=FlowRunFilter(id=FlowRunFilterId(any_=[flow_run_id])))}
    # PS in the flow's process is one task through its chunks (HarvestRequest.whole_stage)
    assert {"plan round 1", "evidence frames 0-3", "evidence frames 4-7", "cubes frames 0-7", "limbs frames 0-7",
            "ps frames 0-7", "selection frames 0-7"} <= names
    assert not {"ps frames 0-3", "ps frames 4-7"} & names


def test_the_runs_figures_reach_the_run_log(two_rounds):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import LogFilter, LogFilterFlowRunId
    from prefect.logging.handlers import APILogHandler

    second = two_rounds[2]
    APILogHandler().flush()  # logs reach the API in batches: send what is queued
    with get_client(sync_client=True) as client:
        logs = client.read_logs(LogFilter(flow_run_id=LogFilterFlowRunId(any_=[second.state_details.flow_run_id])))
    messages = "\n".join(log.message for log in logs)
    assert "walk round 1: frames 0-7 in 2 chunks of 4" in messages
    assert "ps: 2/2 chunks computed in" in messages
    assert "cube_side=" in messages
    assert "selected_fraction=" in messages


@pytest.mark.slow
def test_a_user_error_in_a_stage_is_one_line_and_not_retried(session_dir, tmp_path, capfd, monkeypatch, prefect_harness):
    from flows.cli import main

    calls = []

    def broken(ctx, **kwargs):
        calls.append(1)
        raise HarvestError("cubes: no frame has two views of any joint")

    monkeypatch.setitem(stages.STAGE_FUNCTIONS, "cubes", broken)
    code = main(["run", str(session_dir), "--store", str(tmp_path / "store")])
    err = capfd.readouterr().err
    assert code == 2
    assert [line for line in err.splitlines() if line.startswith("harvest: error:")] == [
        "harvest: error: cubes: no frame has two views of any joint"]
    assert "Traceback" not in err
    assert len(calls) == 1


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_an_existing_dask_cluster_needs_a_prefect_api(session_dir, tmp_path, capfd, monkeypatch):
    from prefect.settings import PREFECT_API_URL, temporary_settings

    from flows.cli import main

    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    with temporary_settings(restore_defaults={PREFECT_API_URL}):  # not the test harness's server
        code = main(["run", str(session_dir), "--store", str(tmp_path / "store"), "--runner", "dask",
                     "--dask-address", f"tcp://127.0.0.1:{free_port()}"])
    err = capfd.readouterr().err
    assert code == 2
    assert "PREFECT_API_URL" in err
    assert not (tmp_path / "store").exists()


def test_an_unreachable_dask_scheduler_is_one_line():
    port = free_port()
    with pytest.raises(HarvestError, match=f"no Dask scheduler answers at 127.0.0.1:{port}"):
        check_dask_address(f"tcp://127.0.0.1:{port}", api_url="http://127.0.0.1:4200/api", timeout_s=2)


def children(pid: int) -> dict[int, str]:
    """{pid: command line} of the live (not zombie) children of `pid`."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        state, ppid = stat.rsplit(")", 1)[1].split()[:2]
        if int(ppid) == pid and state != "Z":
            found[int(entry.name)] = cmdline
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def harvest_to_kill(tmp_path: Path, *options: str) -> tuple[subprocess.Popen, Path]:
    """`harvest run` of a 24-frame walk in chunks of 2, with its own temporary server (no
    PREFECT_API_URL) and Prefect home, logging to tmp_path/harvest.log: the process and its store."""
    session = make_synthetic_session(tmp_path / "walk", num_frames=24, seed=4).path
    (tmp_path / "config.toml").write_text("chunk_frames = 2\n")
    store = tmp_path / "store"
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env.update(PREFECT_HOME=str(tmp_path / "prefect"), PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS="180",
               PREFECT_SERVER_ANALYTICS_ENABLED="false", DO_NOT_TRACK="1")
    with open(tmp_path / "harvest.log", "w") as log:
        harvest = subprocess.Popen([sys.executable, "-m", "flows.cli", "run", str(session), "--store", str(store),
                                    "--config", str(tmp_path / "config.toml"), *options], env=env, stdout=log,
                                   stderr=log)
    return harvest, store


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds the server's process in /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_a_killed_harvest_leaves_no_temporary_server(tmp_path, sig):
    harvest, store = harvest_to_kill(tmp_path)
    started = []
    try:
        deadline = time.monotonic() + 240
        while not (store / "walk.zarr" / "round-0").exists():  # the plan task ran: the server is up
            assert harvest.poll() is None, (tmp_path / "harvest.log").read_text()
            assert time.monotonic() < deadline
            time.sleep(0.2)
        started = list(children(harvest.pid))
        servers = [pid for pid, cmdline in children(harvest.pid).items() if "uvicorn" in cmdline]
        assert len(servers) == 1, children(harvest.pid)
        harvest.send_signal(sig)
        harvest.wait(timeout=60)
        deadline = time.monotonic() + 30
        while any(alive(pid) for pid in started) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not alive(servers[0])
        assert [pid for pid in started if alive(pid)] == []  # the watchdog is gone too
    finally:
        harvest.kill()
        for pid in started:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="finds the server's process in /proc")
def test_an_early_server_answers_and_leaves_nothing_behind(monkeypatch):
    from urllib.request import urlopen

    from prefect.settings import PREFECT_API_URL, temporary_settings

    from flows.prefect_api import early_server, prefect_api

    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    with temporary_settings(restore_defaults={PREFECT_API_URL}):  # not the test harness's server
        with early_server() as server:
            assert server is not None
            from flows.prefect_api import _WATCHDOGS

            ours = {server.process.pid, _WATCHDOGS[server.process.pid][1].pid}
            assert ours <= set(children(os.getpid()))
            with prefect_api(server) as url:
                assert url == server.api_url
                assert os.environ["PREFECT_API_URL"] == url
                with urlopen(f"{url}/health", timeout=10) as response:
                    assert response.status == 200
            assert "PREFECT_API_URL" not in os.environ
            assert alive(server.process.pid)  # the block that started it stops it
        deadline = time.monotonic() + 10
        while any(alive(pid) for pid in ours) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert [pid for pid in ours if alive(pid)] == []  # server and watchdog


def test_no_early_server_where_an_api_is_configured(monkeypatch):
    from flows.prefect_api import early_server

    monkeypatch.setenv("PREFECT_API_URL", "http://127.0.0.1:9/api")
    with early_server() as server:
        assert server is None

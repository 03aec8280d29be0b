"""bench_trial: the balancing trial's session, the running Prefect server it starts and stops, the
alternation of the two ways with their medians against the goals (a stand-in for `harvest run`),
and once through the real command on a few frames (slow)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import urllib.request

import pytest

from bench import bench_trial
from tests.conftest import skip_or_fail


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as stat:  # a zombie is gone for our purposes
        return stat.read().rsplit(")", 1)[1].split()[0] != "Z"


def test_the_medians_are_judged_against_their_goals():
    assert bench_trial.summary([30.0, 40.0, 31.0], 33.0) == {
        "runs_s": [30.0, 40.0, 31.0], "median_s": 31.0, "min_s": 30.0, "max_s": 40.0, "goal_s": 33.0, "pass": True}
    assert not bench_trial.summary([30.0, 34.0, 35.0], 33.0)["pass"]


def test_the_ways_alternate_and_only_the_server_runs_name_the_api(monkeypatch, tmp_path):
    calls = []

    def harvest_run(session, store, options=(), kill_when=None, api_url=None):
        calls.append((store.name, api_url, options))
        return {"wall_s": 20.0 + len(calls), "stage_s": {"ps": 1.0}}

    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    monkeypatch.setattr(bench_trial, "harvest_run", harvest_run)
    monkeypatch.setattr(bench_trial, "trial_session", lambda root: root)
    monkeypatch.setattr(bench_trial, "running_prefect_server", _fake_server)
    result = bench_trial.bench_trial(repeats=2, frames="0:4", workdir=str(tmp_path), with_bench_ps=False)
    assert [name for name, _, _ in calls] == ["store-bare-0", "store-server-0", "store-bare-1", "store-server-1"]
    assert [api for _, api, _ in calls] == [None, "http://127.0.0.1:1/api", None, "http://127.0.0.1:1/api"]
    assert all(options == ("--frames", "0:4") for _, _, options in calls)
    assert result["bare"]["runs_s"] == [21.0, 23.0] and result["server"]["runs_s"] == [22.0, 24.0]
    assert result["bare"]["median_s"] == 22.0 and result["bare"]["goal_s"] == 33.0
    assert result["server"]["goal_s"] == 28.0 and result["server"]["api_url"] == "started here"
    json.dumps(result, allow_nan=False)
    assert list(tmp_path.iterdir()) == []  # the scratch folder is removed


def _fake_server(home):
    from contextlib import contextmanager

    @contextmanager
    def serve():
        yield "http://127.0.0.1:1/api"

    return serve()


def test_repeats_below_one_are_refused():
    with pytest.raises(ValueError, match="repeats must be at least 1"):
        bench_trial.bench_trial(repeats=0)


def test_repeats_is_an_option_of_the_scale_and_trial_benchmarks_alone():
    from flows.cli_parser import build_parser
    from flows.commands.operations import cmd_bench
    from storage_schemas.errors import HarvestError

    with pytest.raises(HarvestError, match="--repeats: for the scale and trial benchmarks, not ps"):
        cmd_bench(build_parser().parse_args(["bench", "ps", "--repeats", "2"]))
    with pytest.raises(HarvestError, match="--repeats must be at least 1"):
        cmd_bench(build_parser().parse_args(["bench", "trial", "--repeats", "0"]))


def test_a_named_server_that_does_not_answer_is_refused(monkeypatch, tmp_path):
    import socket

    with socket.socket() as probe:  # a loopback port nobody listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    monkeypatch.setenv("PREFECT_API_URL", f"http://127.0.0.1:{port}/api")
    with pytest.raises(RuntimeError, match="does not answer its health check"):
        with bench_trial.running_prefect_server(tmp_path / "home"):
            pass
    assert not (tmp_path / "home").exists()  # nothing started, nothing written


@pytest.mark.slow
@pytest.mark.server
def test_the_server_it_starts_answers_and_leaves_nothing_behind(monkeypatch, tmp_path):
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    with bench_trial.running_prefect_server(tmp_path / "home") as api_url:
        assert api_url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(f"{api_url}/health", timeout=5) as response:
            assert response.status == 200
        group = _process_group_of(api_url)
        assert group, "the server's processes"
    deadline = time.monotonic() + 10
    while any(_alive(pid) for pid in group) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [pid for pid in group if _alive(pid)]
    assert (tmp_path / "home" / "server.log").exists()


def _process_group_of(api_url: str) -> list[int]:
    """The processes of the group that listens on the API's port (its `prefect server start`)."""
    port = api_url.split(":")[2].split("/")[0]
    leaders = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as cmdline:
                argv = cmdline.read().split(b"\0")
        except OSError:
            continue
        if b"server" in argv and b"start" in argv and port.encode() in argv:
            leaders.append(int(entry))
    group = set()
    for leader in leaders:
        pgid = os.getpgid(leader)
        for entry in os.listdir("/proc"):
            if entry.isdigit():
                try:
                    if os.getpgid(int(entry)) == pgid:
                        group.add(int(entry))
                except ProcessLookupError:
                    pass
    return sorted(group)


@pytest.mark.slow
@pytest.mark.server
@pytest.mark.model
def test_the_benchmark_on_a_few_frames(tmp_path):
    """`harvest bench trial` itself, once each way on 6 frames of the trial."""
    from harvest_tasks.heatmaps.models.cache import FetchError

    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    env.update(PREFECT_SERVER_ANALYTICS_ENABLED="false", DO_NOT_TRACK="1", TMPDIR=str(tmp_path))
    try:
        from harvest_tasks.session.demo import build_demo_session

        build_demo_session(tmp_path / "fetch", "Demo_SinglePerson")
    except FetchError as exc:
        skip_or_fail(f"cannot download the demo: {exc}")
    code = ("import json, sys; from bench.bench_trial import bench_trial; "
            "print(json.dumps(bench_trial(repeats=1, frames='0:6', with_bench_ps=False)))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    for way in ("bare", "server"):
        assert len(result[way]["runs_s"]) == 1 and result[way]["runs_s"][0] > 0
        assert set(result[way]["stage_s"][0]) == {"evidence", "persons", "cubes", "limbs", "ps", "selection"}
    assert [path.name for path in tmp_path.iterdir()] == ["fetch"]  # the scratch folder is removed

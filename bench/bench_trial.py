"""The balancing trial, both ways a user starts it (`harvest bench trial`, issue 30): `harvest run`
from start to exit, in a fresh process, bare (its own temporary Prefect server) and against a
Prefect server already running on loopback (`PREFECT_API_URL` set, as a user of the dashboard or
of `docker compose up` has it), alternating, with `harvest bench ps` in the same sitting. Prints
one JSON object.

The trial is Pose2Sim's balancing demo (`Demo_SinglePerson`, 4 cameras, 100 frames) with its
`persons = 1` line removed: everyone found, the subject and a bystander. The running server is the
one `PREFECT_API_URL` names when it is set; otherwise this benchmark starts `prefect server
start` on a free loopback port with a Prefect home of its own (a fresh SQLite database, the UI
on), waits for it to answer, and stops it, by its process id, when done. Each `harvest run` gets a
fresh store. Every figure is a wall time in seconds; `median_s` of each way against its goal
(33 s bare, 28 s against a running server), and the load average before and after, since on a
shared machine the spread of one code's runs is wider than most changes.

    python -m bench.bench_trial [--repeats 5] [--frames 0:100] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import flows  # noqa: F401 - Prefect's analytics off before Prefect loads
from bench.bench_scale import harvest_run

GOALS_S = {"bare": 33.0, "server": 28.0}
SERVER_START_TIMEOUT_S = 120.0
SERVER_STOP_TIMEOUT_S = 15.0


def trial_session(root: Path) -> Path:
    """The balancing trial under `root`: the single-person demo with its `persons = 1` removed."""
    from harvest_tasks.session.demo import build_demo_session

    session = Path(build_demo_session(root, "Demo_SinglePerson"))
    manifest = session / "session.toml"
    lines = manifest.read_text().splitlines(keepends=True)
    kept = [line for line in lines if line.split("=")[0].strip() != "persons"]
    if len(kept) == len(lines):
        raise RuntimeError(f"{manifest} has no `persons` line to remove: the demo changed")
    manifest.write_text("".join(kept))
    return session


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _answers(api_url: str) -> bool:
    try:
        with urllib.request.urlopen(f"{api_url}/health", timeout=1.0) as response:
            return response.status == 200
    except OSError:
        return False


@contextmanager
def running_prefect_server(home: Path) -> Iterator[str]:
    """The API URL of a running Prefect server: the one PREFECT_API_URL names, or `prefect server
    start` on loopback with its home (database, settings) in `home`, stopped on exit. Its own
    process group, so that its uvicorn and services go with it."""
    named = os.environ.get("PREFECT_API_URL")
    if named:
        if not _answers(named):
            raise RuntimeError(f"PREFECT_API_URL={named} does not answer its health check")
        yield named
        return
    port = _free_port()
    api_url = f"http://127.0.0.1:{port}/api"
    home.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PREFECT_HOME": str(home), "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "DO_NOT_TRACK": "1"}
    log = open(home / "server.log", "w")
    process = subprocess.Popen([sys.executable, "-m", "prefect", "server", "start", "--host", "127.0.0.1",
                                "--port", str(port)], env=env, stdout=log, stderr=subprocess.STDOUT,
                               start_new_session=True)
    try:
        deadline = time.monotonic() + SERVER_START_TIMEOUT_S
        while not _answers(api_url):
            if process.poll() is not None:
                raise RuntimeError(f"prefect server start exited with status {process.returncode}; "
                                   f"see {home / 'server.log'}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"prefect server start did not answer within {SERVER_START_TIMEOUT_S:.0f} s")
            time.sleep(0.2)
        yield api_url
    finally:
        _stop_group(process)
        log.close()


def _stop_group(process: subprocess.Popen) -> None:
    """SIGTERM to the server's process group, then SIGKILL to what is left of it."""
    try:
        os.killpg(process.pid, signal.SIGTERM)
    except ProcessLookupError:
        pass
    try:
        process.wait(timeout=SERVER_STOP_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
    try:
        os.killpg(process.pid, signal.SIGKILL)  # a child that outlived its parent
    except ProcessLookupError:
        pass


def summary(walls: list[float], goal_s: float) -> dict:
    median = statistics.median(walls)
    return {"runs_s": walls, "median_s": round(median, 2), "min_s": min(walls), "max_s": max(walls),
            "goal_s": goal_s, "pass": median <= goal_s}


def bench_ps_frames_per_s() -> float:
    """`harvest bench ps`'s frames/s, in a process of its own as a user runs it."""
    output = subprocess.run([sys.executable, "-m", "flows.cli", "bench", "ps", "--json"], check=True,
                            capture_output=True, text=True).stdout
    return float(json.loads(output.strip().splitlines()[-1])["frames_per_s"])


def bench_trial(repeats: int = 5, frames: str | None = None, workdir: str | None = None,
                with_bench_ps: bool = True) -> dict:
    if repeats < 1:
        raise ValueError(f"repeats must be at least 1, got {repeats}")
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(dir=workdir) as scratch:
        root = Path(scratch)
        session = trial_session(root / "session")
        options = ("--frames", frames) if frames else ()
        walls: dict[str, list[float]] = {"bare": [], "server": []}
        stages: dict[str, list[dict]] = {"bare": [], "server": []}
        with running_prefect_server(root / "prefect-home") as api_url:
            for repeat in range(repeats):
                # Alternating, so that a slow phase of the machine falls on both ways alike.
                for way in ("bare", "server"):
                    store = root / f"store-{way}-{repeat}"
                    run = harvest_run(session, store, options, api_url=api_url if way == "server" else None)
                    walls[way].append(run["wall_s"])
                    stages[way].append(run["stage_s"])
        result = {way: {**summary(walls[way], GOALS_S[way]), "stage_s": stages[way]} for way in walls}
    result["server"]["api_url"] = "PREFECT_API_URL" if os.environ.get("PREFECT_API_URL") else "started here"
    result.update(session="Demo_SinglePerson, persons unset", frames=frames or "all", repeats=repeats,
                  load_average_before=[round(x, 2) for x in load_before],
                  load_average_after=[round(x, 2) for x in os.getloadavg()], cpus=os.cpu_count())
    if with_bench_ps:
        result["bench_ps_frames_per_s"] = bench_ps_frames_per_s()
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--frames", help="a frame range (START:STOP) instead of the whole trial")
    parser.add_argument("--workdir", help="where the scratch folder goes (default: the system's temporary folder)")
    args = parser.parse_args(argv)
    print(json.dumps(bench_trial(args.repeats, args.frames, args.workdir), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

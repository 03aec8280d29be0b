"""The Prefect API a harvest reports to, and the life of the temporary server Prefect starts
when none is configured.

With no PREFECT_API_URL, Prefect starts a temporary API server (uvicorn, about 230 MB) as a child
process and stops it at interpreter exit. A SIGKILL or SIGTERM skips that exit, and the server
outlives the harvest, reparented to PID 1. Here every such server gets a watchdog: a tiny process
holding the read end of a pipe whose write end only this process holds. When this process ends, in
any way, the kernel closes the write end; the watchdog reads end-of-file and stops the server.
(A parent-death signal would need Prefect's Popen call, and fires when the starting *thread*
ends, not the process.)
"""

from __future__ import annotations

import importlib.util
import os
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

# Run by the watchdog: argv[1] is the server's pid, stdin the pipe from the harvest process.
# It ignores Ctrl-C (sent to the whole foreground group) so that it still stops the server.
_WATCHDOG = """
import os, select, signal, sys, time
signal.signal(signal.SIGINT, signal.SIG_IGN)
pid = int(sys.argv[1])
def alive():
    try:
        os.kill(pid, 0)
    except OSError:
        return False
    return True
while alive():
    if select.select([0], [], [], 1.0)[0]:
        try:
            os.kill(pid, signal.SIGTERM)
            for _ in range(50):
                time.sleep(0.1)
                os.kill(pid, 0)
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
        break
"""

# server pid -> (write end of its watchdog's pipe, the watchdog)
_WATCHDOGS: dict[int, tuple[int, subprocess.Popen]] = {}


def watch_server(pid: int) -> subprocess.Popen:
    """Start the watchdog that stops process `pid` once this process is gone."""
    read_end, write_end = os.pipe()
    try:
        watchdog = subprocess.Popen([sys.executable, "-I", "-S", "-c", _WATCHDOG, str(pid)], stdin=read_end,
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    except BaseException:
        os.close(write_end)
        raise
    finally:
        os.close(read_end)
    _WATCHDOGS[pid] = (write_end, watchdog)
    return watchdog


def tie_temporary_servers_to_this_process() -> None:
    """Give every temporary server Prefect starts in this process from now on a watchdog. The
    hook is Prefect's one place that starts the server process (SubprocessASGIServer, used for
    the flow's client, events, logs and the test harness alike); idempotent."""
    from prefect.server.api.server import SubprocessASGIServer

    start_process = SubprocessASGIServer._run_uvicorn_command
    if getattr(start_process, "tied_to_harvest", False):
        return

    def start_tied_process(self):
        process = start_process(self)
        watch_server(process.pid)
        return process

    start_tied_process.tied_to_harvest = True
    SubprocessASGIServer._run_uvicorn_command = start_tied_process


def configured_api_url() -> str | None:
    from prefect.settings import PREFECT_API_URL

    return PREFECT_API_URL.value() or None


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class TemporaryServer:
    """A Prefect API server for one command, started as Prefect starts its own temporary server
    (the same uvicorn command and environment) but at once and without waiting: its start-up (4 to
    6 s, mostly the server importing itself) overlaps with this process's own imports and checks.
    Tied to this process by a watchdog; `stop` sends the last run logs and events first."""

    # Uvicorn's exit status when the port was taken between our probe and its bind.
    PORT_IN_USE = 3

    def __init__(self) -> None:
        self.port = _free_port()
        self.process = self._launch()

    @property
    def api_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/api"

    def _launch(self) -> subprocess.Popen:
        # The package's parent folder without importing it (importing Prefect costs a second).
        app_dir = Path(importlib.util.find_spec("prefect").origin).parent.parent
        command = [sys.executable, "-m", "uvicorn", "--app-dir", str(app_dir), "--factory",
                   "prefect.server.api.server:create_app", "--host", "127.0.0.1", "--port", str(self.port),
                   "--log-level", "error", "--lifespan", "on"]
        env = {**os.environ, "PREFECT_UI_ENABLED": "0", "PREFECT__SERVER_EPHEMERAL": "1", "PREFECT__SERVER_FINAL": "1"}
        process = subprocess.Popen(command, env=env)
        watch_server(process.pid)
        return process

    def wait_ready(self, timeout_s: float = 120.0) -> str:
        """Block until the server answers its health check; its API URL."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            status = self.process.poll()
            if status == self.PORT_IN_USE:
                self.port = _free_port()
                self.process = self._launch()
            elif status is not None:
                raise RuntimeError(f"the temporary Prefect server exited with status {status} before answering")
            try:
                with urllib.request.urlopen(f"{self.api_url}/health", timeout=1.0) as response:
                    if response.status == 200:
                        return self.api_url
            except OSError:  # refused, reset or timed out while it starts
                pass
            time.sleep(0.05)
        raise RuntimeError(f"the temporary Prefect server on port {self.port} did not answer within {timeout_s:.0f} s")

    def stop(self) -> None:
        if self.process.poll() is None:
            if "prefect.logging.handlers" in sys.modules:  # runs were reported: send what is queued
                from prefect.events.worker import EventsWorker
                from prefect.logging.handlers import APILogWorker

                APILogWorker.drain_all(timeout=5)
                EventsWorker.drain_all(timeout=5)
            self.process.terminate()
            try:
                self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        watch = _WATCHDOGS.pop(self.process.pid, None)
        if watch is not None:
            write_end, watchdog = watch
            os.close(write_end)  # the watchdog reads end-of-file and exits
            watchdog.wait(timeout=5)


def _api_configured() -> bool:
    """Whether a Prefect API is configured, as far as can be told without importing Prefect."""
    if os.environ.get("PREFECT_API_URL"):
        return True
    return "prefect.settings" in sys.modules and configured_api_url() is not None


@contextmanager
def early_server() -> Iterator[TemporaryServer | None]:
    """A TemporaryServer started now when the environment names no Prefect API (a profile that
    names one is seen later, by prefect_api, which then stops this one unused); stopped on exit."""
    server = None if _api_configured() else TemporaryServer()
    try:
        yield server
    finally:
        if server is not None:
            server.stop()


@contextmanager
def prefect_api(server: TemporaryServer | None = None, prepare: Callable[[], object] | None = None) -> Iterator[str]:
    """The API URL this block's flow runs report to: PREFECT_API_URL when set; otherwise
    `server` (or a TemporaryServer started now), once it answers. Its URL is made the setting of
    this block and the environment of the processes started in it, so that tasks in local Dask
    workers report to the same server instead of each starting its own. A server started here is
    stopped at the end of the block. `prepare`, when given, is called with the URL set, before
    waiting for the server: work that needs the setting but not yet an answer (imports)."""
    url = configured_api_url()
    if url is not None:
        if server is not None:
            server.stop()
        if prepare is not None:
            prepare()
        yield url
        return
    from prefect.settings import PREFECT_API_URL, PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS, temporary_settings

    own = server is None
    server = server or TemporaryServer()
    previous = os.environ.get("PREFECT_API_URL")
    try:
        os.environ["PREFECT_API_URL"] = server.api_url
        with temporary_settings(updates={PREFECT_API_URL: server.api_url}):
            if prepare is not None:
                prepare()
            api_url = server.wait_ready(PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS.value())
        # The port may have changed (taken between our probe and the server's bind: wait_ready
        # starts it again on another).
        os.environ["PREFECT_API_URL"] = api_url
        with temporary_settings(updates={PREFECT_API_URL: api_url}):
            yield api_url
    finally:
        if previous is None:
            os.environ.pop("PREFECT_API_URL", None)
        else:
            os.environ["PREFECT_API_URL"] = previous
        if own:
            server.stop()

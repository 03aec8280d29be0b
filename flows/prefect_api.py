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

import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager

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


@contextmanager
def prefect_api() -> Iterator[str]:
    """The API URL this block's flow runs report to: PREFECT_API_URL when set; otherwise a
    temporary server started now, tied to this process (Prefect stops it at exit, after its log
    worker has sent the last run logs; the watchdog if the process is killed). Its URL is made the
    setting of this block and the environment of the processes started in it, so that tasks in
    local Dask workers report to the same server instead of each starting its own."""
    url = configured_api_url()
    if url is not None:
        yield url
        return
    from prefect.server.api.server import SubprocessASGIServer
    from prefect.settings import PREFECT_API_URL, temporary_settings

    tie_temporary_servers_to_this_process()
    server = SubprocessASGIServer()
    server.start()
    previous = os.environ.get("PREFECT_API_URL")
    os.environ["PREFECT_API_URL"] = server.api_url
    try:
        with temporary_settings(updates={PREFECT_API_URL: server.api_url}):
            yield server.api_url
    finally:
        if previous is None:
            os.environ.pop("PREFECT_API_URL", None)
        else:
            os.environ["PREFECT_API_URL"] = previous

"""Preloaded by each worker of the local Dask cluster a `harvest run` starts (flows/runners.py).

Once its worker closes, the worker process exits without the interpreter's teardown, as the
`harvest` command itself does (flows/cli.py): with torch and Prefect loaded the teardown took 3-4 s
on the 2-core VM, past the 4 s the nanny waits before it kills the process, and every Dask run
ended waiting for that."""

from __future__ import annotations

import atexit
import os
import sys


def _exit_now() -> None:
    """What Prefect still queues for the API sent first, then the exit."""
    if "prefect.logging.handlers" in sys.modules:
        from prefect.events.worker import EventsWorker
        from prefect.logging.handlers import APILogWorker

        APILogWorker.drain_all(timeout=5)
        EventsWorker.drain_all(timeout=5)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def dask_teardown(worker) -> None:
    """Called by Dask as the worker starts to close: the exit handler is registered last, so it runs
    first at the process's exit, once the worker has let go of everything."""
    atexit.register(_exit_now)

"""Preloaded by each worker of the local Dask cluster a `harvest run` starts (flows/runners.py).

As it starts, the worker reads Prefect's settings again from its environment: it is a fork of a
forkserver that imported Prefect before the run's API URL was known (flows/dask_forkserver.py).

Once its worker closes, the worker process exits without the interpreter's teardown, as the
`harvest` command itself does (flows/cli.py): with torch and Prefect loaded the teardown took 3-4 s
on the 2-core VM, past the 4 s the nanny waits before it kills the process, and every Dask run
ended waiting for that."""

from __future__ import annotations

import asyncio
import atexit
import os
import sys

from prefect.context import refresh_global_settings_context

refresh_global_settings_context()


def _send_prefect_queues() -> None:
    """What Prefect still queues for the API (logs, events), sent."""
    if "prefect.logging.handlers" in sys.modules:
        from prefect.events.worker import EventsWorker
        from prefect.logging.handlers import APILogWorker

        APILogWorker.drain_all(timeout=5)
        EventsWorker.drain_all(timeout=5)


def _exit_now() -> None:
    _send_prefect_queues()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


async def dask_teardown(worker) -> None:
    """Awaited by Dask, in the worker's event loop, as the worker starts to close. A worker forked
    from the forkserver (flows/runners.py) ends with os._exit once closed, running no exit handler:
    Prefect's queues are sent now, its tasks being done, from a thread (in the loop, Prefect's drain
    would hand back a coroutine instead of waiting). A spawned one (a user's multiprocessing-method)
    runs the interpreter's exit: the exit handler is registered last, so it runs first, once the
    worker has let go of everything."""
    await asyncio.to_thread(_send_prefect_queues)
    atexit.register(_exit_now)

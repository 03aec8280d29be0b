"""Where a flow's tasks run: threads in this process (default), a local Dask cluster, or an
existing Dask cluster given its scheduler address."""

from __future__ import annotations

import os
import socket
from urllib.parse import urlsplit

from prefect.task_runners import TaskRunner, ThreadPoolTaskRunner

from storage_schemas.errors import HarvestError

DASK_SCHEDULER_PORT = 8786


def task_runner(kind: str = "threads", workers: int = 1, address: str | None = None):
    """threads: `workers` threads here. dask: a local cluster of `workers` single-threaded
    processes, or the cluster at `address` (tcp://host:8786) when given, which is checked first
    (check_dask_address)."""
    if kind == "threads":
        return ThreadPoolTaskRunner(max_workers=workers)
    if kind == "dask":
        from prefect_dask import DaskTaskRunner

        if address:
            check_dask_address(address)
            return DaskTaskRunner(address=address)
        start_worker_forkserver()
        return DaskTaskRunner(cluster_class=local_dask_cluster, cluster_kwargs=local_cluster_kwargs(workers))
    raise ValueError(f"unknown task runner {kind!r} (threads, dask)")


def local_cluster_kwargs(workers: int) -> dict:
    """A local cluster of `workers` single-threaded worker processes, no dashboard, each exiting at
    once when closed (flows/dask_workers.py)."""
    return {"n_workers": workers, "threads_per_worker": 1, "processes": True, "dashboard_address": None,
            "preload": ["flows.dask_workers"]}


# Dask's nannies start each worker with MALLOC_TRIM_THRESHOLD_=65536 (distributed.nanny.pre-spawn-environ),
# so that a long-lived worker holding data hands freed memory back. Any value set there also turns off
# glibc's sliding mmap threshold: every buffer over 128 KiB a task frees goes back to the kernel and the
# next one is faulted in afresh. A PS solve allocates such buffers all the time: one chunk at one thread
# took twice as long with it, in 30x the page faults (docs/measurements.md, The Dask runner).
DASK_WORKER_ENV_UNSET = ("MALLOC_TRIM_THRESHOLD_",)


# What the forkserver the local cluster's workers are forked from imports before its first fork.
WORKER_FORKSERVER_PRELOAD = ["flows.dask_forkserver"]


def start_worker_forkserver() -> None:
    """Start now the forkserver that the local cluster's workers will be forked from, so that it
    imports their modules (flows/dask_forkserver.py) in a process of its own while this command
    starts; a no-op once it runs. It exits with this process, however that ends."""
    import multiprocessing
    from multiprocessing import forkserver

    multiprocessing.get_context("forkserver").set_forkserver_preload(WORKER_FORKSERVER_PRELOAD)
    forkserver.ensure_running()


def local_dask_cluster(**cluster_kwargs):
    """A distributed.LocalCluster whose workers allocate memory as a `harvest run` process does,
    without the variables of DASK_WORKER_ENV_UNSET (a worker here lives for one run and keeps
    nothing between its tasks, which write their outputs to the store), and start as forks of the
    forkserver of start_worker_forkserver."""
    import dask
    import distributed.utils
    from distributed import LocalCluster

    start_worker_forkserver()
    # Dask's own forkserver preload would import every package it knows of in this process first;
    # ours runs already, so the list would change nothing.
    distributed.utils._forkserver_preload_set = True
    # The nannies read the settings as they are made, which LocalCluster does before it returns.
    settings = {f"distributed.nanny.pre-spawn-environ.{name}": None for name in DASK_WORKER_ENV_UNSET}
    settings["distributed.worker.multiprocessing-method"] = "forkserver"
    with dask.config.set(settings):
        return LocalCluster(**cluster_kwargs, env=prefect_environment())


def prefect_environment() -> dict[str, str]:
    """This process's Prefect settings from its environment (the API URL of its run above all), for
    the workers: forks of a forkserver started before the run's temporary server had its address,
    they would otherwise have none, and a worker with no API URL reports to no run (importing the
    flow then also hooks Prefect's own temporary server, seconds of imports)."""
    return {name: value for name, value in os.environ.items() if name.startswith("PREFECT_")}


def tasks_at_once(runner: TaskRunner | None) -> int | None:
    """How many tasks `runner` runs at once in this process: a thread pool's size; None where
    tasks run in other processes (Dask), which decide their own threads."""
    if isinstance(runner, ThreadPoolTaskRunner):
        return runner._max_workers
    return None


def check_dask_address(address: str, api_url: str | None = None, timeout_s: float = 5.0) -> None:
    """Refuse, in one line, an existing Dask cluster that this run cannot use: one whose workers
    would have no Prefect API to report to (with no PREFECT_API_URL every worker process would
    start a temporary server of its own, which outlives it), or a scheduler that does not answer."""
    if api_url is None:
        from flows.prefect_api import configured_api_url

        api_url = configured_api_url()
    if api_url is None:
        raise HarvestError(f"--dask-address {address}: the Dask workers need a Prefect server to report to; start one "
                           "(prefect server start) and set PREFECT_API_URL to its API, here and on the workers")
    parts = urlsplit(address if "://" in address else f"tcp://{address}")
    try:
        host, port = parts.hostname, parts.port or DASK_SCHEDULER_PORT
    except ValueError as err:  # a port that is not a number
        raise HarvestError(f"--dask-address {address}: {err}") from None
    if not host:
        raise HarvestError(f"--dask-address {address}: no host (expected tcp://HOST:PORT)")
    try:
        socket.create_connection((host, port), timeout=timeout_s).close()
    except OSError as err:
        raise HarvestError(f"--dask-address {address}: no Dask scheduler answers at {host}:{port} ({err})") from None

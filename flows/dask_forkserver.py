"""Imported, once, by the forkserver that the workers of a `harvest run`'s local Dask cluster are
forked from (flows/runners.py): each worker starts as a fork of a process that already holds
distributed, torch, zarr, Prefect's engine and the stages, instead of importing them itself.
Spawned, each worker spent 5-7 s of a core on those imports, and with two workers on the 2-core VM
the first mapped stage waited about 9 s for them (docs/measurements.md, The Dask runner).

The forkserver starts with the command, before its temporary Prefect server answers, and imports
this beside the command's own start, so the settings Prefect read as it was imported here lack the
run's API URL: each worker reads them again from its own environment as it starts
(flows/dask_workers.py), and its nanny gives it the run's Prefect environment
(flows/runners.prefect_environment). The flow's module is not imported here for the same reason:
importing it with no API URL set hooks Prefect's temporary server.

A process that imports this is that forkserver: it leaves without the interpreter's teardown once
the command is gone, as the command does (flows/cli.py). Freeing torch and the rest took it 1.7 s,
and it holds the command's output streams open until it exits, so anyone reading them (a pipe, a
benchmark) waited that long past the command's end. Its forks never run its exit handlers: they
end with os._exit.
"""

import atexit
import os

from harvest_tasks.threads import thread_env

# A worker is one task thread at one torch thread (the cluster's threads_per_worker): the forkserver's
# environment is what its forks start with, so it is set before torch is imported.
os.environ.update(thread_env(1))

import distributed  # noqa: E402,F401
import torch  # noqa: E402,F401
import zarr  # noqa: E402,F401
import prefect.futures  # noqa: E402,F401
import prefect.task_engine  # noqa: E402,F401
import prefect_dask  # noqa: E402,F401

from harvest_tasks.stages import stage_functions  # noqa: E402

stage_functions()

atexit.register(os._exit, 0)

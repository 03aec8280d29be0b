"""Where a run's progress goes in the process that started it (the CLI's printer).

The listener is a context variable, not a module-wide list: it is set for the duration of one
call (`with reporting_to(printer): flow(...)`), follows the flow into the task threads Prefect
starts from it (they copy the caller's context), and is absent in other processes (Dask workers,
Prefect workers), which report through the progress artifact instead."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar

from harvest_tasks.stages import Progress

_LISTENER: ContextVar[Progress | None] = ContextVar("harvest_progress_listener", default=None)


@contextmanager
def reporting_to(listener: Progress) -> Iterator[None]:
    """Send report() calls made in this context (and the task threads started from it) to
    `listener(stage, done, total)`."""
    token = _LISTENER.set(listener)
    try:
        yield
    finally:
        _LISTENER.reset(token)


def report(stage: str, done: int, total: int) -> None:
    """A stages.Progress: forwards to the listener of this context, if any."""
    listener = _LISTENER.get()
    if listener is not None:
        listener(stage, done, total)


def report_within_chunk(stage: str, done: int, total: int) -> None:
    """Progress inside one task ("heatmaps frames 0-15", "limbs (refine 1)"); the flow itself
    reports chunk counts, which a task running a single chunk cannot know."""
    if " " in stage:
        report(stage, done, total)

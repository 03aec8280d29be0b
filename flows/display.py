"""What a command shows of its long work: a progress bar per stage on a terminal, a few lines per
stage in a log file or pipe, and Prefect's run logs in the terminal only when asked for.

Both displays are stages.Progress listeners, called as `progress(stage, done, total)` from the
flow and from its task threads at once, and context managers: the block they cover is the work,
and leaving it closes whatever is still open (an interrupted stage keeps its last state)."""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import timedelta
from typing import TextIO

from rich.console import Console, RenderableType
from rich.progress import BarColumn, MofNCompleteColumn, Progress, ProgressColumn, Task, TaskID, TextColumn
from rich.text import Text

# A log file gets a stage's line at most this often (and its last line).
LOG_INTERVAL_S = 5.0

# Prefect's loggers of flow and task runs: their INFO lines are the per-state chatter.
RUN_LOGGERS = ("prefect.flow_runs", "prefect.task_runs")


def stage_of(label: str) -> str:
    """The stage a progress label belongs to: its first word ("limbs (refine 1)" -> "limbs")."""
    return label.split(" ", 1)[0]


def _clock(seconds: float) -> str:
    return str(timedelta(seconds=round(seconds)))


def _duration(seconds: float) -> str:
    return f"{seconds:.1f} s" if seconds < 60 else _clock(seconds)


def _rate(per_second: float | None) -> str:
    if per_second is None:
        return "?/s"
    if per_second < 1:
        return f"{per_second:.2f}/s"
    return f"{per_second:.1f}/s" if per_second < 100 else f"{per_second:.0f}/s"


class _RateColumn(ProgressColumn):
    """Steps a second: over the last seconds while the bar runs, over its whole time once done."""

    def render(self, task: Task) -> Text:
        if task.total is not None and task.total <= 1:  # one step: its time says it all
            return Text("")
        if not task.finished:
            return Text(_rate(task.speed), style="progress.data.speed")
        counted = task.completed - task.fields["counted_from"]
        if counted <= 0 or not task.finished_time:  # its first call was its last: no rate to tell
            return Text("")
        return Text(_rate(counted / task.finished_time), style="progress.data.speed")


class _TimeColumn(ProgressColumn):
    """The time left while the bar runs, the time it took once done."""

    def render(self, task: Task) -> Text:
        if task.finished:
            if task.completed <= task.fields["counted_from"]:
                return Text("done", style="progress.elapsed")
            return Text(f"in {_duration(task.finished_time or 0.0)}", style="progress.elapsed")
        left = task.time_remaining
        return Text(f"eta {'-:--:--' if left is None else _clock(left)}", style="progress.remaining")


class _OpenBars(Progress):
    """The live area draws the bars still running only: one that reached its total is printed
    above it once (TerminalBars._close), and must not also show there before it is removed."""

    def get_renderables(self) -> Iterator[RenderableType]:
        yield self.make_tasks_table([task for task in self.tasks if not task.finished])


def _is_terminal(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


class TerminalBars:
    """One rich progress bar per progress label, with its count, rate and time left.

    The bars are drawn together in one live area under the text, so that several (chunk tasks side
    by side) do not overwrite each other. A bar that reaches its total is printed once as a
    finished line above that area and leaves it; the area itself only exists while a bar is open,
    so what is printed between stages (warnings, the summary) is plain text. While it exists,
    writes to sys.stderr are moved above it by rich, and those to sys.stdout when it is a terminal
    too (stdout sent to a file keeps what is printed to it)."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.console = Console(file=self.stream)
        columns = (TextColumn("{task.description}", markup=False), BarColumn(bar_width=30), MofNCompleteColumn(),
                   _RateColumn(), _TimeColumn())
        self._progress = _OpenBars(*columns, console=self.console, transient=True, refresh_per_second=4,
                                   redirect_stdout=_is_terminal(sys.stdout))
        self._bars: dict[str, TaskID] = {}
        self._lock = threading.Lock()  # the calls come from the flow and its task threads

    def __call__(self, stage: str, done: int, total: int) -> None:
        with self._lock:
            bar = self._bars.get(stage)
            if bar is None:
                if not self._bars:
                    self._progress.start()
                # The count it starts from is not its own work (a resumed stage): left out of the rate.
                bar = self._bars[stage] = self._progress.add_task(stage, total=total, completed=done,
                                                                  counted_from=done)
            self._progress.update(bar, total=total, completed=done)
            if done >= total:
                self._close(stage)

    def _close(self, stage: str) -> None:
        """Print the bar's line where it stays, and take it out of the live area."""
        bar = self._bars.pop(stage)
        task = next(task for task in self._progress.tasks if task.id == bar)
        self.console.print(self._progress.make_tasks_table([task]))
        self._progress.remove_task(bar)
        if self._bars:
            self._progress.refresh()  # the live area still showed the bar as of its last refresh
        else:
            self._progress.stop()

    def __enter__(self) -> TerminalBars:
        return self

    def __exit__(self, *exc_info) -> None:
        """Leave the bars still open (the work failed or was interrupted) at their last state."""
        with self._lock:
            for stage in list(self._bars):
                self._close(stage)


class ProgressLines:
    """Progress as plain lines, for a log file or a pipe: a stage's first line, then at most one
    every `interval_s` seconds, and its last one (a frame-by-frame stage gets a few lines, not one
    per frame). A label's line carries its count, rate and time left, or the time it took."""

    def __init__(self, stream: TextIO | None = None, interval_s: float = LOG_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.interval_s = interval_s
        self.clock = clock
        self._first: dict[str, tuple[float, int]] = {}  # label -> (time, count) of its first call
        self._written: dict[str, float] = {}  # stage -> when its last line was written
        self._held: dict[str, str] = {}  # stage -> its latest line not written yet
        self._lock = threading.Lock()

    def __call__(self, stage: str, done: int, total: int) -> None:
        now = self.clock()
        with self._lock:
            line = self._line(stage, done, total, now)
            key = stage_of(stage)
            stage_done = done >= total and stage == key
            if stage_done or key not in self._written or now - self._written[key] >= self.interval_s:
                self._write(line)
                self._written[key] = now
                self._held.pop(key, None)
            else:
                self._held[key] = line
            if done >= total:  # the label may run again (a resumed stage, the next round)
                self._first.pop(stage, None)

    def _line(self, stage: str, done: int, total: int, now: float) -> str:
        since, done_then = self._first.setdefault(stage, (now, done))
        seconds = now - since
        rate = (done - done_then) / seconds if seconds > 0 and done > done_then else None
        if done >= total:
            took = f" in {_duration(seconds)}" if seconds > 0 else ""
            return f"{stage}: {done}/{total}{took}" + (f" ({_rate(rate)})" if took and total > 1 else "")
        left = f"eta {_clock((total - done) / rate)}" if rate else "eta ?"
        return f"{stage}: {done}/{total} ({100 * done / total:.0f}%, {_rate(rate)}, {left})"

    def _write(self, line: str) -> None:
        self.stream.write(line + "\n")
        self.stream.flush()

    def __enter__(self) -> ProgressLines:
        return self

    def __exit__(self, *exc_info) -> None:
        """Write each stage's latest line that the interval held back."""
        with self._lock:
            for line in self._held.values():
                self._write(line)
            self._held.clear()


def stage_progress(stream: TextIO | None = None) -> TerminalBars | ProgressLines:
    """The display for `stream` (default stderr): bars on a terminal that can redraw, lines on
    anything else (a file, a pipe, a dumb terminal)."""
    stream = stream if stream is not None else sys.stderr
    console = Console(file=stream)
    if console.is_terminal and not console.is_dumb_terminal:
        return TerminalBars(stream)
    return ProgressLines(stream)


class RunChatter(logging.Filter):
    """Drops the INFO (and lower) records of Prefect's flow and task run loggers: "Finished in state
    Completed()" for every task, the flow's own stage lines. Warnings and errors pass."""

    def filter(self, record: logging.LogRecord) -> bool:
        chatter = record.levelno < logging.WARNING and record.name.startswith(RUN_LOGGERS)
        return not chatter


class _CurrentStderr:
    """A stream that is whatever sys.stderr is at each write: Prefect's console handler keeps the
    stderr it was configured with, which would write through the bars' live area, while the
    bars move what goes to the current sys.stderr above it."""

    def write(self, text: str) -> int:
        return sys.stderr.write(text)

    def flush(self) -> None:
        sys.stderr.flush()

    def __getattr__(self, name: str):
        if name == "rich_proxied_file":
            # rich unwraps a stream that has it to the file under the bars' proxy: the very write
            # through the live area this class is for.
            raise AttributeError(name)
        return getattr(sys.stderr, name)  # isatty, fileno, encoding: rich asks for them


@contextmanager
def prefect_console(verbose: bool = False) -> Iterator[None]:
    """Prefect's console output during a command's flow runs. Without `verbose` the per-state
    chatter of flow and task runs stays out of the terminal; it still reaches the Prefect UI, whose
    API handler sits on the run loggers and is not filtered. Either way the console handler writes
    to the current sys.stderr, so that its lines land above the progress bars. Undone on exit."""
    from prefect import flow  # noqa: F401  (Prefect configures its logging as its main module loads)
    from prefect.logging.handlers import PrefectConsoleHandler

    handlers = [h for h in logging.getLogger().handlers if isinstance(h, PrefectConsoleHandler)]
    quiet = RunChatter()
    redirected = []
    for handler in handlers:
        if not verbose:
            handler.addFilter(quiet)
        if handler.stream in (sys.stderr, sys.__stderr__):  # not a stream the user configured
            redirected.append((handler, handler.console.file))
            handler.console.file = _CurrentStderr()
    try:
        yield
    finally:
        for handler in handlers:
            handler.removeFilter(quiet)
        for handler, stream in redirected:
            handler.console.file = stream

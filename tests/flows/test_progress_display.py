"""What a command shows while it works: a bar per stage on a terminal, a few lines in a log, and
Prefect's per-state log lines only with --verbose."""

import io
import logging
import re
import sys
import threading

import pytest

from flows.cli_parser import build_parser
from flows.display import ProgressLines, TerminalBars, prefect_console, stage_progress

CONTROL = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]|\r|\n|[^\x1b\r\n]+")


class TerminalStream(io.StringIO):
    """A StringIO that says it is a terminal."""

    def isatty(self) -> bool:
        return True


@pytest.fixture
def terminal(monkeypatch):
    """A terminal stream, whatever the environment running the tests says about terminals."""
    monkeypatch.setenv("TERM", "xterm")
    for name in ("TTY_COMPATIBLE", "FORCE_COLOR", "TTY_INTERACTIVE"):
        monkeypatch.delenv(name, raising=False)
    return TerminalStream()


def screen(written: str) -> list[str]:
    """The non-empty lines a terminal shows once `written` is written to it: as much of a terminal
    as rich's live display uses (carriage return, line feed, erase line, cursor up); colours and
    the cursor's visibility are dropped."""
    lines, row, col = [""], 0, 0
    for token in CONTROL.findall(written):
        if token == "\r":
            col = 0
        elif token == "\n":
            row, col = row + 1, 0
            lines += [""] * (row + 1 - len(lines))
        elif token == "\x1b[2K":
            lines[row] = ""
        elif token.startswith("\x1b[") and token.endswith("A"):
            row = max(0, row - int(token[2:-1] or 1))
        elif not token.startswith("\x1b"):
            line = lines[row].ljust(col)
            lines[row] = line[:col] + token + line[col + len(token):]
            col += len(token)
    return [line.rstrip() for line in lines if line.strip()]


def test_a_terminal_gets_a_bar_with_count_rate_and_eta(terminal):
    display = stage_progress(terminal)
    assert isinstance(display, TerminalBars)
    with display:
        display("ps", 0, 16)
        for done in range(1, 6):
            display("ps", done, 16)
    # Left open, the bar stays at its last state: the bar, the count, a rate and the time left.
    (line,) = screen(terminal.getvalue())
    assert line.startswith("ps ━") and " 5/16 " in line
    assert re.search(r" [\d.]+/s ", line), line
    assert re.search(r"eta \d+:\d\d:\d\d$", line), line


def test_a_finished_bar_stays_as_one_closed_line(terminal):
    with stage_progress(terminal) as display:
        for done in range(17):
            display("limbs (refine 1)", done, 16)
        display("limbs", 1, 1)
    written = terminal.getvalue()
    assert written.rstrip("\r").endswith("\x1b[?25h")  # the cursor is shown again
    refine, stage = screen(written)
    assert refine.startswith("limbs (refine 1) ━") and " 16/16 " in refine
    assert re.search(r" in [\d.]+ s$", refine), refine
    assert stage.startswith("limbs ━") and stage.endswith(" 1/1  done")


def test_bars_updated_from_several_threads_each_close_once(terminal):
    def chunk(label: str) -> None:
        for done in range(1, 51):
            display(label, done, 50)

    labels = [f"heatmaps frames {16 * k}-{16 * k + 15}" for k in range(3)]
    with stage_progress(terminal) as display:
        workers = [threading.Thread(target=chunk, args=(label,)) for label in labels]
        for worker in workers:
            worker.start()
        for worker in workers:
            worker.join()
    lines = screen(terminal.getvalue())
    assert sorted(line.split(" ━")[0].strip() for line in lines) == labels
    assert all(" 50/50 " in line for line in lines), lines


def test_a_terminal_that_cannot_redraw_gets_lines(terminal, monkeypatch):
    monkeypatch.setenv("TERM", "dumb")
    assert isinstance(stage_progress(terminal), ProgressLines)


def test_a_log_gets_a_few_lines_for_a_long_stage():
    stream = io.StringIO()
    display = stage_progress(stream)
    assert isinstance(display, ProgressLines)
    with display:
        for done in range(1001):
            display("ps", done, 1000)
    lines = stream.getvalue().splitlines()
    assert len(lines) <= 3, lines
    assert lines[0].startswith("ps: 0/1000")
    assert lines[-1].startswith("ps: 1000/1000")


def test_a_log_line_every_interval_and_the_last_state_of_each_stage():
    now = [0.0]
    stream = io.StringIO()
    with ProgressLines(stream, interval_s=5.0, clock=lambda: now[0]) as display:
        for step in range(100):  # a step a second: a line every 5 s
            now[0] = float(step)
            display("persons (association)", step + 1, 200)
        display("train3d epoch 1/2", 10, 10)  # another stage: a line of its own at once
        display("train3d epoch 2/2", 10, 10)  # held back by the interval, written at the end
    lines = stream.getvalue().splitlines()
    association = [line for line in lines if line.startswith("persons (association)")]
    assert len(association) == 21, association  # at 0, 5, ..., 95 s, and its last state at the end
    assert association[-1].startswith("persons (association): 100/200 (50%, 1.0/s, eta 0:01:40)")
    assert "train3d epoch 1/2: 10/10" in lines
    assert lines[-1] == "train3d epoch 2/2: 10/10"


def only_console_handler(monkeypatch, stream):
    """A Prefect console handler on `stream`, the root logger's only handler for the test."""
    from prefect.logging.handlers import PrefectConsoleHandler

    handler = PrefectConsoleHandler(stream=stream)
    monkeypatch.setattr(logging.getLogger(), "handlers", [handler])
    return handler


def log_a_task_state_and_a_warning() -> None:
    logger = logging.getLogger("prefect.task_runs")
    logger.info("Finished in state Completed()", extra={"send_to_api": False})
    logger.warning("a chunk was retried", extra={"send_to_api": False})


@pytest.mark.parametrize("verbose", [False, True])
def test_task_state_lines_reach_the_terminal_only_with_verbose(monkeypatch, verbose):
    stream = io.StringIO()
    only_console_handler(monkeypatch, stream)
    with prefect_console(verbose):
        log_a_task_state_and_a_warning()
    printed = stream.getvalue()
    assert ("Finished in state Completed()" in printed) is verbose
    assert "a chunk was retried" in printed  # warnings either way


def test_the_quiet_filter_is_undone_with_its_block(monkeypatch):
    handler = only_console_handler(monkeypatch, io.StringIO())
    with prefect_console(verbose=False):
        assert handler.filters
    assert not handler.filters


def test_prefect_lines_print_above_the_bars(monkeypatch, terminal):
    # Prefect's handler on stderr, as configured: while the bars are up, its lines go above them.
    handler = only_console_handler(monkeypatch, sys.stderr)
    with prefect_console(verbose=True), stage_progress(terminal) as display:
        display("ps", 3, 16)
        log_a_task_state_and_a_warning()
        display("ps", 16, 16)
    assert handler.console.file is sys.stderr  # undone with the block
    lines = screen(terminal.getvalue())
    assert len(lines) == 3, lines
    assert lines[0].endswith("Finished in state Completed()") and lines[1].endswith("a chunk was retried")
    assert lines[2].startswith("ps ━") and " 16/16 " in lines[2]


@pytest.mark.parametrize("command", [["run", "s"], ["demo"], ["personalize", "s"]])
def test_the_commands_that_run_flows_take_verbose(command):
    parser = build_parser()
    assert parser.parse_args(command).verbose is False
    assert parser.parse_args([*command, "--verbose"]).verbose is True

"""The `harvest` command: its arguments parsed (flows/cli_parser.py), the command's handler run
(flows/commands/), a user's error reported in one line with exit 2, and a fast exit."""

from __future__ import annotations

import argparse
import logging
import sys

from flows.cli_parser import build_parser
from storage_schemas.errors import user_error


class _WarningsToStderr(logging.Handler):
    """Library warnings (a short video, a calibration size mismatch) as `harvest: warning:` lines."""

    def emit(self, record: logging.LogRecord) -> None:
        print(f"harvest: warning: {record.getMessage()}", file=sys.stderr)


def _show_warnings() -> None:
    logger = logging.getLogger("harvest_tasks")
    if not any(isinstance(h, _WarningsToStderr) for h in logger.handlers):
        handler = _WarningsToStderr(level=logging.WARNING)
        logger.addHandler(handler)


def _written_by(args: argparse.Namespace) -> str | None:
    """Where the command writes (its --out, else its store), for an OSError that names no file."""
    for option in ("out", "store", "workdir"):
        if getattr(args, option, None) is not None:
            return str(getattr(args, option))
    return None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _show_warnings()
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("harvest: interrupted; finished chunks are kept and the next run resumes after them", file=sys.stderr)
        return 130
    except Exception as err:
        # Only the project's errors and the environment's (read-only or full disk, unreachable
        # endpoint) are the user's to fix; anything else is a bug and keeps its traceback.
        reported = user_error(err, written=_written_by(args))
        if reported is None:
            raise
        message = str(reported).splitlines()[0] if str(reported) else type(reported).__name__
        print(f"harvest: error: {message}", file=sys.stderr)
        return 2


def entry() -> None:
    """The `harvest` command: main(), then an exit that skips the interpreter's teardown.

    Once the command is done, freeing every module and object of torch, Prefect and the rest one
    by one took 1.7-2 s of a run's wall time (`python -c "import torch"` alone spends a second
    exiting). What an exit must do is done here first: other threads are joined and the atexit
    handlers run (temporary folders, parked video decoders, Dask clusters, log handlers), then
    the streams are flushed and the process ends at once.
    """
    import atexit
    import os
    import threading
    import traceback

    from harvest_tasks.threads import share_cores

    share_cores()  # at start, before torch loads: this process counts among the machine's harvests
    code = 1
    try:
        code = main() or 0
    except SystemExit as done:  # argparse's --help and usage errors
        code = done.code if isinstance(done.code, int) else (0 if done.code is None else 1)
        if done.code is not None and not isinstance(done.code, int):
            print(done.code, file=sys.stderr)
    except BaseException:  # a bug: its traceback, as the interpreter would print it
        traceback.print_exc()
    finally:
        threading._shutdown()  # what the interpreter does first at exit: join non-daemon threads
        atexit._run_exitfuncs()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


if __name__ == "__main__":
    entry()

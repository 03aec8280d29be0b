"""How the Prefect layer treats a task's failure: retry only what may go away by itself, and keep
the user's errors to their one line.

A user error (bad input, a bad environment: what storage_schemas.errors.user_error recognises, as
the CLI does) fails the same way on every try, so it is never retried, and Prefect logs it without
a traceback: the CLI prints it as one `harvest: error:` line, and the UI shows the same message.
"""

from __future__ import annotations

import logging

from storage_schemas.errors import user_error

# Prefect's loggers of task and flow runs (the failure messages with their tracebacks).
RUN_LOGGERS = ("prefect.task_runs", "prefect.flow_runs")


def is_user_error(exc: BaseException) -> bool:
    return user_error(exc) is not None


def is_transient(exc: BaseException) -> bool:
    """An error a retry may not meet again: a timeout, a dropped connection, an I/O error of the
    storage or network. Not a user error, not a bug, and not an OSError the user must fix (a
    missing file, a read-only or full disk: those fail again on every try)."""
    if is_user_error(exc) or isinstance(exc, FileNotFoundError):
        return False
    return isinstance(exc, OSError)  # TimeoutError and ConnectionError among them


def retry_transient(task, task_run, state) -> bool:
    """Prefect retry_condition_fn: retry a failed task run only for a transient error."""
    outcome = state.result(raise_on_failure=False)  # a failed state's exception, returned
    return isinstance(outcome, BaseException) and is_transient(outcome)


class UserErrorsWithoutTraceback(logging.Filter):
    """Drops the traceback from Prefect's failure records of user errors (the message stays)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and record.exc_info[1] is not None and is_user_error(record.exc_info[1]):
            record.exc_info = None
            record.exc_text = None
        return True


def quiet_user_errors() -> None:
    """Install the filter on Prefect's run loggers; idempotent."""
    for name in RUN_LOGGERS:
        logger = logging.getLogger(name)
        if not any(isinstance(f, UserErrorsWithoutTraceback) for f in logger.filters):
            logger.addFilter(UserErrorsWithoutTraceback())

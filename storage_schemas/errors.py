"""The project's user errors: what the user can fix (bad input, a bad environment).

The CLI prints a user error as one line (`harvest: error: ...`, exit 2). Everything else is a bug
and keeps its traceback (exit 1), so no builtin type (KeyError, a bare ValueError) counts as a
user error: code that turns the user's input into a failure raises a HarvestError subclass, and
the environment's refusals (a read-only or full disk, an unreachable endpoint) are translated in
one place, `user_error`, where the CLI catches them.
"""

from __future__ import annotations

import errno

# The environment's OSErrors a user fixes by freeing space, fixing permissions or choosing another
# path: reported as one line naming the path. Any other OSError (EIO, a reset connection, ...) is
# not the user's to fix and keeps its traceback.
_ENVIRONMENT_ERRNOS = {
    errno.EROFS: "read-only file system",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.ENOSPC: "no space left on device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EISDIR: "is a directory (give a file path)",
    errno.ENOTDIR: "a parent of it is not a directory",
    errno.EEXIST: "already exists and is not a directory",
}


class HarvestError(ValueError):
    """Base of every user error. A ValueError, so code that checks input by catching ValueError
    keeps working; its message is one line naming the file, array, chunk, camera or frame."""


class EnvironmentFault(HarvestError):
    """The environment refused an operation (read-only or full disk, a directory for a file, an
    unreachable endpoint); `path` is what was being read or written, where known."""

    def __init__(self, message: str, path: str | None = None) -> None:
        super().__init__(message)
        self.path = path


def environment_fault(err: BaseException) -> EnvironmentFault | None:
    """The one-line user error for an OSError the environment caused, naming the path; None
    for any other exception (a bug keeps its traceback)."""
    if not isinstance(err, OSError) or err.errno not in _ENVIRONMENT_ERRNOS:
        return None
    what = _ENVIRONMENT_ERRNOS[err.errno]
    # A rename names its source and its target: the target is the path the user gave (the
    # source is a temporary file beside it).
    path = err.filename2 if err.filename2 is not None else err.filename
    if path is None:
        return EnvironmentFault(what)
    return EnvironmentFault(f"{path}: {what}", path=str(path))


def _unreachable_endpoint(err: BaseException) -> bool:
    """botocore's "could not connect" family (refused, timed out, DNS, proxy) and missing
    credentials: a wrong or down S3 endpoint. Not OSErrors, so named here."""
    try:
        from botocore.exceptions import ConnectionError as BotoConnectionError
        from botocore.exceptions import NoCredentialsError
    except ImportError:  # botocore comes with s3fs; without it there is no S3 to reach
        return False
    return isinstance(err, (BotoConnectionError, NoCredentialsError))


def user_error(err: BaseException, written: str | None = None) -> HarvestError | None:
    """The one-line user error the CLI reports for `err`, or None where `err` is a bug (its
    traceback stays). `written` names what the command writes, for an OSError that names no
    file (a full disk while a chunk is written)."""
    if isinstance(err, HarvestError):
        return err
    if _unreachable_endpoint(err):
        return EnvironmentFault(f"{str(err).splitlines()[0]} (check HARVEST_S3_ENDPOINT and the credentials)")
    fault = environment_fault(err)
    if fault is not None and fault.path is None and written is not None:
        return EnvironmentFault(f"{written}: {fault}", path=written)
    return fault

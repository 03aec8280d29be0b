"""Camera, joint and session names, which become file names.

The names come from the user's files (calibrations, session.toml, heatmaps.zarr attributes, the
session directory's name) and end up in paths: `<store>/<session_id>.zarr`, COCO's `<camera>.json`
and `images/<camera>/`, a report's overlay pictures. A name such as `../../x` would put a file
outside the folder meant for it, so

* the loaders refuse, at load, a name that is not a plain file name (`name_problem` says why), and
* paths are built from names only with `safe_file_name`, which checks again (a store written by
  hand or by another tool is not trusted either).
"""

from __future__ import annotations

from storage_schemas.errors import HarvestError

# The longest file name most file systems take (ext4, APFS, NTFS in UTF-16 units: fewer bytes).
MAX_NAME_BYTES = 255

__all__ = ["MAX_NAME_BYTES", "UnsafeNameError", "check_name", "name_problem", "safe_file_name"]


class UnsafeNameError(HarvestError):
    """A camera, joint or session name that is not a plain file name; the message names it and
    where it comes from."""


def name_problem(name: object) -> str | None:
    """Why `name` cannot be used as a file name inside a folder, or None when it can."""
    if not isinstance(name, str):
        return f"is not text ({type(name).__name__})"
    if not name:
        return "is empty"
    if name in (".", ".."):
        return "is a path, not a file name"
    if "/" in name or "\\" in name:
        return "contains a path separator ('/' or '\\')"
    if any(ord(c) < 32 or ord(c) == 127 for c in name):
        return "contains a control character"
    if name != name.strip():
        return "starts or ends with white space"
    if len(name.encode("utf-8")) > MAX_NAME_BYTES:
        return f"is longer than {MAX_NAME_BYTES} bytes"
    return None


def check_name(kind: str, name: object, where: str | None = None,
               error: type[HarvestError] = UnsafeNameError) -> str:
    """`name` when it is a plain file name, else `error` (one line: `where`, the kind, the name, why).

    kind: "camera", "joint" or "session", for the message."""
    problem = name_problem(name)
    if problem is not None:
        prefix = f"{where}: " if where else ""
        raise error(f"{prefix}{kind} name {name!r} {problem}: names become file names, so they must be plain "
                    "file names (no '/', '\\', '..' or control characters)")
    return name


def safe_file_name(kind: str, name: str, suffix: str = "") -> str:
    """The file name `name + suffix` for a camera, joint or session name; refuses a name that is not
    a plain file name (UnsafeNameError), so the file stays in the folder it is joined to."""
    return check_name(kind, name) + suffix

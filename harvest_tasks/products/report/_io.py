"""Writing report files to a local path (atomically: temp file, then rename) or an fsspec URI."""

from __future__ import annotations

import os
import re
from pathlib import Path

import fsspec

from harvest_tasks.store.atomic import atomic_write_bytes
from harvest_tasks.store.layout import storage_options


def is_uri(target: str | os.PathLike) -> bool:
    return "://" in str(target) and not str(target).startswith("file://")


def local_path(target: str | os.PathLike) -> Path:
    text = str(target)
    return Path(text[len("file://"):] if text.startswith("file://") else text)


def join(base: str | os.PathLike, name: str) -> str:
    """`base`/`name` for a local directory or a URI prefix."""
    if is_uri(base):
        return f"{str(base).rstrip('/')}/{name}"
    return str(local_path(base) / name)


def write_bytes(data: bytes, target: str | os.PathLike) -> str:
    """Write `data` to a local path (temp file in the same folder, then os.replace, so readers never
    see half a file) or to an fsspec URI (s3://, memory://, ...). Returns the path or URI written."""
    if is_uri(target):
        with fsspec.open(str(target), "wb", **storage_options(str(target))) as f:
            f.write(data)
        return str(target)
    path = local_path(target)
    atomic_write_bytes(path, data)
    return str(path)


def read_bytes(target: str | os.PathLike) -> bytes:
    if is_uri(target):
        with fsspec.open(str(target), "rb", **storage_options(str(target))) as f:
            return f.read()
    return local_path(target).read_bytes()


def safe_name(text: str) -> str:
    """A file-name-safe version of a camera or session name."""
    return re.sub(r"[^A-Za-z0-9._-]+", "-", text).strip("-.") or "x"

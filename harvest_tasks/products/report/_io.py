"""Writing report files to a local path (atomically: temp file, then rename) or an fsspec URI."""

from __future__ import annotations

import os

import fsspec

from harvest_tasks.store.atomic import atomic_write_bytes
from harvest_tasks.store.uris import local_path, storage_options


def join(base: str | os.PathLike, name: str) -> str:
    """`base`/`name` for a local directory or a URI prefix."""
    path = local_path(base)
    return f"{str(base).rstrip('/')}/{name}" if path is None else str(path / name)


def write_bytes(data: bytes, target: str | os.PathLike) -> str:
    """Write `data` to a local path (temp file in the same folder, then os.replace, so readers never
    see half a file) or to an fsspec URI (s3://, memory://, ...). Returns the path or URI written."""
    path = local_path(target)
    if path is None:
        with fsspec.open(str(target), "wb", **storage_options(str(target))) as f:
            f.write(data)
        return str(target)
    atomic_write_bytes(path, data)
    return str(path)


def read_bytes(target: str | os.PathLike) -> bytes:
    path = local_path(target)
    if path is None:
        with fsspec.open(str(target), "rb", **storage_options(str(target))) as f:
            return f.read()
    return path.read_bytes()


def exists(target: str | os.PathLike) -> bool:
    path = local_path(target)
    if path is None:
        fs, _, paths = fsspec.get_fs_token_paths(str(target), storage_options=storage_options(str(target)))
        return fs.exists(paths[0])
    return path.exists()

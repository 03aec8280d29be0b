"""Where stores live: the default store, fsspec options for a URI (the S3 endpoint), the local path
a URI names, a zarr store at a URI (local path, file://, s3://, memory://), and the URIs of a
session's group and of what lies beside it (`<store>/<session_id>.zarr`, `.lock`)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import fsspec
import zarr.storage

from storage_schemas.file_names import safe_file_name

__all__ = ["DEFAULT_STORE", "S3_CLIENT_CONFIG", "storage_options", "local_path", "open_zarr_store",
           "session_file_uri", "session_uri"]

DEFAULT_STORE = "harvest-store"

# botocore's default (legacy mode, 5 attempts, on every request of a zarr open) keeps an
# unreachable endpoint silent for minutes; 3 attempts of a 5 s connect say so within seconds and
# still ride out a dropped connection.
S3_CLIENT_CONFIG = {"connect_timeout": 5, "retries": {"max_attempts": 3, "mode": "standard"}}


def storage_options(uri: str) -> dict[str, Any]:
    """fsspec options for a URI: the S3 endpoint from HARVEST_S3_ENDPOINT (or AWS_ENDPOINT_URL)."""
    if uri.startswith("s3://"):
        endpoint = os.environ.get("HARVEST_S3_ENDPOINT") or os.environ.get("AWS_ENDPOINT_URL")
        options: dict[str, Any] = {"config_kwargs": dict(S3_CLIENT_CONFIG)}
        if endpoint:
            options["client_kwargs"] = {"endpoint_url": endpoint}
        return options
    return {}


def local_path(uri: str | os.PathLike) -> Path | None:
    """The local path that a path or a file:// URI names (fsspec's parsing, relative paths kept);
    None for any other protocol (s3://, memory://, ...)."""
    protocol, path = fsspec.core.split_protocol(fsspec.utils.stringify_path(uri))
    return Path(path) if protocol in (None, "file", "local") else None


def open_zarr_store(uri: str | Path, read_only: bool = False) -> zarr.storage.StoreLike:
    """A zarr store for a local path, file://, s3:// (endpoint from HARVEST_S3_ENDPOINT) or memory://."""
    path = local_path(uri)
    if path is not None:
        return zarr.storage.LocalStore(path, read_only=read_only)
    uri = str(uri)
    return zarr.storage.FsspecStore.from_url(uri, storage_options=storage_options(uri), read_only=read_only)


def session_file_uri(store_uri: str | Path, session_id: str, suffix: str) -> str:
    """`<store>/<session_id><suffix>`: the session's group (.zarr) and what lies beside it (.lock)."""
    return f"{str(store_uri).rstrip('/')}/{safe_file_name('session', session_id, suffix)}"


def session_uri(store_uri: str | Path, session_id: str) -> str:
    return session_file_uri(store_uri, session_id, ".zarr")

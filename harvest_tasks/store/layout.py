"""Every zarr helper in one place: opening stores over fsspec, the session/round layout, chunked
array creation, done markers and version checks.

Layout (see README "Store"):
    <store>/<session_id>.zarr/            attrs: store version, session, joints, cameras, skeleton
        round-<k>/                        arrays of one harvesting round, attrs: per-stage records
            done/<stage>                  (num_chunks,) bool, written after the chunk's outputs
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr
import zarr.errors
import zarr.storage

STORE_FORMAT_VERSION = 1
DEFAULT_STORE = "harvest-store"


class StoreError(ValueError):
    """A store that cannot be used as asked: another version, another session, missing arrays."""


def storage_options(uri: str) -> dict[str, Any]:
    """fsspec options for a URI: the S3 endpoint from HARVEST_S3_ENDPOINT (or AWS_ENDPOINT_URL)."""
    if uri.startswith("s3://"):
        endpoint = os.environ.get("HARVEST_S3_ENDPOINT") or os.environ.get("AWS_ENDPOINT_URL")
        return {"client_kwargs": {"endpoint_url": endpoint}} if endpoint else {}
    return {}


def open_zarr_store(uri: str | Path, read_only: bool = False) -> zarr.storage.StoreLike:
    """A zarr store for a local path, file://, s3:// (endpoint from HARVEST_S3_ENDPOINT) or memory://."""
    uri = str(uri)
    if uri.startswith("file://"):
        uri = uri[len("file://"):]
    if "://" not in uri:
        return zarr.storage.LocalStore(uri, read_only=read_only)
    return zarr.storage.FsspecStore.from_url(uri, storage_options=storage_options(uri), read_only=read_only)


def session_uri(store_uri: str | Path, session_id: str) -> str:
    return f"{str(store_uri).rstrip('/')}/{session_id}.zarr"


def check_version(group: zarr.Group, where: str) -> None:
    version = group.attrs.get("harvest_store_version")
    if version is None:
        raise StoreError(f"{where} is not a Harvest store (no harvest_store_version attribute)")
    if version != STORE_FORMAT_VERSION:
        raise StoreError(
            f"{where} was written by store format {version}, this Harvest reads format {STORE_FORMAT_VERSION}: "
            "use a new --store or reprocess into it"
        )


def open_session(store_uri: str | Path, session_id: str, mode: str = "a", **attrs: Any) -> zarr.Group:
    """Open (or create, with `attrs`) a session group; refuses stores of another format version."""
    uri = session_uri(store_uri, session_id)
    store = open_zarr_store(uri, read_only=(mode == "r"))
    try:
        group = zarr.open_group(store, mode="r" if mode == "r" else "a")
    except FileNotFoundError:
        raise StoreError(f"no session {session_id!r} in store {store_uri}") from None
    if "harvest_store_version" not in group.attrs and mode != "r":
        group.attrs.update({"harvest_store_version": STORE_FORMAT_VERSION, "session_id": session_id, **attrs})
    check_version(group, uri)
    return group


def round_group(session: zarr.Group, round_index: int, create: bool = True) -> zarr.Group:
    name = f"round-{round_index}"
    if name in session:
        return session[name]
    if not create:
        raise StoreError(f"session {session.attrs.get('session_id')!r} has no {name}")
    return session.create_group(name)


@dataclass(frozen=True)
class ChunkPlan:
    """Frames [start, stop) cut into chunks of `chunk_frames`; every array chunk follows it."""

    start: int
    stop: int
    chunk_frames: int

    @property
    def num_frames(self) -> int:
        return self.stop - self.start

    @property
    def num_chunks(self) -> int:
        return -(-self.num_frames // self.chunk_frames)

    def chunk(self, index: int) -> slice:
        """Local (store) frame slice of chunk `index`; store frame 0 is session frame `start`."""
        lo = index * self.chunk_frames
        return slice(lo, min(lo + self.chunk_frames, self.num_frames))

    def chunks_of(self, local_frames: slice) -> range:
        return range(local_frames.start // self.chunk_frames, -(-local_frames.stop // self.chunk_frames))


def require_array(
    group: zarr.Group,
    name: str,
    shape: tuple[int, ...],
    dtype: Any,
    chunk_frames: int,
    fill_value: Any = 0,
    compressors: Any = "auto",
) -> zarr.Array:
    """Create an array chunked along frames (axis 0) only, or reopen it after checking its shape."""
    if name in group:
        array = group[name]
        if tuple(array.shape) != tuple(shape) or np.dtype(array.dtype) != np.dtype(dtype):
            raise StoreError(
                f"array {name} in the store has shape {array.shape} {array.dtype}, expected {shape} {np.dtype(dtype)}: "
                "the session changed under the store; use a new --store"
            )
        return array
    chunks = (min(chunk_frames, shape[0]), *shape[1:])
    try:
        return group.create_array(name, shape=shape, chunks=chunks, dtype=dtype, fill_value=fill_value,
                                  compressors=compressors)
    except zarr.errors.ContainsArrayError:
        # Another chunk's task created it between our check and our create: use theirs.
        return require_array(group, name, shape, dtype, chunk_frames, fill_value, compressors)


def done_markers(group: zarr.Group, stage: str, num_chunks: int) -> zarr.Array:
    """One bool per chunk, each in its own zarr chunk, so concurrent writers never share one."""
    name = f"done/{stage}"
    if name in group:
        return group[name]
    return group.create_array(name, shape=(num_chunks,), chunks=(1,), dtype=bool, fill_value=False)


def pending_chunks(group: zarr.Group, stage: str, num_chunks: int) -> list[int]:
    done = done_markers(group, stage, num_chunks)[:]
    return [int(i) for i in np.flatnonzero(~done)]


def mark_done(group: zarr.Group, stage: str, num_chunks: int, chunk: int) -> None:
    done_markers(group, stage, num_chunks)[chunk] = True


def stage_record(group: zarr.Group, stage: str) -> dict[str, Any] | None:
    return group.attrs.get("stages", {}).get(stage)


def reset_stage(group: zarr.Group, stage: str, record: dict[str, Any], num_chunks: int) -> bool:
    """Start `stage` afresh if its record (config digest, code version, input hash) changed.

    Returns True when finished chunks had to be dropped. The done markers are cleared before the
    new record is written, so a crash in between leaves a stage that redoes its chunks, never one
    that trusts outputs of the old config.
    """
    stages = dict(group.attrs.get("stages", {}))
    if stages.get(stage) == record:
        done_markers(group, stage, num_chunks)
        return False
    name = f"done/{stage}"
    changed = name in group
    if changed:
        group[name][:] = False
    done_markers(group, stage, num_chunks)
    stages[stage] = record
    group.attrs["stages"] = stages
    return changed


class StoreLockedError(StoreError):
    """Another live run holds the session's lock."""


def _lock_holder_alive(holder: dict[str, Any], stale_after_s: float) -> bool:
    import socket
    import time

    if holder.get("host") == socket.gethostname():
        try:
            os.kill(int(holder["pid"]), 0)
        except ProcessLookupError:
            return False  # killed (even by SIGKILL): the lock is stale
        except PermissionError:
            return True
        return True
    return time.time() - float(holder.get("time", 0)) < stale_after_s


class SessionLock:
    """One writer per session store: a lock object beside the session's zarr group.

    Created with an exclusive create where the filesystem has one (local disk, memory). A lock
    left by a run that died (its process is gone on this host, or it is older than
    `stale_after_s` elsewhere) is taken over, so a killed run never blocks its own resume.
    """

    def __init__(self, store_uri: str | Path, session_id: str, stale_after_s: float = 3600.0) -> None:
        import fsspec

        uri = f"{str(store_uri).rstrip('/')}/{session_id}.lock"
        if uri.startswith("file://"):
            uri = uri[len("file://"):]
        self.fs, self.path = fsspec.core.url_to_fs(uri, **storage_options(uri))
        self.stale_after_s = stale_after_s
        self.token: str | None = None

    def _read(self) -> dict[str, Any] | None:
        import json

        try:
            with self.fs.open(self.path, "rb") as f:
                return json.loads(f.read() or b"{}")
        except FileNotFoundError:
            return None
        except ValueError:
            return {}

    def acquire(self) -> None:
        import json
        import socket
        import time
        import uuid

        token = uuid.uuid4().hex
        record = json.dumps({"host": socket.gethostname(), "pid": os.getpid(), "time": time.time(), "token": token}).encode()
        self.fs.makedirs(self.fs._parent(self.path), exist_ok=True)
        for _ in range(2):
            try:
                with self.fs.open(self.path, "xb") as f:
                    f.write(record)
                self.token = token
                return
            except FileExistsError:
                holder = self._read()
                if holder and _lock_holder_alive(holder, self.stale_after_s):
                    raise StoreLockedError(
                        f"session store is being written by another run (pid {holder.get('pid')} on {holder.get('host')}); "
                        f"wait for it, or delete {self.path} if that run is gone"
                    ) from None
                self.fs.rm(self.path)
            except (NotImplementedError, ValueError):
                # No exclusive create on this filesystem (object stores): last writer wins, so
                # rely on the deployment's per-session concurrency limit there.
                with self.fs.open(self.path, "wb") as f:
                    f.write(record)
                self.token = token
                return
        raise StoreLockedError(f"could not take the session lock {self.path}")

    def release(self) -> None:
        holder = self._read()
        if self.token and holder and holder.get("token") == self.token:
            self.fs.rm(self.path)
        self.token = None

    def __enter__(self) -> "SessionLock":
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

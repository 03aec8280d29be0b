"""Every zarr helper in one place: opening stores over fsspec, the session/round layout, chunked
array creation, done markers and version checks, and the one guarded way to read chunks
(read_array: a chunk that cannot be decoded is a one-line ChunkError naming the array and chunk).

Layout (docs/formats.md, Store layout):
    <store>/<session_id>.zarr/            attrs: store version, session, joints, cameras, skeleton
        round-<k>/                        arrays of one harvesting round, attrs: per-stage records
            done/<stage>                  (num_chunks,) bool, written after the chunk's outputs
"""

from __future__ import annotations

import gzip
import itertools
import json
import os
import uuid
import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import fsspec
import numpy as np
import zarr
import zarr.errors
import zarr.storage

from harvest_tasks.errors import HarvestError
from harvest_tasks.names import safe_file_name

STORE_FORMAT_VERSION = 2
DEFAULT_STORE = "harvest-store"


class StoreError(HarvestError):
    """A store that cannot be used as asked: another version, another session, missing arrays."""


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
        # zarr_format=3: only zarr.json is looked for (no concurrent v2 probes whose failures
        # print "Exception ignored" noise on an unreachable object store).
        group = zarr.open_group(store, mode="r" if mode == "r" else "a", zarr_format=3)
    except FileNotFoundError:
        raise StoreError(f"no session {session_id!r} in store {store_uri}") from None
    if mode != "r":
        _complete_session_attributes(group, uri, {"harvest_store_version": STORE_FORMAT_VERSION,
                                                  "session_id": session_id, **attrs})
    check_version(group, uri)
    return group


def _as_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True)


def _complete_session_attributes(group: zarr.Group, uri: str, expected: dict[str, Any]) -> None:
    """Write a session's attributes, all in one write of zarr.json, when some are missing or
    differ and the store holds no finished chunk: a creation cut short (SIGKILL between two
    writes) or a first run that failed is completed by the next run instead of blocking it.

    A store with finished chunks keeps its attributes; one that lacks some is refused. A new
    `instance` goes with every write: caches keyed on the old one cannot claim its outputs.
    """
    stale = [k for k, v in expected.items() if k not in group.attrs or _as_json(group.attrs[k]) != _as_json(v)]
    if not stale:
        return
    version = group.attrs.get("harvest_store_version")
    if version is not None and version != STORE_FORMAT_VERSION:
        return  # check_version refuses it; nothing of another format is overwritten
    if finished_chunks_exist(group):
        missing = [k for k in stale if k not in group.attrs]
        if missing:
            raise StoreError(f"{uri} holds finished chunks but lacks the attributes {missing}: use a new --store")
        return
    group.update_attributes({**expected, "instance": uuid.uuid4().hex})


def finished_chunks_exist(session: zarr.Group) -> bool:
    """Whether any stage of any round of a session group has a chunk marked done."""
    for name, member in session.groups():
        if not name.startswith("round-") or "done" not in member:
            continue
        for stage, _ in member["done"].arrays():
            if done_flags(member, stage).any():
                return True
    return False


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

    def session_frames(self, index: int) -> range:
        """Session frame indices of chunk `index` (its store frames shifted by `start`)."""
        local = self.chunk(index)
        return range(self.start + local.start, self.start + local.stop)


def require_array(
    group: zarr.Group,
    name: str,
    shape: tuple[int, ...],
    dtype: Any,
    chunk_frames: int,
    fill_value: Any = 0,
    compressors: Any = "auto",
    replace: bool = False,
) -> zarr.Array:
    """Create an array chunked along frames (axis 0) only, or reopen it after checking its shape.

    replace: an existing array of another shape, dtype or chunking is deleted and created anew
    instead of refused; only for a caller that knows none of its chunks is finished (a failed
    first run must not block the corrected one). Not safe while other tasks write the array.
    """
    chunks = (min(chunk_frames, shape[0]), *shape[1:])
    if name in group:
        array = group[name]
        same = tuple(array.shape) == tuple(shape) and np.dtype(array.dtype) == np.dtype(dtype)
        if same and (not replace or tuple(array.chunks) == chunks):
            return array
        if not replace:
            raise StoreError(
                f"array {name} in the store has shape {array.shape} {array.dtype}, expected {shape} {np.dtype(dtype)}: "
                "the session changed under the store; use a new --store"
            )
        del group[name]
    try:
        return group.create_array(name, shape=shape, chunks=chunks, dtype=dtype, fill_value=fill_value,
                                  compressors=compressors)
    except zarr.errors.ContainsArrayError:
        # Another chunk's task created it between our check and our create: use theirs.
        return require_array(group, name, shape, dtype, chunk_frames, fill_value, compressors)


# What zarr's codecs raise on a chunk they cannot decode (zstd, blosc: RuntimeError; a raw chunk
# of the wrong size: ValueError; gzip: EOFError, BadGzipFile, zlib.error).
DECODE_ERRORS = (RuntimeError, ValueError, EOFError, gzip.BadGzipFile, zlib.error)
REPAIR_HINT = "run `harvest run` on this session and store again: it recomputes unreadable chunks"


class ChunkError(StoreError):
    """A chunk of an array that cannot be read back (truncated, overwritten, undecodable)."""


def _axis0_blocks(array: zarr.Array, frames: Any) -> list[int]:
    """Blocks along axis 0 (sorted) that the axis-0 selection `frames` (slice, int, int array) touches."""
    length, block = int(array.shape[0]), int(array.chunks[0])
    if isinstance(frames, slice):
        index = np.arange(length)[frames]
    else:
        index = np.atleast_1d(np.asarray(frames, dtype=int)) % max(length, 1)
    return sorted({int(i) // block for i in index})


def chunk_location(array: zarr.Array, coords: tuple[int, ...]) -> str:
    """Where a chunk lives: a file path for local stores, else the store URL and key."""
    where = f"{array.store_path}/{array.metadata.encode_chunk_key(coords)}"
    path = local_path(where)
    return str(path) if path is not None else where


def _first_unreadable_chunk(array: zarr.Array, block: int) -> tuple[tuple[int, ...], BaseException] | None:
    """The first chunk of axis-0 block `block` that cannot be decoded, with the decoder's error."""
    others = itertools.product(*(range(n) for n in array.cdata_shape[1:]))
    for coords in ((block, *rest) for rest in others):
        try:
            array.blocks[coords]
        except DECODE_ERRORS as err:
            return coords, err
    return None


def unreadable_blocks(array: zarr.Array, blocks: Iterable[int]) -> list[int]:
    """The blocks along axis 0 among `blocks` with a chunk that cannot be read back."""
    return [b for b in blocks if _first_unreadable_chunk(array, b) is not None]


def _chunk_error(array: zarr.Array, blocks: Iterable[int], hint: str) -> ChunkError | None:
    """The ChunkError of the first unreadable chunk among axis-0 `blocks` of `array`, if any."""
    for block in blocks:
        found = _first_unreadable_chunk(array, block)
        if found is not None:
            coords, cause = found
            detail = str(cause).splitlines()[0] if str(cause) else type(cause).__name__
            return ChunkError(f"array {array.path}: chunk {chunk_location(array, coords)} cannot be read "
                              f"({detail}): {hint}")
    return None


def read_array(array: zarr.Array, frames: Any = slice(None), hint: str = REPAIR_HINT) -> np.ndarray:
    """array[frames] (a selection along axis 0: slice, int or int array), or one line naming
    the array and its first unreadable chunk (ChunkError) followed by `hint`, what to do."""
    try:
        return np.asarray(array.get_orthogonal_selection((frames,)))
    except DECODE_ERRORS:
        error = _chunk_error(array, _axis0_blocks(array, frames), hint)
        if error is None:
            raise
        raise error from None


def check_readable(array: zarr.Array, hint: str = REPAIR_HINT) -> None:
    """Decode every chunk of `array`; the ChunkError of the first that cannot be read back."""
    error = _chunk_error(array, range(array.cdata_shape[0]), hint)
    if error is not None:
        raise error


def done_markers(group: zarr.Group, stage: str, num_chunks: int) -> zarr.Array:
    """One bool per chunk, each in its own zarr chunk, so concurrent writers never share one."""
    name = f"done/{stage}"
    if name in group:
        return group[name]
    return group.create_array(name, shape=(num_chunks,), chunks=(1,), dtype=bool, fill_value=False)


def done_flags(group: zarr.Group, stage: str, num_chunks: int | None = None) -> np.ndarray:
    """(num_chunks,) bool: which chunks of `stage` are done. A marker that cannot be read back
    counts as not done, so its chunk is computed again. All False when the stage has no markers
    (`num_chunks` of them; 0 when not given)."""
    name = f"done/{stage}"
    if name not in group:
        return np.zeros(num_chunks or 0, dtype=bool)
    markers = group[name]
    try:
        return np.asarray(markers[:], dtype=bool)
    except DECODE_ERRORS:
        bad = set(unreadable_blocks(markers, range(markers.shape[0])))
        return np.array([i not in bad and bool(markers[i]) for i in range(markers.shape[0])], dtype=bool)


def pending_chunks(group: zarr.Group, stage: str, num_chunks: int) -> list[int]:
    done_markers(group, stage, num_chunks)
    return [int(i) for i in np.flatnonzero(~done_flags(group, stage))]


def mark_done(group: zarr.Group, stage: str, num_chunks: int, chunk: int, done: bool = True) -> None:
    done_markers(group, stage, num_chunks)[chunk] = done


def stage_record(group: zarr.Group, stage: str) -> dict[str, Any] | None:
    return group.attrs.get("stages", {}).get(stage)


def pending_chunks_read_only(store_uri: str | Path, session_id: str, round_index: int, stage: str,
                             record: dict[str, Any], num_chunks: int) -> list[int]:
    """The chunks of `stage` a run would compute, found without writing anything: all of them
    unless the store holds the round with this stage record (so the input checks that precede
    a run's first write can skip what is done)."""
    everything = list(range(num_chunks))
    try:
        group = round_group(open_session(store_uri, session_id, mode="r"), round_index, create=False)
    except StoreError:
        return everything
    done = done_flags(group, stage, num_chunks)
    if stage_record(group, stage) != record or done.shape != (num_chunks,):
        return everything
    return [int(i) for i in np.flatnonzero(~done)]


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
    if changed and group[name].shape == (num_chunks,):
        group[name][:] = False
    elif changed:
        del group[name]  # another chunk plan (chunk_frames, frames): its markers mean nothing now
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
        uri = session_file_uri(store_uri, session_id, ".lock")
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

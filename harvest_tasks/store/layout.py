"""The session's zarr group and its rounds: opening a session (its store format version and
attributes checked, completed or refused), a round's group, the arrays in it (chunked along frames
only), and, without writing anything, which chunks of a stage a run would compute.

Layout (docs/formats.md, Store layout):
    <store>/<session_id>.zarr/            attrs: store version, session, joints, cameras, skeleton
        round-<k>/                        arrays of one harvesting round, attrs: per-stage records
            done/<stage>                  (num_chunks,) bool, written after the chunk's outputs
"""

from __future__ import annotations

import json
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import zarr
import zarr.errors

from harvest_tasks.store.done import done_flags, finished_chunks_exist, stage_record
from harvest_tasks.store.errors import StoreError
from harvest_tasks.store.uris import open_zarr_store, session_uri

__all__ = ["STORE_FORMAT_VERSION", "check_version", "open_session", "round_group", "require_array",
           "pending_chunks_read_only"]

STORE_FORMAT_VERSION = 2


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


def round_group(session: zarr.Group, round_index: int, create: bool = True) -> zarr.Group:
    name = f"round-{round_index}"
    if name in session:
        return session[name]
    if not create:
        raise StoreError(f"session {session.attrs.get('session_id')!r} has no {name}")
    return session.create_group(name)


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

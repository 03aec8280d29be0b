"""The one guarded way to read chunks: `read_array` gives an array's selection along frames, or a
one-line `ChunkError` naming the array and its first chunk that cannot be decoded, and what to do
(`REPAIR_HINT`); `check_readable` decodes every chunk; `unreadable_blocks` finds the frame blocks
with such a chunk."""

from __future__ import annotations

import gzip
import itertools
import zlib
from collections.abc import Iterable
from typing import Any

import numpy as np
import zarr

from harvest_tasks.store.errors import StoreError
from harvest_tasks.store.uris import local_path

__all__ = ["DECODE_ERRORS", "REPAIR_HINT", "ChunkError", "chunk_location", "unreadable_blocks", "read_array",
           "check_readable"]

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

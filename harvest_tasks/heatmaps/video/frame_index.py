"""Where the frames of a video are (`FrameIndex`: its count, the frames' timestamps and key
frames), found once and kept: for the process, and in the cache (`$HARVEST_CACHE/video-index/`,
one small JSON file per video), so a later run does not decode the video again to count it.

A video is keyed by its resolved path, size and modification time (ns): a changed file is indexed
again. Finding an index is the decoder's work (`decoding.VideoSource`); this module only keeps it.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from harvest_tasks.cache_dir import cache_root
from harvest_tasks.store.atomic import atomic_write_bytes

logger = logging.getLogger(__name__)

__all__ = ["INDEX_FILE_VERSION", "FrameIndex", "IndexMismatch", "memoised_index", "memoise_index", "load_index",
           "save_index"]


@dataclass(frozen=True)
class FrameIndex:
    """Where the frames of a video are, in the stream's time base.

    pts: (N,) int64, increasing: pts[k] is the timestamp of frame k of a decode from the start, or
    None for a stream without usable timestamps (frame k is then reached by decoding from the start).
    keyframes: (K,) int64, increasing: the timestamps a decode can start at.
    from_packets: read from the container's packets without decoding (cheap, checked at its first and
    last frame); else from a full decode, which is what frame k means.
    """

    count: int
    pts: np.ndarray | None
    keyframes: np.ndarray
    from_packets: bool


class IndexMismatch(Exception):
    """A decoded frame's timestamp is not the one the packet index promised."""


# process-wide memo of frame indexes: (path, size, mtime) -> FrameIndex
_INDEXES: dict[tuple[str, int, int], FrameIndex] = {}
INDEX_FILE_VERSION = 1


def memoised_index(key: tuple[str, int, int]) -> FrameIndex | None:
    """The index this process found for the video `key` names, if any."""
    return _INDEXES.get(key)


def memoise_index(key: tuple[str, int, int], index: FrameIndex) -> None:
    _INDEXES[key] = index


def _index_file(key: tuple[str, int, int]) -> Path:
    return cache_root() / "video-index" / (hashlib.sha256(json.dumps(list(key)).encode()).hexdigest()[:32] + ".json")


def load_index(key: tuple[str, int, int]) -> FrameIndex | None:
    """The cached index of the video `key` names; None when there is none, or none that reads back."""
    try:
        data = json.loads(_index_file(key).read_text())
        if data.get("version") != INDEX_FILE_VERSION or data.get("video") != list(key):
            return None
        pts = None if data["pts"] is None else np.asarray(data["pts"], np.int64)
        index = FrameIndex(int(data["count"]), pts, np.asarray(data["keyframes"], np.int64),
                           bool(data["from_packets"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return index if pts is None or len(pts) == index.count else None


def save_index(key: tuple[str, int, int], index: FrameIndex) -> None:
    data = {"version": INDEX_FILE_VERSION, "video": list(key), "count": index.count,
            "pts": None if index.pts is None else index.pts.tolist(), "keyframes": index.keyframes.tolist(),
            "from_packets": index.from_packets}
    try:
        atomic_write_bytes(_index_file(key), json.dumps(data).encode())
    except OSError as err:  # a read-only cache: the index is found again next time
        logger.debug("cannot cache the frame index of %s: %s", key[0], err)

"""Open decoders of closed `decoding.VideoSource`s, by video (resolved path, size, mtime), oldest
first: the next source of the same video continues where the last one stopped, without a seek.

The heatmap stage opens the videos again for every chunk, and a video with one key frame (the
demo's) would otherwise be decoded from its start again for each of them. At most `MAX_PARKED`
decoders are kept; the rest, and all of them at exit, are closed.
"""

from __future__ import annotations

import atexit
import threading
from collections.abc import Iterator

import av

__all__ = ["MAX_PARKED", "park", "unpark"]

_PARKED: dict[tuple[str, int, int], tuple[av.container.InputContainer, Iterator[av.VideoFrame], int]] = {}
_PARKED_LOCK = threading.Lock()
MAX_PARKED = 16


def park(key: tuple[str, int, int], decoder) -> list[av.container.InputContainer]:
    """Park `decoder` (container, frame iterator, next frame index); the containers evicted."""
    with _PARKED_LOCK:
        evicted = [_PARKED.pop(key)[0]] if key in _PARKED else []
        _PARKED[key] = decoder
        while len(_PARKED) > MAX_PARKED:
            evicted.append(_PARKED.pop(next(iter(_PARKED)))[0])
    return evicted


def unpark(key: tuple[str, int, int]):
    """The decoder parked for the video `key` names, taken out of the pool; None when there is none."""
    with _PARKED_LOCK:
        return _PARKED.pop(key, None)


@atexit.register
def _close_parked() -> None:
    with _PARKED_LOCK:
        decoders = list(_PARKED.values())
        _PARKED.clear()
    for container, _, _ in decoders:
        container.close()

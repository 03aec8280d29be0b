"""A camera's frames by path: `open_frames(path)` -> `FrameSource` for a video file or an image
folder, `count_frames(path)`, and `common_frame_count(videos)`: the frames every camera has (the
shortest decides), with a warning naming the cameras that are shorter than the others; the
cameras are counted in parallel threads (FFmpeg decodes without the GIL).
"""
from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from harvest_tasks.heatmaps.video.decoding import VideoSource
from harvest_tasks.heatmaps.video.frame_source import FrameSource, VideoError
from harvest_tasks.heatmaps.video.image_folder import ImageFolderSource
from harvest_tasks.threads import available_cores

logger = logging.getLogger(__name__)

__all__ = ["open_frames", "count_frames", "common_frame_count"]


def open_frames(path: str | os.PathLike) -> FrameSource:
    """A `FrameSource` for a video file or an image folder."""
    path = Path(path)
    if path.is_dir():
        return ImageFolderSource(path)
    if not path.exists():
        raise VideoError(f"{path}: no such video file or image folder")
    return VideoSource(path)


def count_frames(path: str | os.PathLike) -> int:
    """Frames of a video (those that decode) or of an image folder (its images)."""
    with open_frames(path) as source:
        return source.num_frames


def common_frame_count(videos: Mapping[str, str | os.PathLike] | Sequence[str | os.PathLike]) -> int:
    """The frames all cameras have: the minimum of `count_frames`, warning about shorter cameras.

    `videos` maps camera name -> video path or image folder (a plain sequence of paths works too).
    """
    items = list(videos.items()) if isinstance(videos, Mapping) else [(str(p), p) for p in videos]
    if not items:
        raise VideoError("no videos given")
    # a video whose packets do not prove its last frame is decoded up to it (often the whole file)
    with ThreadPoolExecutor(max_workers=min(len(items), available_cores())) as pool:
        counts = dict(zip([name for name, _ in items], pool.map(count_frames, [path for _, path in items])))
    shortest, longest = min(counts.values()), max(counts.values())
    if shortest < longest:
        short = [f"{name} ({n} frames)" for name, n in counts.items() if n < longest]
        logger.warning("videos differ in length: %s shorter than the others (%d frames); the session is "
                       "limited to %d frames", ", ".join(short), longest, shortest)
    return shortest

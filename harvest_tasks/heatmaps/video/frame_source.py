"""`FrameSource`, the frames of one camera as the pipeline reads them, and `VideoError`, every
failure to read them.

A source adds the seconds it spends decoding and converting frames to `source.seconds`
({"decode": s, "convert": s}), for profiles. Every failure is a `VideoError` (a `ValueError`) with
a one-line message naming the file, and for a truncated video the last frame that decodes; the
frames before it stay readable.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from storage_schemas.errors import HarvestError

__all__ = ["VideoError", "FrameSource"]


class VideoError(HarvestError):
    """A video or image folder that cannot be read (as far as needed); the message names the file."""


class FrameSource:
    """Frames of one camera. Subclasses: `decoding.VideoSource`, `image_folder.ImageFolderSource`."""

    path: Path
    seconds: dict[str, float]  # time spent decoding and converting frames so far

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the frames in pixels."""
        raise NotImplementedError

    @property
    def num_frames(self) -> int:
        """Frames that can be read (for a video: that decode)."""
        raise NotImplementedError

    def read(self, frame_indices: Iterable[int], channels: str = "rgb") -> list[np.ndarray]:
        """uint8 (H, W, 3) arrays in the order asked; RGB, or OpenCV's BGR with channels="bgr"
        (saves a full-frame conversion when only crops are needed)."""
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self) -> "FrameSource":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __len__(self) -> int:
        return self.num_frames

    def _check_indices(self, frame_indices: Iterable[int], channels: str = "rgb") -> list[int]:
        if channels not in ("rgb", "bgr"):
            raise ValueError(f"channels must be 'rgb' or 'bgr', got {channels!r}")
        indices = [int(i) for i in frame_indices]
        bad = [i for i in indices if i < 0]
        if bad:
            raise VideoError(f"{self.path}: negative frame index {bad[0]}")
        return indices

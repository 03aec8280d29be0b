"""Frames of one camera: a video file (decoded with OpenCV) or an image folder (`images/<camera>/`).

* `count_frames(path)`: frames that actually decode. The container's frame count is checked by
  decoding its last frame and is replaced by a full decode count when it lies (a file cut short
  while recording keeps its header, and OpenCV happily "seeks" past the cut).
* `open_frames(path)` -> `FrameSource`: `read(frame_indices)` gives RGB uint8 arrays, decoding
  sequentially and seeking only for a jump back or far ahead; `size` is (width, height).
* `common_frame_count(videos)`: the frames every camera has (the shortest decides), with a
  warning naming the cameras that are shorter than the others.

Every failure is a `VideoError` (a `ValueError`) with a one-line message naming the file, and for a
truncated video the last frame that decodes; the frames before it stay readable.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
# Decoding forward is cheaper than seeking (which decodes from the previous key frame) up to about this far.
MAX_FORWARD_GRAB = 48

__all__ = ["IMAGE_SUFFIXES", "VideoError", "FrameSource", "VideoSource", "ImageFolderSource",
           "open_frames", "count_frames", "common_frame_count", "list_images"]


class VideoError(ValueError):
    """A video or image folder that cannot be read (as far as needed); the message names the file."""


def _natural_key(name: str) -> list:
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def list_images(folder: str | os.PathLike) -> list[Path]:
    """The frames of an image folder: *.jpg|jpeg|png, in natural order (frame2 before frame10)."""
    folder = Path(folder)
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    return sorted(files, key=lambda p: _natural_key(p.name))


def _why_unopenable(path: Path) -> str:
    """A hint for a file OpenCV cannot open at all."""
    try:
        with open(path, "rb") as f:
            head = f.read(64)
            f.seek(0, os.SEEK_END)
            size = f.tell()
    except OSError as err:
        return f"cannot read it ({err.strerror})"
    if size == 0:
        return "the file is empty"
    if head[4:8] == b"ftyp":
        with open(path, "rb") as f:
            data = f.read()
        if b"moov" not in data:
            return "an MP4 without its index (moov atom): the file was cut short before its index was written"
        return "an MP4 that OpenCV cannot decode (unsupported codec or corrupt file)"
    return "not a video file OpenCV can decode"


class FrameSource:
    """Frames of one camera. Subclasses: `VideoSource`, `ImageFolderSource`."""

    path: Path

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

    def read_one(self, frame_index: int, channels: str = "rgb") -> np.ndarray:
        return self.read([frame_index], channels)[0]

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


# process-wide memo of decoded frame counts: (path, size, mtime) -> (count, header count)
_COUNTS: dict[tuple[str, int, int], tuple[int, int]] = {}


class VideoSource(FrameSource):
    """A video file read with cv2.VideoCapture (sequential decoding; seeks only when needed)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_file():
            raise VideoError(f"{self.path}: no such video file")
        self._cap: cv2.VideoCapture | None = None
        self._next = 0  # index of the frame the next cap.read() returns
        cap = self._open()
        width, height = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if width <= 0 or height <= 0:
            ok, frame = cap.read()
            if not ok:
                self.close()
                raise VideoError(f"{self.path}: no frame decodes ({_why_unopenable(self.path)})")
            height, width = frame.shape[:2]
            self._next = 1
        self._size = (width, height)
        self.header_frames = max(int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), 0)
        self.fps = float(cap.get(cv2.CAP_PROP_FPS)) or None
        self._num_frames: int | None = None

    def _open(self) -> cv2.VideoCapture:
        if self._cap is None:
            cap = cv2.VideoCapture(str(self.path))
            if not cap.isOpened():
                raise VideoError(f"{self.path}: cannot open video: {_why_unopenable(self.path)}")
            self._cap, self._next = cap, 0
        return self._cap

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    @property
    def size(self) -> tuple[int, int]:
        return self._size

    def _memo_key(self) -> tuple[str, int, int]:
        stat = self.path.stat()
        return (str(self.path.resolve()), stat.st_size, stat.st_mtime_ns)

    @property
    def num_frames(self) -> int:
        if self._num_frames is None:
            key = self._memo_key()
            if key not in _COUNTS:
                count = self._count()
                _COUNTS[key] = (count, self.header_frames)
                if 0 < count < self.header_frames:
                    logger.warning("%s: the header says %d frames but only %d decode (file truncated?); "
                                   "using frames 0..%d", self.path, self.header_frames, count, count - 1)
            self._num_frames = _COUNTS[key][0]
            if self._num_frames == 0:
                raise VideoError(f"{self.path}: no frame decodes ({_why_unopenable(self.path)})")
        return self._num_frames

    def _header_is_right(self) -> bool:
        """Decode the header's last frame: a truncated file lands elsewhere, or not at all."""
        n = self.header_frames
        if n <= 0:
            return False
        cap = cv2.VideoCapture(str(self.path))
        try:
            cap.set(cv2.CAP_PROP_POS_FRAMES, n - 1)
            ok, _ = cap.read()
            landed = int(round(cap.get(cv2.CAP_PROP_POS_FRAMES)))
            return ok and landed == n and not cap.grab()
        finally:
            cap.release()

    def _count(self) -> int:
        if self._header_is_right():
            return self.header_frames
        cap = cv2.VideoCapture(str(self.path))
        count = 0
        try:
            while cap.grab():
                count += 1
        finally:
            cap.release()
        return count

    def read(self, frame_indices: Iterable[int], channels: str = "rgb") -> list[np.ndarray]:
        indices = self._check_indices(frame_indices, channels)
        if not indices:
            return []
        limit = self.num_frames
        beyond = [i for i in indices if i >= limit]
        if beyond:
            raise VideoError(self._truncated_message(beyond[0], limit))
        frames: dict[int, np.ndarray] = {}
        for i in sorted(set(indices)):
            frame = self._read_at(i, limit)
            frames[i] = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB) if channels == "rgb" else frame
        return [frames[i] for i in indices]

    def _truncated_message(self, index: int, limit: int) -> str:
        cut = f" of {self.header_frames} in its header (truncated or corrupt)" if self.header_frames > limit else ""
        return (f"{self.path}: frame {index} cannot be decoded: the video has {limit} decodable frames{cut}, "
                f"the last decodable frame is {limit - 1}")

    def _read_at(self, index: int, limit: int) -> np.ndarray:
        cap = self._open()
        if index < self._next or index > self._next + MAX_FORWARD_GRAB:
            cap.set(cv2.CAP_PROP_POS_FRAMES, index)
            self._next = index
        while self._next < index:
            if not cap.grab():
                self.close()
                raise VideoError(self._truncated_message(self._next, self._next))
            self._next += 1
        ok, frame = cap.read()
        if not ok:
            self.close()  # the next read reopens: frames before this one stay readable
            raise VideoError(f"{self.path}: frame {index} cannot be decoded (the last frame that decodes is "
                             f"{limit - 1}; the file may be corrupt)")
        self._next += 1
        return frame


class ImageFolderSource(FrameSource):
    """One image per frame (*.jpg|jpeg|png in natural order), read by index."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_dir():
            raise VideoError(f"{self.path}: no such image folder")
        self.files = list_images(self.path)
        if not self.files:
            raise VideoError(f"{self.path}: no images (*.jpg, *.jpeg, *.png) in the folder")
        self._size: tuple[int, int] | None = None

    @property
    def num_frames(self) -> int:
        return len(self.files)

    @property
    def size(self) -> tuple[int, int]:
        if self._size is None:
            image = self._load(0, "bgr")
            self._size = (image.shape[1], image.shape[0])
        return self._size

    def _load(self, index: int, channels: str = "rgb") -> np.ndarray:
        path = self.files[index]
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise VideoError(f"{path}: cannot read the image (frame {index} of {self.path})")
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if channels == "rgb" else image

    def read(self, frame_indices: Iterable[int], channels: str = "rgb") -> list[np.ndarray]:
        indices = self._check_indices(frame_indices, channels)
        out = []
        for i in indices:
            if i >= len(self.files):
                raise VideoError(f"{self.path}: frame {i} does not exist: the folder has {len(self.files)} images, "
                                 f"the last frame is {len(self.files) - 1}")
            image = self._load(i, channels)
            size = (image.shape[1], image.shape[0])
            if size != self.size:
                raise VideoError(f"{self.files[i]}: image is {size[0]}x{size[1]}, the folder's first is "
                                 f"{self.size[0]}x{self.size[1]}")
            out.append(image)
        return out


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
    counts = {name: count_frames(path) for name, path in items}
    shortest, longest = min(counts.values()), max(counts.values())
    if shortest < longest:
        short = [f"{name} ({n} frames)" for name, n in counts.items() if n < longest]
        logger.warning("videos differ in length: %s shorter than the others (%d frames); the session is "
                       "limited to %d frames", ", ".join(short), longest, shortest)
    return shortest

"""Frames of one camera: a video file (decoded with PyAV, FFmpeg's libraries) or an image folder
(`images/<camera>/`).

* `count_frames(path)`: frames that actually decode. They are counted from the container's packets,
  checked by decoding the last one, and by a full decode when that fails (a file cut short while
  recording keeps its header, which still claims every frame).
* `open_frames(path)` -> `FrameSource`: `read(frame_indices)` gives RGB uint8 arrays, decoding
  sequentially and seeking only for a jump back or far ahead; frame k after a seek is frame k of a
  decode from the start (seeks go by timestamp and are checked); `size` is (width, height).
* `common_frame_count(videos)`: the frames every camera has (the shortest decides), with a
  warning naming the cameras that are shorter than the others; the cameras are counted in parallel
  threads (FFmpeg decodes without the GIL).

A video's frame index (its count, the frames' timestamps and key frames) is found once: it is kept
for the process, and in the cache (`$HARVEST_CACHE/video-index/`, one small JSON file per video, keyed by
its resolved path, size and modification time), so a later run does not decode the video again to
count it (a video with one key frame is decoded whole to prove its last frame decodes).

A source adds the seconds it spends decoding and converting frames to `source.seconds`
({"decode": s, "convert": s}), for profiles.

Every failure is a `VideoError` (a `ValueError`) with a one-line message naming the file, and for a
truncated video the last frame that decodes; the frames before it stay readable.
"""
from __future__ import annotations

import atexit
import hashlib
import itertools
import json
import logging
import os
import re
import threading
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import av
import cv2
import numpy as np

from harvest_tasks.errors import HarvestError
from harvest_tasks.heatmaps.models.cache import cache_root
from harvest_tasks.store.atomic import atomic_write_bytes
from harvest_tasks.threads import available_cores

logger = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
# Decoding forward is cheaper than seeking (which decodes from the previous key frame) up to about this far.
MAX_FORWARD_GRAB = 48
# Key frames tried, nearest first, before a seek falls back to decoding from the start.
SEEK_TRIES = 3

__all__ = ["IMAGE_SUFFIXES", "VideoError", "FrameSource", "VideoSource", "ImageFolderSource",
           "open_frames", "count_frames", "common_frame_count", "list_images"]


class VideoError(HarvestError):
    """A video or image folder that cannot be read (as far as needed); the message names the file."""


def _natural_key(name: str) -> list:
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def list_images(folder: str | os.PathLike) -> list[Path]:
    """The frames of an image folder: *.jpg|jpeg|png, in natural order (frame2 before frame10)."""
    folder = Path(folder)
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    return sorted(files, key=lambda p: _natural_key(p.name))


def _why_unopenable(path: Path) -> str:
    """A hint for a file FFmpeg cannot open at all."""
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
        return "an MP4 that FFmpeg cannot decode (unsupported codec or corrupt file)"
    return "not a video file FFmpeg can decode"


class FrameSource:
    """Frames of one camera. Subclasses: `VideoSource`, `ImageFolderSource`."""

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


@dataclass(frozen=True)
class _FrameIndex:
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


class _IndexMismatch(Exception):
    """A decoded frame's timestamp is not the one the packet index promised."""


# process-wide memo of frame indexes: (path, size, mtime) -> _FrameIndex
_INDEXES: dict[tuple[str, int, int], _FrameIndex] = {}
INDEX_FILE_VERSION = 1


def _index_file(key: tuple[str, int, int]) -> Path:
    return cache_root() / "video-index" / (hashlib.sha256(json.dumps(list(key)).encode()).hexdigest()[:32] + ".json")


def _load_index(key: tuple[str, int, int]) -> _FrameIndex | None:
    """The cached index of the video `key` names; None when there is none, or none that reads back."""
    try:
        data = json.loads(_index_file(key).read_text())
        if data.get("version") != INDEX_FILE_VERSION or data.get("video") != list(key):
            return None
        pts = None if data["pts"] is None else np.asarray(data["pts"], np.int64)
        index = _FrameIndex(int(data["count"]), pts, np.asarray(data["keyframes"], np.int64),
                            bool(data["from_packets"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return index if pts is None or len(pts) == index.count else None


def _save_index(key: tuple[str, int, int], index: _FrameIndex) -> None:
    data = {"version": INDEX_FILE_VERSION, "video": list(key), "count": index.count,
            "pts": None if index.pts is None else index.pts.tolist(), "keyframes": index.keyframes.tolist(),
            "from_packets": index.from_packets}
    try:
        atomic_write_bytes(_index_file(key), json.dumps(data).encode())
    except OSError as err:  # a read-only cache: the index is found again next time
        logger.debug("cannot cache the frame index of %s: %s", key[0], err)


# Open decoders of closed VideoSources, by video (resolved path, size, mtime), oldest first: the
# next source of the same video continues where the last one stopped, without a seek. The heatmap
# stage opens the videos again for every chunk, and a video with one key frame (the demo's) would
# otherwise be decoded from its start again for each of them.
_PARKED: dict[tuple[str, int, int], tuple[av.container.InputContainer, Iterator[av.VideoFrame], int]] = {}
_PARKED_LOCK = threading.Lock()
MAX_PARKED = 16


def _park(key: tuple[str, int, int], decoder) -> list[av.container.InputContainer]:
    """Park `decoder` (container, frame iterator, next frame index); the containers evicted."""
    with _PARKED_LOCK:
        evicted = [_PARKED.pop(key)[0]] if key in _PARKED else []
        _PARKED[key] = decoder
        while len(_PARKED) > MAX_PARKED:
            evicted.append(_PARKED.pop(next(iter(_PARKED)))[0])
    return evicted


def _unpark(key: tuple[str, int, int]):
    with _PARKED_LOCK:
        return _PARKED.pop(key, None)


@atexit.register
def _close_parked() -> None:
    with _PARKED_LOCK:
        decoders = list(_PARKED.values())
        _PARKED.clear()
    for container, _, _ in decoders:
        container.close()


def _open_container(path: Path) -> av.container.InputContainer:
    try:
        container = av.open(str(path))
    except (av.FFmpegError, OSError):
        raise VideoError(f"{path}: cannot open video: {_why_unopenable(path)}") from None
    if not container.streams.video:
        container.close()
        raise VideoError(f"{path}: cannot open video: the file has no video stream")
    return container


def _decode(container: av.container.InputContainer, stream: av.VideoStream) -> Iterator[av.VideoFrame]:
    """The frames in presentation order from the container's position; ends at the first packet that
    cannot be read or decoded, after the frames the decoder still holds."""
    try:
        for packet in container.demux(stream):
            if packet.is_corrupt:  # cut short with the file: its frame would be garbage
                continue
            yield from packet.decode()
    except av.FFmpegError:
        try:
            yield from stream.codec_context.decode(None)
        except av.FFmpegError:
            pass


class VideoSource(FrameSource):
    """A video file decoded with PyAV (FFmpeg's libraries).

    Frame k is the k-th frame of a decode from the start. Reading decodes forward; a jump back or far
    ahead seeks by timestamp to the key frame before frame k and decodes forward to the frame that has
    frame k's timestamp, so a read after a seek gives the pixels a sequential decode gives. (OpenCV's
    CAP_PROP_POS_FRAMES seek read other frames, or none, in MPEG-TS files and in recordings with
    dropped frames: it turns a frame number into a time.)
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_file():
            raise VideoError(f"{self.path}: no such video file")
        self.seconds = {"decode": 0.0, "convert": 0.0}
        self._container: av.container.InputContainer | None = None
        self._frames: Iterator[av.VideoFrame] | None = None
        self._next = 0  # index of the frame next(self._frames) returns
        stream = self._open()[1]
        self.header_frames = max(int(stream.frames or 0), 0)
        self.fps = float(stream.average_rate) if stream.average_rate else None
        self._num_frames: int | None = None
        width, height = stream.codec_context.width, stream.codec_context.height
        if width <= 0 or height <= 0:
            frame = next(self._frames, None)
            self._discard()
            if frame is None:
                raise VideoError(f"{self.path}: no frame decodes ({_why_unopenable(self.path)})")
            width, height = frame.width, frame.height
        self._size = (width, height)

    def _open(self, fresh: bool = False) -> tuple[av.container.InputContainer, av.VideoStream]:
        """The open container; a parked decoder of this video continues where it stopped unless
        `fresh` (a decode from the start)."""
        if self._container is None:
            parked = None if fresh else _unpark(self._memo_key())
            if parked is not None:
                self._container, self._frames, self._next = parked
            else:
                container = self._container = _open_container(self.path)
                self._frames, self._next = _decode(container, container.streams.video[0]), 0
        return self._container, self._container.streams.video[0]

    def close(self) -> None:
        """Done with the video for now: an open decoder is parked (see _PARKED) for the next source
        of the same file to continue from."""
        if self._container is None or self._frames is None:
            self._discard()
            return
        evicted = _park(self._memo_key(), (self._container, self._frames, self._next))
        self._container = self._frames = None
        for container in evicted:
            container.close()

    def _discard(self) -> None:
        if self._container is not None:
            self._frames = None
            self._container.close()
            self._container = None

    @property
    def size(self) -> tuple[int, int]:
        return self._size

    def _memo_key(self) -> tuple[str, int, int]:
        stat = self.path.stat()
        return (str(self.path.resolve()), stat.st_size, stat.st_mtime_ns)

    @property
    def num_frames(self) -> int:
        if self._num_frames is None:
            self._num_frames = self._index().count
            if self._num_frames == 0:
                raise VideoError(f"{self.path}: no frame decodes ({_why_unopenable(self.path)})")
        return self._num_frames

    def _index(self) -> _FrameIndex:
        key = self._memo_key()
        if key not in _INDEXES:
            index = _load_index(key)
            if index is None:
                index = self._index_from_packets()
                if index is not None:
                    _INDEXES[key] = index
                    if not self._decodes_last_frame(index):
                        index = None
                index = index or self._index_from_decoding()
                _save_index(key, index)
            _INDEXES[key] = index
            count = index.count
            if 0 < count < self.header_frames:
                logger.warning("%s: the header says %d frames but only %d decode (file truncated?); "
                               "using frames 0..%d", self.path, self.header_frames, count, count - 1)
        return _INDEXES[key]

    def _rebuild_index(self) -> _FrameIndex:
        self._discard()
        key = self._memo_key()
        index = _INDEXES[key] = self._index_from_decoding()
        _save_index(key, index)
        self._num_frames = index.count
        return index

    def _index_from_packets(self) -> _FrameIndex | None:
        """The frames' timestamps from the packets alone, the ones before the first frame that decodes
        left out; None when a packet has no timestamp or two share one (decode them all instead)."""
        pts, keyframes = [], []
        with _open_container(self.path) as container:
            try:
                for packet in container.demux(container.streams.video[0]):
                    if packet.size == 0 or packet.is_corrupt or packet.is_discard:
                        continue
                    if packet.pts is None:
                        return None
                    pts.append(packet.pts)
                    if packet.is_keyframe:
                        keyframes.append(packet.pts)
            except av.FFmpegError:
                pass  # the packets before the unreadable one
        with _open_container(self.path) as container:
            first = next(_decode(container, container.streams.video[0]), None)
        pts, keyframes = np.sort(np.asarray(pts, np.int64)), np.sort(np.asarray(keyframes, np.int64))
        if first is None or first.pts is None or np.any(np.diff(pts) == 0) or first.pts not in pts:
            return None
        pts, keyframes = pts[pts >= first.pts], keyframes[keyframes >= first.pts]
        return _FrameIndex(len(pts), pts, keyframes, from_packets=True)

    def _index_from_decoding(self) -> _FrameIndex:
        """Every frame decoded from the start: the definition of frame k (slow, the last resort)."""
        pts, keyframes = [], []
        with _open_container(self.path) as container:
            for frame in _decode(container, container.streams.video[0]):
                pts.append(frame.pts)
                if frame.key_frame:
                    keyframes.append(frame.pts)
        count = len(pts)
        if None in pts or np.any(np.diff(np.asarray(pts, np.int64)) <= 0):
            return _FrameIndex(count, None, np.zeros(0, np.int64), from_packets=False)
        return _FrameIndex(count, np.asarray(pts, np.int64), np.asarray(keyframes, np.int64), from_packets=False)

    def _decodes_last_frame(self, index: _FrameIndex) -> bool:
        if index.count == 0:
            return False
        try:
            self._read_at(index.count - 1, index)
            return True
        except (VideoError, _IndexMismatch):
            return False
        finally:
            self._discard()

    def read(self, frame_indices: Iterable[int], channels: str = "rgb") -> list[np.ndarray]:
        indices = self._check_indices(frame_indices, channels)
        if not indices:
            return []
        frames: dict[int, np.ndarray] = {}
        for i in sorted(set(indices)):
            limit = self.num_frames
            if i >= limit:
                raise VideoError(self._truncated_message(i, limit))
            started = time.perf_counter()
            try:
                frame = self._read_at(i, self._index())
            except _IndexMismatch:
                index = self._rebuild_index()
                if i >= index.count:
                    raise VideoError(self._truncated_message(i, index.count)) from None
                frame = self._read_at(i, index)
            decoded = time.perf_counter()
            frames[i] = frame.to_ndarray(format="rgb24" if channels == "rgb" else "bgr24")
            self.seconds["decode"] += decoded - started
            self.seconds["convert"] += time.perf_counter() - decoded
        return [frames[i] for i in indices]

    def _truncated_message(self, index: int, limit: int) -> str:
        cut = f" of {self.header_frames} in its header (truncated or corrupt)" if self.header_frames > limit else ""
        return (f"{self.path}: frame {index} cannot be decoded: the video has {limit} decodable frames{cut}, "
                f"the last decodable frame is {limit - 1}")

    def _read_at(self, index: int, frame_index: _FrameIndex) -> av.VideoFrame:
        self._open()
        if index < self._next or index > self._next + MAX_FORWARD_GRAB:
            self._seek(index, frame_index)
        while True:
            frame = next(self._frames, None)
            if frame is None:
                self._discard()  # the next read reopens: frames before this one stay readable
                raise VideoError(f"{self.path}: frame {self._next} cannot be decoded (the last frame that "
                                 f"decodes is {frame_index.count - 1}; the file may be corrupt)")
            expected = None if frame_index.pts is None else frame_index.pts[self._next]
            if expected is not None and frame.pts != expected:
                self._discard()
                if frame_index.from_packets:
                    raise _IndexMismatch()
                raise VideoError(f"{self.path}: frame {self._next} decodes with timestamp {frame.pts}, not "
                                 f"{expected} as in a decode from the start (the file may be corrupt)")
            self._next += 1
            if self._next > index:
                return frame

    def _seek(self, index: int, frame_index: _FrameIndex) -> None:
        """Position the decoder so that its next frame is frame `index`: from one of the nearest key
        frames before it whose decode starts with that key frame, else from the start."""
        container, stream = self._open()
        if frame_index.pts is not None:
            target = frame_index.pts[index]
            starts = frame_index.keyframes[frame_index.keyframes <= target][::-1][:SEEK_TRIES]
            for start in starts:
                self._frames = None
                try:
                    container.seek(int(start), stream=stream)  # to the key frame at or before `start`
                except av.FFmpegError:
                    continue
                frames = _decode(container, stream)
                first = next(frames, None)
                # an open GOP's key frame comes after frames that need the GOP before it: start earlier
                if first is None or not first.key_frame or first.pts is None or first.pts > target:
                    continue
                k = int(np.searchsorted(frame_index.pts, first.pts))
                if k < frame_index.count and frame_index.pts[k] == first.pts:
                    self._frames, self._next = itertools.chain([first], frames), k
                    return
        self._discard()
        self._open(fresh=True)


class ImageFolderSource(FrameSource):
    """One image per frame (*.jpg|jpeg|png in natural order), read by index."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if not self.path.is_dir():
            raise VideoError(f"{self.path}: no such image folder")
        self.files = list_images(self.path)
        self.seconds = {"decode": 0.0, "convert": 0.0}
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
        started = time.perf_counter()
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        decoded = time.perf_counter()
        self.seconds["decode"] += decoded - started
        if image is None:
            raise VideoError(f"{path}: cannot read the image (frame {index} of {self.path})")
        if channels == "rgb":
            image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
            self.seconds["convert"] += time.perf_counter() - decoded
        return image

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
    # a video whose packets do not prove its last frame is decoded up to it (often the whole file)
    with ThreadPoolExecutor(max_workers=min(len(items), available_cores())) as pool:
        counts = dict(zip([name for name, _ in items], pool.map(count_frames, [path for _, path in items])))
    shortest, longest = min(counts.values()), max(counts.values())
    if shortest < longest:
        short = [f"{name} ({n} frames)" for name, n in counts.items() if n < longest]
        logger.warning("videos differ in length: %s shorter than the others (%d frames); the session is "
                       "limited to %d frames", ", ".join(short), longest, shortest)
    return shortest

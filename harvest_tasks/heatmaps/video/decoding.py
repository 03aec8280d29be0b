"""Video files as a camera's frames, decoded with PyAV (FFmpeg's libraries): `VideoSource`.

* Counting: the frames that actually decode. They are counted from the container's packets,
  checked by decoding the last one, and by a full decode when that fails (a file cut short while
  recording keeps its header, which still claims every frame). A video with one key frame is
  decoded whole to prove its last frame decodes. The index found is kept (`frame_index`).
* Reading: `read(frame_indices)` decodes sequentially and seeks only for a jump back or far
  ahead; frame k after a seek is frame k of a decode from the start (seeks go by timestamp and
  are checked). A closed source parks its decoder (`decoder_pool`) for the next source of the
  same video to continue from.
"""
from __future__ import annotations

import itertools
import logging
import os
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

import av
import numpy as np

from harvest_tasks.heatmaps.video.decoder_pool import park, unpark
from harvest_tasks.heatmaps.video.frame_index import (
    FrameIndex,
    IndexMismatch,
    load_index,
    memoise_index,
    memoised_index,
    save_index,
)
from harvest_tasks.heatmaps.video.frame_source import FrameSource, VideoError

logger = logging.getLogger(__name__)

# Decoding forward is cheaper than seeking (which decodes from the previous key frame) up to about this far.
MAX_FORWARD_GRAB = 48
# Key frames tried, nearest first, before a seek falls back to decoding from the start.
SEEK_TRIES = 3

__all__ = ["MAX_FORWARD_GRAB", "SEEK_TRIES", "VideoSource"]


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
            parked = None if fresh else unpark(self._memo_key())
            if parked is not None:
                self._container, self._frames, self._next = parked
            else:
                container = self._container = _open_container(self.path)
                self._frames, self._next = _decode(container, container.streams.video[0]), 0
        return self._container, self._container.streams.video[0]

    def close(self) -> None:
        """Done with the video for now: an open decoder is parked (`decoder_pool`) for the next source
        of the same file to continue from."""
        if self._container is None or self._frames is None:
            self._discard()
            return
        evicted = park(self._memo_key(), (self._container, self._frames, self._next))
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

    def _index(self) -> FrameIndex:
        key = self._memo_key()
        index = memoised_index(key)
        if index is None:
            index = load_index(key)
            if index is None:
                index = self._index_from_packets()
                if index is not None:
                    memoise_index(key, index)
                    if not self._decodes_last_frame(index):
                        index = None
                index = index or self._index_from_decoding()
                save_index(key, index)
            memoise_index(key, index)
            count = index.count
            if 0 < count < self.header_frames:
                logger.warning("%s: the header says %d frames but only %d decode (file truncated?); "
                               "using frames 0..%d", self.path, self.header_frames, count, count - 1)
        return index

    def _rebuild_index(self) -> FrameIndex:
        self._discard()
        key = self._memo_key()
        index = self._index_from_decoding()
        memoise_index(key, index)
        save_index(key, index)
        self._num_frames = index.count
        return index

    def _index_from_packets(self) -> FrameIndex | None:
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
        return FrameIndex(len(pts), pts, keyframes, from_packets=True)

    def _index_from_decoding(self) -> FrameIndex:
        """Every frame decoded from the start: the definition of frame k (slow, the last resort)."""
        pts, keyframes = [], []
        with _open_container(self.path) as container:
            for frame in _decode(container, container.streams.video[0]):
                pts.append(frame.pts)
                if frame.key_frame:
                    keyframes.append(frame.pts)
        count = len(pts)
        if None in pts or np.any(np.diff(np.asarray(pts, np.int64)) <= 0):
            return FrameIndex(count, None, np.zeros(0, np.int64), from_packets=False)
        return FrameIndex(count, np.asarray(pts, np.int64), np.asarray(keyframes, np.int64), from_packets=False)

    def _decodes_last_frame(self, index: FrameIndex) -> bool:
        if index.count == 0:
            return False
        try:
            self._read_at(index.count - 1, index)
            return True
        except (VideoError, IndexMismatch):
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
            except IndexMismatch:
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

    def _read_at(self, index: int, frame_index: FrameIndex) -> av.VideoFrame:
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
                    raise IndexMismatch()
                raise VideoError(f"{self.path}: frame {self._next} decodes with timestamp {frame.pts}, not "
                                 f"{expected} as in a decode from the start (the file may be corrupt)")
            self._next += 1
            if self._next > index:
                return frame

    def _seek(self, index: int, frame_index: FrameIndex) -> None:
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

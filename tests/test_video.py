"""Frame counting and reading: the Pose2Sim demo video, truncated and broken copies, image folders."""

from __future__ import annotations

import logging
import shutil
import struct

import cv2
import numpy as np
import pytest

from harvest_tasks.heatmaps.models.cache import FetchError
from harvest_tasks.heatmaps.models.fetch import pull_demo_video
from harvest_tasks.heatmaps.video import (
    ImageFolderSource,
    VideoError,
    VideoSource,
    common_frame_count,
    count_frames,
    open_frames,
)


@pytest.fixture(scope="module")
def demo_video():
    try:
        return pull_demo_video("cam01")
    except FetchError as exc:
        pytest.skip(f"cannot download the pose2sim wheel: {exc}")


@pytest.fixture(scope="module")
def reference_frames(demo_video):
    """Every frame of cam01 as OpenCV decodes it sequentially (BGR)."""
    cap = cv2.VideoCapture(str(demo_video))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    cap.release()
    return frames


def _atoms(data, start, end):
    i = start
    while i < end:
        size, kind = struct.unpack(">I4s", data[i:i + 8])
        header = 8
        if size == 1:
            size, header = struct.unpack(">Q", data[i + 8:i + 16])[0], 16
        elif size == 0:
            size = end - i
        yield kind, i, size, header
        i += size


def faststart(data: bytes) -> bytes:
    """The same MP4 with its index (moov) moved before the media data, as `ffmpeg -movflags
    +faststart` writes it: a recording cut short then keeps its header."""
    top = list(_atoms(data, 0, len(data)))
    moov = next(a for a in top if a[0] == b"moov")
    mdat = next(a for a in top if a[0] == b"mdat")
    assert moov[1] > mdat[1], "already faststart"
    index = bytearray(data[moov[1]:moov[1] + moov[2]])
    shift = len(index)

    def fix(start, end):
        for kind, i, size, header in _atoms(index, start, end):
            if kind in (b"trak", b"mdia", b"minf", b"stbl"):
                fix(i + header, i + size)
            elif kind in (b"stco", b"co64"):
                width, fmt = (4, ">I") if kind == b"stco" else (8, ">Q")
                count = struct.unpack(">I", index[i + 12:i + 16])[0]
                for k in range(count):
                    o = i + 16 + width * k
                    index[o:o + width] = struct.pack(fmt, struct.unpack(fmt, index[o:o + width])[0] + shift)

    fix(8, len(index))
    out = bytearray()
    for kind, i, size, _ in top:
        if kind == b"moov":
            continue
        if kind == b"mdat":
            out += index
        out += data[i:i + size]
    return bytes(out)


def test_demo_video_count_size_and_frames(demo_video, reference_frames):
    assert count_frames(demo_video) == 100 == len(reference_frames)
    with open_frames(demo_video) as source:
        assert isinstance(source, VideoSource)
        assert source.size == (1080, 1920) and source.num_frames == 100
        frames = source.read([0, 1, 2, 50, 51, 99, 3])  # forward, a jump, and back
        for index, frame in zip([0, 1, 2, 50, 51, 99, 3], frames):
            assert frame.dtype == np.uint8 and frame.shape == (1920, 1080, 3)
            np.testing.assert_array_equal(frame, cv2.cvtColor(reference_frames[index], cv2.COLOR_BGR2RGB))
        with pytest.raises(VideoError, match=r"frame 100 cannot be decoded.*last decodable frame is 99"):
            source.read([100])


def test_truncated_video_keeps_its_first_frames(demo_video, reference_frames, tmp_path, caplog):
    whole = faststart(demo_video.read_bytes())
    complete = tmp_path / "complete.mp4"
    complete.write_bytes(whole)
    assert count_frames(complete) == 100
    cut = tmp_path / "cam01.mp4"
    cut.write_bytes(whole[: len(whole) // 2])
    cap = cv2.VideoCapture(str(cut))
    assert cap.get(cv2.CAP_PROP_FRAME_COUNT) == 100  # the header still claims every frame
    cap.release()

    with caplog.at_level(logging.WARNING, logger="harvest_tasks.heatmaps.video"):
        n = count_frames(cut)
    assert 10 < n < 100
    assert any("header says 100 frames" in r.getMessage() and str(cut) in r.getMessage() for r in caplog.records)
    source = open_frames(cut)
    last = source.read([n - 1])[0]
    np.testing.assert_array_equal(last, cv2.cvtColor(reference_frames[n - 1], cv2.COLOR_BGR2RGB))
    with pytest.raises(VideoError) as err:
        source.read([n - 2, n + 5])
    message = str(err.value)
    assert "\n" not in message and str(cut) in message and f"last decodable frame is {n - 1}" in message
    np.testing.assert_array_equal(source.read([5])[0], cv2.cvtColor(reference_frames[5], cv2.COLOR_BGR2RGB))

    # a session over this camera and complete ones is limited by it, with a warning naming it
    other = tmp_path / "cam02.mp4"
    shutil.copyfile(demo_video, other)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="harvest_tasks.heatmaps.video"):
        assert common_frame_count({"cam01": cut, "cam02": other}) == n
    assert any(f"cam01 ({n} frames)" in r.getMessage() and "limited to" in r.getMessage() for r in caplog.records)


def test_video_cut_before_its_index_is_a_clear_error(demo_video, tmp_path):
    data = demo_video.read_bytes()  # moov at the end: half a file has no index at all
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(VideoError, match=r"cut\.mp4: cannot open video: an MP4 without its index"):
        count_frames(cut)


def test_unreadable_files_name_themselves(tmp_path):
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(np.random.default_rng(0).bytes(50_000))
    with pytest.raises(VideoError, match=r"junk\.mp4: cannot open video"):
        open_frames(junk)
    empty = tmp_path / "empty.avi"
    empty.write_bytes(b"")
    with pytest.raises(VideoError, match=r"empty\.avi.*empty"):
        count_frames(empty)
    with pytest.raises(VideoError, match="no such video"):
        count_frames(tmp_path / "missing.mp4")
    assert issubclass(VideoError, ValueError)


def test_image_folder_source(reference_frames, tmp_path):
    folder = tmp_path / "images" / "cam01"
    folder.mkdir(parents=True)
    small = [cv2.resize(f, (108, 192)) for f in reference_frames[:12]]
    for i, frame in enumerate(small):  # frame_2 before frame_10: natural order
        cv2.imwrite(str(folder / f"frame_{i}.png"), frame)
    (folder / "notes.txt").write_text("not a frame")
    assert count_frames(folder) == 12
    source = open_frames(folder)
    assert isinstance(source, ImageFolderSource) and source.size == (108, 192)
    frames = source.read([10, 2, 11])
    for index, frame in zip([10, 2, 11], frames):
        np.testing.assert_array_equal(frame, cv2.cvtColor(small[index], cv2.COLOR_BGR2RGB))
    with pytest.raises(VideoError, match=r"frame 12 does not exist.*last frame is 11"):
        source.read([12])
    cv2.imwrite(str(folder / "frame_12.png"), small[0][:100])
    (folder / "frame_13.jpg").write_bytes(b"garbage")
    source = open_frames(folder)
    with pytest.raises(VideoError, match=r"frame_12\.png: image is 108x100"):
        source.read([12])
    with pytest.raises(VideoError, match=r"frame_13\.jpg: cannot read the image"):
        source.read([13])
    with pytest.raises(VideoError, match="no images"):
        open_frames(tmp_path / "images")

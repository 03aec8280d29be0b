"""Frame counting and reading: the Pose2Sim demo video, truncated and broken copies, image folders."""

from __future__ import annotations

import logging
import shutil
from fractions import Fraction

import av
import cv2
import numpy as np
import pytest
from av.video.frame import PictureType
from tests.conftest import faststart, skip_or_fail

from harvest_tasks.heatmaps.models.cache import FetchError
from harvest_tasks.heatmaps.models.fetch import pull_demo_video
from harvest_tasks.heatmaps.video.decoding import MAX_FORWARD_GRAB, VideoSource
from harvest_tasks.heatmaps.video.frame_source import VideoError
from harvest_tasks.heatmaps.video.image_folder import ImageFolderSource
from harvest_tasks.heatmaps.video.opening import common_frame_count, count_frames, open_frames
from harvest_tasks.session.demo import demo_files


@pytest.fixture(scope="module")
def demo_video():
    try:
        return pull_demo_video("cam01")
    except FetchError as exc:
        skip_or_fail(f"cannot download the pose2sim wheel: {exc}")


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


@pytest.mark.slow
def test_demo_video_count_size_and_frames(demo_video, reference_frames):
    assert count_frames(demo_video) == 100 == len(reference_frames)
    with open_frames(demo_video) as source:
        assert isinstance(source, VideoSource)
        assert source.size == (1080, 1920)
        assert source.num_frames == 100
        frames = source.read([0, 1, 2, 50, 51, 99, 3])  # forward, a jump, and back
        for index, frame in zip([0, 1, 2, 50, 51, 99, 3], frames):
            assert frame.dtype == np.uint8
            assert frame.shape == (1920, 1080, 3)
            np.testing.assert_array_equal(frame, cv2.cvtColor(reference_frames[index], cv2.COLOR_BGR2RGB))
        with pytest.raises(VideoError, match=r"frame 100 cannot be decoded.*last decodable frame is 99"):
            source.read([100])


@pytest.mark.slow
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
    assert "\n" not in message
    assert str(cut) in message
    assert f"last decodable frame is {n - 1}" in message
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


@pytest.mark.slow
def test_image_folder_source(reference_frames, tmp_path):
    folder = tmp_path / "images" / "cam01"
    folder.mkdir(parents=True)
    small = [cv2.resize(f, (108, 192)) for f in reference_frames[:12]]
    for i, frame in enumerate(small):  # frame_2 before frame_10: natural order
        cv2.imwrite(str(folder / f"frame_{i}.png"), frame)
    (folder / "notes.txt").write_text("not a frame")
    assert count_frames(folder) == 12
    source = open_frames(folder)
    assert isinstance(source, ImageFolderSource)
    assert source.size == (108, 192)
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


# Seeking: frame k read after a jump is frame k of a decode from the start. Each step of these orders
# jumps back or further ahead than MAX_FORWARD_GRAB, so every read but the first seeks. (OpenCV's
# CAP_PROP_POS_FRAMES seek, used before, read other frames or none in 4 of the 6 clips below: both
# MPEG-TS and both dropped-frames clips.)
DEMO_SEEKS = [99, 50, 3, 61, 26, 88, 41]
CLIP_SEEKS = [110, 57, 5, 62, 13, 91, 37]

# x264 settings: three B-frames between P-frames (b-adapt=0: always), in a pyramid, and either one
# GOP for the whole clip or short open GOPs (key frames that B-frames of the GOP before depend on),
# in the containers that seek differently; and short GOPs with dropped frames (timestamps that skip).
_B_FRAMES = "scenecut=0:bframes=3:b-adapt=0:b-pyramid=normal"
B_FRAME_CLIPS = {
    "long-gop.mp4": (f"keyint=300:min-keyint=300:{_B_FRAMES}", 0),
    "long-gop.ts": (f"keyint=300:min-keyint=300:{_B_FRAMES}", 0),
    "open-gop.mkv": (f"keyint=30:min-keyint=30:{_B_FRAMES}:open-gop=1", 0),
    "open-gop.ts": (f"keyint=30:min-keyint=30:{_B_FRAMES}:open-gop=1", 0),
    "dropped-frames.mp4": (f"keyint=30:min-keyint=30:{_B_FRAMES}", 10),
    "dropped-frames.mkv": (f"keyint=30:min-keyint=30:{_B_FRAMES}", 10),
}


def _all_seek(order: list[int]) -> bool:
    return all(b < a or b > a + MAX_FORWARD_GRAB for a, b in zip(order, order[1:]))


def _sequential_frames(path, wanted: set[int], block: int = 10) -> dict[int, np.ndarray]:
    """The wanted frames of one decode from the start (read block by block: no seek)."""
    with open_frames(path) as source:
        n = source.num_frames
        found = {}
        for start in range(0, n, block):
            for k, frame in zip(range(start, n), source.read(range(start, min(start + block, n)))):
                if k in wanted:
                    found[k] = frame
    return found


def _assert_seeks_give_sequential_frames(path, order: list[int]) -> None:
    sequential = _sequential_frames(path, set(order))
    with open_frames(path) as source:
        for k in order:
            np.testing.assert_array_equal(source.read([k])[0], sequential[k], err_msg=f"{path.name} frame {k}")


def _encode_clip(path, num_frames: int, x264_params: str, dropped_every: int = 0) -> None:
    """A 160x96 H.264 clip at 30 fps whose frames all differ (a sliding noise texture, a growing bar);
    with `dropped_every`, the timestamps skip a frame after every that many frames, as in a phone's
    recording that drops frames (variable frame rate)."""
    texture = np.random.default_rng(0).integers(0, 255, (192, 320, 3), dtype=np.uint8)
    tick = Fraction(1, 30_000)
    with av.open(str(path), "w") as out:
        stream = out.add_stream("libx264", rate=30)
        stream.width, stream.height, stream.pix_fmt = 160, 96, "yuv420p"
        stream.codec_context.time_base = tick
        stream.options = {"x264-params": x264_params}
        pts = 0
        for i in range(num_frames):
            y, x = (3 * i) % 96, (5 * i) % 160
            image = texture[y:y + 96, x:x + 160].copy()
            image[:6, :i + 1] = 255
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            frame.pts, frame.time_base = pts, tick
            pts += 2000 if dropped_every and (i + 1) % dropped_every == 0 else 1000
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


def _frame_types(path) -> tuple[list[PictureType], list[int]]:
    """Each frame's picture type in presentation order, and the indices of the key frames."""
    with av.open(str(path)) as container:
        frames = list(container.decode(video=0))
    return [f.pict_type for f in frames], [k for k, f in enumerate(frames) if f.key_frame]


@pytest.mark.model
def test_seek_orders_seek_at_every_step():
    assert _all_seek(DEMO_SEEKS)
    assert _all_seek(CLIP_SEEKS)


@pytest.mark.slow
@pytest.mark.model
@pytest.mark.parametrize("which", ["Demo_SinglePerson", "Demo_MultiPerson"])
def test_seek_on_the_demo_videos_gives_the_sequential_frames(which):
    try:
        videos = {c: p for c, p in demo_files(which).items() if c != "calibration"}
    except FetchError as exc:
        skip_or_fail(f"cannot download the pose2sim wheel: {exc}")
    with_b_frames = []
    for camera, path in sorted(videos.items()):
        types, keys = _frame_types(path)
        if PictureType.B in types:
            with_b_frames.append(camera)
        assert [k for k in DEMO_SEEKS if k not in keys], camera  # frames in the middle of a GOP
        _assert_seeks_give_sequential_frames(path, DEMO_SEEKS)
    assert with_b_frames


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(B_FRAME_CLIPS))
def test_seek_on_b_frame_clips_gives_the_sequential_frames(tmp_path, name):
    clip = tmp_path / name
    _encode_clip(clip, 120, *B_FRAME_CLIPS[name])
    types, keys = _frame_types(clip)
    assert len(types) == 120
    assert count_frames(clip) == 120
    assert types.count(PictureType.B) > 40
    assert len(keys) == (1 if name.startswith("long-gop") else 4), keys
    assert len([k for k in CLIP_SEEKS if k not in keys]) >= 6, keys  # in the middle of a GOP
    _assert_seeks_give_sequential_frames(clip, CLIP_SEEKS)


def test_the_frame_index_is_cached_for_later_processes(tmp_path, monkeypatch):
    import harvest_tasks.heatmaps.video.frame_index as frame_index

    monkeypatch.setenv("HARVEST_CACHE", str(tmp_path / "cache"))
    clip = tmp_path / "clip.mp4"
    _encode_clip(clip, 40, *B_FRAME_CLIPS["long-gop.mp4"])
    assert count_frames(clip) == 40
    assert len(list((tmp_path / "cache" / "video-index").glob("*.json"))) == 1
    first = open_frames(clip).read([0, 39])

    # a later process: nothing in memory, and no decode to count the frames
    monkeypatch.setattr(frame_index, "_INDEXES", {})
    monkeypatch.setattr(VideoSource, "_index_from_packets", lambda self: pytest.fail("indexed again"))
    assert count_frames(clip) == 40
    for a, b in zip(first, open_frames(clip).read([0, 39])):
        np.testing.assert_array_equal(a, b)

    # a changed file, or an index file that does not read back, is indexed again
    monkeypatch.undo()
    monkeypatch.setenv("HARVEST_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(frame_index, "_INDEXES", {})
    _encode_clip(clip, 30, *B_FRAME_CLIPS["long-gop.mp4"])
    assert count_frames(clip) == 30
    for index_file in (tmp_path / "cache" / "video-index").glob("*.json"):
        index_file.write_text("{not json")
    monkeypatch.setattr(frame_index, "_INDEXES", {})
    assert count_frames(clip) == 30


def test_a_closed_sources_decoder_is_continued_by_the_next_source_without_a_seek(tmp_path, monkeypatch):
    clip, reference = tmp_path / "one-key-frame.mp4", tmp_path / "reference.mp4"
    _encode_clip(clip, 60, *B_FRAME_CLIPS["long-gop.mp4"])
    shutil.copyfile(clip, reference)
    sequential = _sequential_frames(reference, set(range(60)))  # another file: its decoder is parked apart
    assert count_frames(clip) == 60  # indexed first (proving its last frame decodes is a seek of its own)
    seeks = []
    original_seek = VideoSource._seek
    monkeypatch.setattr(VideoSource, "_seek", lambda self, i, index: (seeks.append(i), original_seek(self, i, index)))
    for start in range(0, 60, 16):  # as the heatmap stage's chunk tasks read it, a new source each time
        source = open_frames(clip)
        frames = source.read(range(start, min(start + 16, 60)))
        source.close()
        for k, frame in zip(range(start, 60), frames):
            np.testing.assert_array_equal(frame, sequential[k], err_msg=f"frame {k}")
    assert seeks == []
    with open_frames(clip) as source:  # parked at the end: going back seeks, and reads the right frames
        np.testing.assert_array_equal(source.read([5])[0], sequential[5])
        np.testing.assert_array_equal(source.read([40])[0], sequential[40])
    assert seeks == [5]

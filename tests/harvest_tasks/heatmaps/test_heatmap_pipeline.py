"""The decode thread of heatmap inference: frames in order and unchanged, errors at their frame, a
clean stop; infer_heatmaps over image folders with a stand-in model and detector (fast, no download)."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from harvest_tasks.geometry.camera import random_rig
from harvest_tasks.heatmaps.inference import FramePrefetch, infer_heatmaps
from harvest_tasks.heatmaps.heatmap_model import HeatmapModel
from harvest_tasks.heatmaps.video.frame_source import VideoError
from harvest_tasks.heatmaps.video.opening import open_frames
from storage_schemas.configs import HeatmapConfig

SIZE = (48, 32)  # (width, height)
NUM_FRAMES = 9


def _brightness(camera: int, frame: int) -> int:
    return 10 + 20 * frame + 7 * camera


def _write_folders(root, cameras: int, frames: int, broken: tuple[int, int] | None = None):
    """One image folder per camera; frame f of camera c is uniform with `_brightness(c, f)` but for a
    few random pixels; `broken` = (camera, frame) holds garbage."""
    rng = np.random.default_rng(0)
    folders = []
    for c in range(cameras):
        folder = root / f"cam{c}"
        folder.mkdir()
        for f in range(frames):
            path = folder / f"frame_{f}.png"
            if broken == (c, f):
                path.write_bytes(b"not a png")
            else:
                image = np.full((SIZE[1], SIZE[0], 3), _brightness(c, f), np.uint8)
                image[rng.integers(0, SIZE[1], 5), rng.integers(0, SIZE[0], 5)] = rng.integers(0, 255, (5, 3))
                cv2.imwrite(str(path), image)
        folders.append(folder)
    return folders


def test_prefetch_gives_every_camera_s_frames_in_order_and_unchanged(tmp_path):
    folders = _write_folders(tmp_path, 3, NUM_FRAMES)
    sources = [open_frames(f) for f in folders]
    frames = list(range(2, NUM_FRAMES))
    with FramePrefetch(sources, ["a", "b", "c"], frames, depth=2) as prefetch:
        got = [prefetch.get(f) for f in frames]
    for f, images in zip(frames, got):
        assert len(images) == 3
        for source, image in zip(sources, images):
            np.testing.assert_array_equal(image, cv2.imread(str(source.files[f])))  # BGR, as read
    assert all(source.seconds["decode"] > 0 for source in sources)


def test_prefetch_raises_the_camera_s_error_at_the_frame_that_fails(tmp_path):
    folders = _write_folders(tmp_path, 2, NUM_FRAMES, broken=(1, 4))
    sources = [open_frames(f) for f in folders]
    with FramePrefetch(sources, ["left", "right"], range(NUM_FRAMES), depth=3) as prefetch:
        for f in range(4):
            prefetch.get(f)  # the frames before the broken one are delivered
        with pytest.raises(VideoError, match=r"^camera right: .*frame_4\.png: cannot read the image") as err:
            prefetch.get(4)
    assert "\n" not in str(err.value)


def test_prefetch_refuses_frames_out_of_order(tmp_path):
    sources = [open_frames(f) for f in _write_folders(tmp_path, 1, NUM_FRAMES)]
    with FramePrefetch(sources, ["a"], range(NUM_FRAMES), depth=2) as prefetch:
        with pytest.raises(RuntimeError, match="frame 3 asked, frame 0 decoded next"):
            prefetch.get(3)


def test_prefetch_stops_its_thread_when_left_early(tmp_path):
    sources = [open_frames(f) for f in _write_folders(tmp_path, 2, NUM_FRAMES)]
    before = threading.active_count()
    with FramePrefetch(sources, ["a", "b"], range(NUM_FRAMES), depth=1) as prefetch:
        prefetch.get(0)
        time.sleep(0.05)  # the thread is now blocked on the full queue
    assert not prefetch._thread.is_alive()
    assert threading.active_count() == before


class _MeanLogits(nn.Module):
    """Heatmap logits (B, 17, 64, 64) that are each crop's mean intensity: a model whose output
    depends on the pixels it is given."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.mean(dim=(1, 2, 3))[:, None, None, None].expand(-1, 17, 64, 64).clone()


def _infer(sources, frames, batch_size: int = 8):
    rig = random_rig(len(sources), size=SIZE, seed=0)
    model = HeatmapModel("mean", _MeanLogits(), device="cpu")
    no_detections = SimpleNamespace(detect=lambda image, **kwargs: [])
    stats: dict = {}
    heatmaps, rois, _ = infer_heatmaps(sources, rig, frames, model, None, HeatmapConfig(batch_size=batch_size),
                                       detector=no_detections, stats=stats)
    return heatmaps, rois, stats


def test_infer_heatmaps_sees_each_frame_s_pixels_and_reports_its_parts(tmp_path):
    folders = _write_folders(tmp_path, 2, NUM_FRAMES)
    sources = [open_frames(f) for f in folders]
    heatmaps, rois, stats = _infer(sources, range(1, 7))
    assert heatmaps.shape == (6, 2, 17, 64, 64)
    # wherever the crops are, they are nearly uniform with the frame's brightness: each frame's
    # heatmaps come from that frame's pixels, in every camera
    brightness = np.array([[_brightness(c, f) for c in range(2)] for f in range(1, 7)])
    expected = 1 / (1 + np.exp(-brightness / 255.0))
    np.testing.assert_allclose(heatmaps[:, :, 0].astype(np.float64).mean(axis=(-2, -1)), expected, atol=3e-3)
    assert {"decode_s", "convert_s", "detect_s", "track_s", "crop_s", "model_s", "decode_wait_s"} <= set(stats)
    assert stats["detector_runs"] > 0
    again, _, _ = _infer(sources, range(1, 7), batch_size=2)  # same sources reused: the thread is gone
    np.testing.assert_array_equal(again, heatmaps)


def test_infer_heatmaps_names_the_camera_of_a_frame_that_fails_midway(tmp_path):
    sources = [open_frames(f) for f in _write_folders(tmp_path, 2, NUM_FRAMES, broken=(0, 5))]
    with pytest.raises(VideoError, match=r"^camera cam01: .*cam0/frame_5\.png: cannot read the image"):
        _infer(sources, range(NUM_FRAMES))


class _GatedSource:
    """A frame source whose reads are recorded, the first one held until `gate` is set."""

    def __init__(self, source, reads: list, gate: threading.Event):
        self.source, self.reads, self.gate = source, reads, gate

    def read(self, frame_indices, channels: str = "rgb"):
        self.reads.append(list(frame_indices))
        self.gate.wait()
        return self.source.read(frame_indices, channels)


def test_prefetch_starts_no_read_while_paused(tmp_path):
    reads, gate = [], threading.Event()
    sources = [_GatedSource(open_frames(f), reads, gate) for f in _write_folders(tmp_path, 2, NUM_FRAMES)]
    with FramePrefetch(sources, ["a", "b"], range(NUM_FRAMES), depth=NUM_FRAMES) as prefetch:
        while not reads:  # the thread is in its first read, held at the gate
            time.sleep(0.01)
        with prefetch.paused():
            gate.set()
            time.sleep(0.2)  # time enough for the other reads, were they not held back
            assert reads == [[0]]
        images = [prefetch.get(f) for f in range(NUM_FRAMES)]  # every frame after the pause
    assert len(reads) == 2 * NUM_FRAMES
    assert [int(np.median(image[1])) for image in images] == [_brightness(1, f) for f in range(NUM_FRAMES)]


def test_one_prefetch_through_several_blocks_gives_what_each_block_gives_alone(tmp_path):
    """The evidence stage of a video runs one decoder thread through all its pending chunks: each chunk's
    inference from the shared prefetch equals a call with a prefetch of its own, the frames it
    skips are not decoded, and the shared thread ends with its `with`."""
    sources = [open_frames(f) for f in _write_folders(tmp_path, 2, NUM_FRAMES)]
    rig = random_rig(2, size=SIZE, seed=0)
    model = HeatmapModel("mean", _MeanLogits(), device="cpu")
    no_detections = SimpleNamespace(detect=lambda image, **kwargs: [])
    blocks = [range(0, 3), range(3, 5), range(7, 9)]  # frames 5 and 6: a chunk already done
    alone = [infer_heatmaps(sources, rig, b, model, None, HeatmapConfig(batch_size=4), detector=no_detections)
             for b in blocks]
    reads, gate = [], threading.Event()
    gate.set()
    recorded = [_GatedSource(source, reads, gate) for source in sources]
    with FramePrefetch(recorded, ["a", "b"], [f for b in blocks for f in b], depth=2) as prefetch:
        shared = [infer_heatmaps(sources, rig, b, model, None, HeatmapConfig(batch_size=4), detector=no_detections,
                                 prefetch=prefetch) for b in blocks]
        assert prefetch._thread.is_alive() or not any(prefetch._queue.queue)  # nothing left over
    assert not prefetch._thread.is_alive()
    assert sorted({f for read in reads for f in read}) == [0, 1, 2, 3, 4, 7, 8]
    for (heatmaps, rois, _), (again, again_rois, _) in zip(alone, shared):
        np.testing.assert_array_equal(again, heatmaps)
        np.testing.assert_array_equal(again_rois, rois)


def test_crops_in_passes_of_a_few_give_the_outputs_of_one_pass(monkeypatch):
    """HeatmapModel.heatmaps runs a CPU batch in passes of CPU_PASS_CROPS crops (faster there):
    every crop's scores equal those of the batch run in one pass, whatever the batch's length."""
    from harvest_tasks.heatmaps import heatmap_model
    from harvest_tasks.heatmaps.models.hourglass import StackedHourglass

    torch.manual_seed(0)
    model = HeatmapModel("hourglass", StackedHourglass(channels=16, stacks=1, depth=2).eval(), device="cpu")
    crops = torch.rand(7, 3, 256, 256)
    passes = model.heatmaps(crops)
    monkeypatch.setattr(heatmap_model, "CPU_PASS_CROPS", 64)
    whole = model.heatmaps(crops)
    assert passes.shape == whole.shape == (7, 17, 64, 64)
    torch.testing.assert_close(passes, whole, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(model.heatmaps(crops[5:6]), whole[5:6], rtol=1e-5, atol=1e-6)
    assert model.heatmaps(crops[:0]).shape == (0, 17, 64, 64)

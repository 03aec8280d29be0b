"""2D heatmaps of every view of a chunk of frames, with the subject tracked in 3D across the rig.

`infer_heatmaps` reads the frames of every camera, crops the subject (see `harvest_tasks.heatmaps.tracking`)
and runs the heatmap model on all views of several frames at once (a batch is C views x up to
`batch_size // C` frames). Its outputs follow docs/formats.md, Heatmap convention:

* heatmaps (F, C, J, H, W) float16, scores >= 0 (sigmoid of the logits);
* rois (F, C, 2, 3) float64, the image -> heatmap pixel affine of each crop.

The crops of a batch's frames come from the 3D pose at its start (extrapolated); a frame where a
view loses the subject ends the batch early, so the next frames are cropped from the new state.
Frames are read in order, so a background thread decodes them ahead (`FramePrefetch`, a bounded
queue of one batch) while the calling thread crops and tracks. It holds back while the model or the
detector runs: torch's OpenMP pool takes every core, and one more busy thread beside it stalls its
barriers (on 2 cores one detection took 0.2 to 1.2 s beside a decoding thread, 27 ms alone).
The returned `TrackerState` resumes tracking in the next chunk (the heatmaps stage rebuilds one
from the stored last frame instead, with `heatmap_triangulation.tracker_state_from_heatmaps`).
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager

import numpy as np
import torch

from harvest_tasks.geometry.camera import CameraGroup
from harvest_tasks.geometry.crops import crop_images, heatmap_affine
from harvest_tasks.heatmaps.heatmap_model import HeatmapModel
from harvest_tasks.heatmaps.tracker_state import TrackerState, TrackingParams
from harvest_tasks.heatmaps.tracking import Tracker
from harvest_tasks.heatmaps.video.frame_source import FrameSource, VideoError
from storage_schemas.configs import HeatmapConfig

__all__ = ["infer_heatmaps", "FramePrefetch"]

Progress = Callable[[int, int], None]


class FramePrefetch:
    """The frames of every camera, in the order of `frames`, decoded by one background thread at
    most `depth` multi-view frames ahead of the reader (OpenCV BGR: crops are converted, not whole
    frames).

    `get(f)` blocks until frame f is decoded (frames are asked in order, each once) and raises, at
    the frame that failed, the reader's error (a `VideoError` prefixed with the camera). Inside
    `with prefetch.paused():` no new frame starts decoding. Use it as a context manager: leaving it
    stops the thread, so the sources can be read again afterwards.
    """

    def __init__(self, sources: Sequence[FrameSource], cameras: Sequence[str], frames: Sequence[int], depth: int):
        self._sources, self._cameras, self._frames = list(sources), list(cameras), list(frames)
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, depth))
        self._stop = threading.Event()
        self._may_decode = threading.Event()
        self._may_decode.set()
        self.wait_s = 0.0  # time get() was blocked: the decoding the pipeline did not hide
        self._thread = threading.Thread(target=self._decode_all, name="harvest-decode", daemon=True)
        self._thread.start()

    def _put(self, item: tuple) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _decode_all(self) -> None:
        for frame in self._frames:
            images = []
            for camera, source in zip(self._cameras, self._sources):
                while not self._may_decode.wait(timeout=0.1):
                    if self._stop.is_set():
                        return
                try:
                    images.extend(source.read([frame], channels="bgr"))
                except BaseException as err:  # raised by get() in the reader's thread
                    self._put((frame, VideoError(f"camera {camera}: {err}") if isinstance(err, VideoError) else err))
                    return
            if not self._put((frame, images)):
                return

    @contextmanager
    def paused(self) -> Iterator[None]:
        """No frame starts decoding inside (one already being decoded finishes)."""
        self._may_decode.clear()
        try:
            yield
        finally:
            self._may_decode.set()

    def get(self, frame: int) -> list[np.ndarray]:
        """The (H, W, 3) uint8 BGR images of `frame`, one per camera."""
        self._may_decode.set()  # a pause that waits for a frame would never end
        started = time.perf_counter()
        decoded, images = self._queue.get()
        self.wait_s += time.perf_counter() - started
        if isinstance(images, BaseException):
            raise images
        if decoded != frame:
            raise RuntimeError(f"frame {frame} asked, frame {decoded} decoded next: frames are read in order")
        return images

    def close(self) -> None:
        self._stop.set()
        self._may_decode.set()
        self._thread.join()

    def __enter__(self) -> "FramePrefetch":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def infer_heatmaps(
    sources: Sequence[FrameSource],
    rig: CameraGroup,
    frames: range,
    model: HeatmapModel,
    tracker_state: TrackerState | None = None,
    config: HeatmapConfig = HeatmapConfig(),
    progress: Progress | None = None,
    *,
    params: TrackingParams | None = None,
    detector=None,
    stats: dict | None = None,
    prefetch: FramePrefetch | None = None,
    fps: float | None = None,
) -> tuple[np.ndarray, np.ndarray, TrackerState]:
    """Heatmaps (F, C, J, H, W) float16 and rois (F, C, 2, 3) float64 of `frames`, and the tracker state
    after the last frame.

    sources: one per camera, in the rig's order. tracker_state: None (bootstrap on the first frame)
    or a `TrackerState`. progress(done_frames, total_frames) is called after each
    batch. `stats`, when given, receives seconds spent: decoding and converting frames (in the
    decode thread; `decode_wait_s`: the part the calling thread waited for), the detector, the rest of
    tracking (triangulation, planning), cropping, in the model; and the tracker's counters
    (bootstraps, rejected jumps, ...).

    prefetch: a running `FramePrefetch` of these sources whose next frames are `frames` (it may
    hold more after them, and stays open): a caller running several blocks of frames one after the
    other keeps one decoder thread going across them, so the next block's first frames decode
    while this one's results are stored. None: one of its own, for `frames` alone.

    fps: the videos' frames per second (None: unknown), for the tracker's re-bootstraps: how far
    the subject can have moved since it was last tracked.
    """
    num_cameras = len(rig)
    if len(sources) != num_cameras:
        raise ValueError(f"{len(sources)} frame sources for {num_cameras} cameras ({rig.names})")
    frames = list(frames)
    if frames:
        for camera, source in zip(rig.names, sources):
            if max(frames) >= source.num_frames or min(frames) < 0:
                raise VideoError(f"camera {camera}: frames {min(frames)}..{max(frames)} asked, {source.path} has "
                                 f"{source.num_frames} readable frames (0..{source.num_frames - 1})")
    state = TrackerState.coerce(tracker_state, num_cameras)
    tracker = Tracker(rig, model, [s.size for s in sources], config.crop_margin, params, detector, images_bgr=True,
                      fps=fps)
    size, hm, joints = model.input_size, model.heatmap_size, model.num_joints
    heatmaps = np.zeros((len(frames), num_cameras, joints, hm, hm), np.float16)
    rois = np.zeros((len(frames), num_cameras, 2, 3), np.float64)
    per_batch = max(1, config.batch_size // num_cameras)
    times = {"crop": 0.0, "model": 0.0, "track": 0.0}
    crops_run = 0
    decoded_before = [dict(source.seconds) for source in sources]
    cache: dict[int, list[np.ndarray]] = {}

    def images_of(block: list[int]) -> list[list[np.ndarray]]:
        for f in block:
            if f not in cache:
                cache[f] = prefetch.get(f)
        for f in [f for f in cache if f < block[0]]:
            del cache[f]
        return [cache[f] for f in block]

    own_prefetch = prefetch is None
    if own_prefetch:
        prefetch = FramePrefetch(sources, rig.names, frames, depth=per_batch)
    wait_before = prefetch.wait_s
    try:
        i = 0
        while i < len(frames):
            block = frames[i:i + per_batch]
            first = images_of(block[:1])[0]
            t = time.perf_counter()
            overrides: dict[int, object] = {}
            planned = None
            with prefetch.paused():  # the detector, and the model in a bootstrap
                if not state.tracking:
                    state, fallback = tracker.bootstrap(state, block[0], first)
                    if fallback is not None:
                        planned, block = [fallback], block[:1]
                else:
                    overrides = tracker.redetect(state, block[0], first)
                    if overrides:
                        block = block[:1]
            if planned is None:
                planned = tracker.plan(state, block)
                for c, roi in overrides.items():
                    planned[0][c] = roi
            times["track"] += time.perf_counter() - t
            images = images_of(block)

            t = time.perf_counter()
            flat_images = [img for per_frame in images for img in per_frame]
            flat_rois = [roi for per_frame in planned for roi in per_frame]
            crops = crop_images(flat_images, flat_rois, size, swap_red_blue=True)
            x = torch.from_numpy(crops).permute(0, 3, 1, 2).float().div_(255.0)
            affines = np.stack([heatmap_affine(r, hm, model.heatmap_offset) for r in flat_rois])
            times["crop"] += time.perf_counter() - t

            t = time.perf_counter()
            with prefetch.paused():
                out = model.heatmaps(x)
                # Contiguous and cast by torch: the output of channels-last crops is channels-last,
                # and numpy's strided float16 cast of it cost a quarter of the model's time.
                shape = (len(block), num_cameras, joints, hm, hm)
                scores = out.float().contiguous().cpu().numpy().reshape(shape)
                scores16 = out.half().contiguous().cpu().numpy().reshape(shape)
            times["model"] += time.perf_counter() - t
            crops_run += len(flat_rois)

            t = time.perf_counter()
            affines = affines.reshape(len(block), num_cameras, 2, 3)
            done = 0
            for n, f in enumerate(block):
                heatmaps[i + n] = scores16[n]
                rois[i + n] = affines[n]
                state, replan = tracker.update(state, f, scores[n], affines[n])
                done = n + 1
                if replan:
                    break
            times["track"] += time.perf_counter() - t
            i += done
            if progress is not None:
                progress(i, len(frames))
    finally:
        if own_prefetch:
            prefetch.close()
    detect = tracker.stats.get("detect_s", 0.0)
    times["track"] -= detect  # the detector runs inside bootstrap / redetect
    times["detect"] = detect
    for part in ("decode", "convert"):
        times[part] = sum(source.seconds[part] - before[part] for source, before in zip(sources, decoded_before))
    times["decode_wait"] = prefetch.wait_s - wait_before
    if stats is not None:
        stats.update({f"{k}_s": round(v, 4) for k, v in times.items()})
        stats.update({k: v for k, v in tracker.stats.items() if k != "detect_s"})
        stats["frames"] = len(frames)
        stats["crops"] = crops_run  # through the model in the main loop (batches cut short included)
    return heatmaps, rois, state

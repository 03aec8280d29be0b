"""2D heatmaps of every view of a chunk of frames, with the subject tracked in 3D across the rig.

`infer_heatmaps` reads the frames of every camera, crops the subject (see `harvest_tasks.heatmaps.tracking`)
and runs the heatmap model on all views of several frames at once (a batch is C views x up to
`batch_size // C` frames). Its outputs follow docs/formats.md, Heatmap convention:

* heatmaps (F, C, J, H, W) float16, scores >= 0 (sigmoid of the logits);
* rois (F, C, 2, 3) float64, the image -> heatmap pixel affine of each crop.

The crops of a batch's frames come from the 3D pose at its start (extrapolated); a frame where a
view loses the subject ends the batch early, so the next frames are cropped from the new state.
The returned `TrackerState` resumes tracking in the next chunk (`state.to_dict()` is JSON for the
store; `tracker_state_from_heatmaps` rebuilds one from the stored last frame instead).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from harvest_tasks.geometry.camera import CameraGroup
from harvest_tasks.geometry.crops import heatmap_affine
from harvest_tasks.heatmaps.registry import HeatmapModel
from harvest_tasks.heatmaps.tracking import (
    Tracker,
    TrackerState,
    TrackingParams,
    crop_images,
    tracker_state_from_heatmaps,
)
from harvest_tasks.heatmaps.video import FrameSource, VideoError
from storage_schemas.configs import HeatmapConfig

__all__ = ["infer_heatmaps", "tracker_state_from_heatmaps", "triangulation_summary", "TriangulationSummary",
           "TrackerState", "TrackingParams"]

Progress = Callable[[int, int], None]


def infer_heatmaps(
    sources: Sequence[FrameSource],
    rig: CameraGroup,
    frames: range,
    model: HeatmapModel,
    tracker_state: TrackerState | Mapping | None = None,
    config: HeatmapConfig = HeatmapConfig(),
    progress: Progress | None = None,
    *,
    params: TrackingParams | None = None,
    detector=None,
    stats: dict | None = None,
) -> tuple[np.ndarray, np.ndarray, TrackerState]:
    """Heatmaps (F, C, J, H, W) float16 and rois (F, C, 2, 3) float64 of `frames`, and the tracker state
    after the last frame.

    sources: one per camera, in the rig's order. tracker_state: None (bootstrap on the first frame),
    a `TrackerState` or its `to_dict()`. progress(done_frames, total_frames) is called after each
    batch. `stats`, when given, receives seconds spent decoding / cropping / in the model / tracking
    (detector, triangulation) and the tracker's counters (bootstraps, rejected jumps, ...).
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
    tracker = Tracker(rig, model, [s.size for s in sources], config.crop_margin, params, detector, images_bgr=True)
    size, hm, joints = model.input_size, model.heatmap_size, model.num_joints
    heatmaps = np.zeros((len(frames), num_cameras, joints, hm, hm), np.float16)
    rois = np.zeros((len(frames), num_cameras, 2, 3), np.float64)
    per_batch = max(1, config.batch_size // num_cameras)
    times = {"decode": 0.0, "crop": 0.0, "model": 0.0, "track": 0.0}
    crops_run = 0
    cache: dict[int, list[np.ndarray]] = {}

    def read(camera: str, source: FrameSource, missing: list[int]) -> list[np.ndarray]:
        try:
            return source.read(missing, channels="bgr")  # crops are converted, not whole frames
        except VideoError as err:
            raise VideoError(f"camera {camera}: {err}") from None

    def images_of(block: list[int]) -> list[list[np.ndarray]]:
        missing = [f for f in block if f not in cache]
        if missing:
            t = time.perf_counter()
            # one thread per camera: FFmpeg (PyAV) decodes and converts without the GIL
            per_camera = list(pool.map(read, rig.names, sources, [missing] * num_cameras))
            for n, f in enumerate(missing):
                cache[f] = [images[n] for images in per_camera]
            times["decode"] += time.perf_counter() - t
        for f in [f for f in cache if f < block[0]]:
            del cache[f]
        return [cache[f] for f in block]

    with ThreadPoolExecutor(max_workers=max(1, min(num_cameras, os.cpu_count() or 1))) as pool:
        i = 0
        while i < len(frames):
            block = frames[i:i + per_batch]
            first = images_of(block[:1])[0]
            t = time.perf_counter()
            overrides: dict[int, object] = {}
            planned = None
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
            scores = model.heatmaps(x)
            out16 = scores.half().cpu().numpy().reshape(len(block), num_cameras, joints, hm, hm)
            out = scores.float().cpu().numpy().reshape(len(block), num_cameras, joints, hm, hm)
            times["model"] += time.perf_counter() - t
            crops_run += len(flat_rois)

            t = time.perf_counter()
            affines = affines.reshape(len(block), num_cameras, 2, 3)
            done = 0
            for n, f in enumerate(block):
                heatmaps[i + n] = out16[n]
                rois[i + n] = affines[n]
                state, replan = tracker.update(state, f, out[n], affines[n])
                done = n + 1
                if replan:
                    break
            times["track"] += time.perf_counter() - t
            i += done
            if progress is not None:
                progress(i, len(frames))
    if stats is not None:
        stats.update({f"{k}_s": round(v, 4) for k, v in times.items()})
        stats.update(tracker.stats)
        stats["frames"] = len(frames)
        stats["crops"] = crops_run  # through the model in the main loop (batches cut short included)
    return heatmaps, rois, state


@dataclass
class TriangulationSummary:
    """Per-frame robust triangulation of harvested heatmap peaks: a check of heatmaps and ROIs."""

    points3d: np.ndarray  # (F, J, 3), NaN where not triangulated
    inliers: np.ndarray  # (F, C, J) bool
    reprojection_px: np.ndarray  # (F, C, J) pixel distance of each inlier peak to its reprojection, NaN elsewhere
    in_crop: np.ndarray  # (F, C) share of the frame's triangulated joints projecting inside view c's heatmap
    centre: np.ndarray  # (F, 3) median over joints

    @property
    def joints_per_frame(self) -> np.ndarray:
        return np.isfinite(self.points3d).all(-1).sum(-1)

    @property
    def median_reprojection_px(self) -> float:
        return float(np.nanmedian(self.reprojection_px))

    @property
    def centre_steps(self) -> np.ndarray:
        """(F - 1,) distance between consecutive frames' centres."""
        return np.linalg.norm(np.diff(self.centre, axis=0), axis=-1)

    def figures(self) -> dict[str, float]:
        steps = self.centre_steps
        extent = np.nanmax(self.points3d, axis=1) - np.nanmin(self.points3d, axis=1)
        return {
            "reprojection_median_px": round(self.median_reprojection_px, 2),
            "reprojection_p90_px": round(float(np.nanpercentile(self.reprojection_px, 90)), 2),
            "joints_per_frame_min": int(self.joints_per_frame.min()),
            "inlier_share": round(float(self.inliers.mean()), 3),
            "in_crop_min": round(float(self.in_crop.min()), 3),
            "centre_step_max": round(float(np.nanmax(steps)), 4) if len(steps) else 0.0,
            "body_extent_max": [round(float(v), 3) for v in np.nanmax(extent, axis=0)],
        }


def triangulation_summary(rig: CameraGroup, heatmaps: np.ndarray, rois: np.ndarray,
                          params: TrackingParams | None = None) -> TriangulationSummary:
    """Triangulate every frame's peaks of heatmaps (F, C, J, H, W) / rois (F, C, 2, 3)."""
    from harvest_tasks.fusion.peaks import apply_affine
    from harvest_tasks.heatmaps.tracking import triangulate_heatmaps

    params = params or TrackingParams()
    num_frames, num_cameras, num_joints, height, width = heatmaps.shape
    points = np.full((num_frames, num_joints, 3), np.nan)
    inliers = np.zeros((num_frames, num_cameras, num_joints), bool)
    errors = np.full((num_frames, num_cameras, num_joints), np.nan)
    in_crop = np.zeros((num_frames, num_cameras))
    for f in range(num_frames):
        estimate = triangulate_heatmaps(rig, np.asarray(heatmaps[f], np.float32), rois[f], params)
        found = np.isfinite(estimate.points3d).all(-1)
        points[f], inliers[f] = estimate.points3d, estimate.inliers
        projected = rig.project(np.nan_to_num(estimate.points3d))
        distance = np.linalg.norm(projected - estimate.pixels, axis=-1)
        errors[f] = np.where(estimate.inliers, distance, np.nan)
        uv = apply_affine(np.asarray(rois[f])[:, None], projected)  # (C, J, 2)
        inside = (uv >= -0.5).all(-1) & (uv[..., 0] <= width - 0.5) & (uv[..., 1] <= height - 0.5)
        in_crop[f] = (inside & found[None]).sum(-1) / max(int(found.sum()), 1)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            centre = np.nanmedian(points, axis=1)
    return TriangulationSummary(points, inliers, errors, in_crop, centre)

"""Checks of a round without ground truth.

* Leave-one-camera-out (LOCO): for each camera h, the round is harvested again from the other
  cameras only (fusion and exact PS via `harvest_tasks.ps.frame.harvest_frame` on the stored
  heatmaps, ROIs and cubes, with the stored limb lengths), the new means are projected into h and
  compared with h's own heatmap peaks (the store's `peaks`). The median pixel distance says how
  well the other views predict a view they never saw: an error that a view's own evidence cannot
  hide. The cube and the limb lengths were estimated with every camera, so they are not held out.
  Needs at least 3 cameras (2 left to fuse).
* Reprojection error and limb-length stability of the round itself: harvest_tasks.products.report.figures
  (`round_figures`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from pydantic import BaseModel

from harvest_tasks.device import default_device
from harvest_tasks.errors import HarvestError
from harvest_tasks.fusion.unaries import fusion_cameras
from harvest_tasks.products.report.figures import RoundData, RoundFigures, round_figures
from harvest_tasks.ps.frame import harvest_frame
from harvest_tasks.store.rounds import read_subject
from storage_schemas.configs import PipelineConfig

DEFAULT_MAX_FRAMES = 64


def _float(value) -> float | None:
    value = float(value)
    return value if np.isfinite(value) else None


def _median(values: np.ndarray) -> float | None:
    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values)]
    return float(np.median(values)) if values.size else None


class CameraLoco(BaseModel):
    camera: str
    median_px: float | None  # held-out camera: median over frames and joints of |projection - own peak|
    median_px_selected: float | None  # the same over the round's selected joints
    count: int  # (frame, joint) pairs compared
    in_sample_px: float | None  # the same camera's error for the full-rig harvest (it saw this view)


class LocoResult(BaseModel):
    cameras: list[CameraLoco]
    median_px: float | None  # pooled over every held-out camera
    median_px_selected: float | None
    frames: list[int]  # store frames evaluated
    min_score: float


def sample_frames(num_frames: int, max_frames: int | None) -> np.ndarray:
    """Evenly spaced store frames, at most `max_frames` (all when None)."""
    if max_frames is None or num_frames <= max_frames:
        return np.arange(num_frames)
    return np.unique(np.linspace(0, num_frames - 1, max_frames).round().astype(int))


def loco_means(data: RoundData, rig, held_out: str, frames: Sequence[int], config: PipelineConfig = PipelineConfig(),
               device: torch.device | None = None, progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """(len(frames), J, 3) means harvested from every camera but `held_out`."""
    if data.group is None or "heatmaps" not in data.group or data.rois is None:
        raise HarvestError(f"round {data.round_index} of {data.session_id} has no heatmaps or rois to harvest again")
    if "cubes" not in data.group or data.limb_lengths is None:
        raise HarvestError(f"round {data.round_index} of {data.session_id} has no cubes or limb lengths")
    device = default_device(device)
    others = [c for c in data.camera_names if c != held_out]
    index = [data.camera_names.index(c) for c in others]
    cameras = fusion_cameras(rig.subset(others), device)
    frames = np.asarray(frames, dtype=int)
    heatmaps = data.group["heatmaps"].get_orthogonal_selection((frames, np.asarray(index)))
    cubes = np.asarray(read_subject(data.group, "cubes", frames))
    rois = data.rois[frames][:, index]
    parents = data.skeleton.parents
    out = np.empty((len(frames), data.num_joints, 3))
    for i in range(len(frames)):
        result = harvest_frame(
            torch.as_tensor(heatmaps[i], device=device).float(),
            torch.as_tensor(rois[i], dtype=torch.float32, device=device),
            cameras, torch.as_tensor(cubes[i], dtype=torch.float32, device=device),
            parents, data.limb_lengths, config.fusion, config.ps,
        )
        out[i] = result.mean
        if progress is not None:
            progress(i + 1, len(frames))
    return out


def loco_errors(data: RoundData, rig, held_out: str, frames: Sequence[int], config: PipelineConfig = PipelineConfig(),
                min_score: float = 0.0, device: torch.device | None = None, progress=None) -> np.ndarray:
    """(len(frames), J) pixel distance in `held_out` between the other cameras' harvest projected
    into it and its own heatmap peaks; NaN where a mean is missing or behind the camera, or the
    peak's score is below `min_score`."""
    if data.peaks is None:
        raise HarvestError(f"round {data.round_index} of {data.session_id} has no heatmap peaks (run the cubes stage)")
    means = loco_means(data, rig, held_out, frames, config, device, progress)
    finite = np.isfinite(means).all(-1)
    pixels, depth = rig[held_out].project_with_depth(np.where(finite[..., None], means, 0.0))
    peaks = data.peaks[np.asarray(frames, dtype=int), data.camera_names.index(held_out)]  # (F', J, 3)
    error = np.linalg.norm(pixels - peaks[..., :2], axis=-1)
    bad = ~finite | (depth <= 0) | ~(peaks[..., 2] >= min_score)
    return np.where(bad, np.nan, error)


def leave_one_camera_out(data: RoundData, rig, config: PipelineConfig | None = None,
                         max_frames: int | None = DEFAULT_MAX_FRAMES, min_score: float = 0.0,
                         device: torch.device | None = None, figures: RoundFigures | None = None,
                         progress: Callable[[str, int, int], None] | None = None) -> LocoResult:
    """LOCO for every camera (see the module doc) over at most `max_frames` evenly spaced frames.
    `figures` (the round's own figures) give each camera's in-sample error; computed when None.
    progress(stage, done, total)."""
    if len(data.camera_names) < 3:
        raise HarvestError(f"leave-one-camera-out needs at least 3 cameras, session {data.session_id} has "
                         f"{len(data.camera_names)}")
    config = config or PipelineConfig()
    frames = sample_frames(data.num_frames, max_frames)
    figures = figures or round_figures(data, rig, min_score=min_score)
    selected = data.selected[frames]
    results, pooled, pooled_selected = [], [], []
    for camera in data.camera_names:
        report = (lambda d, t, camera=camera: progress(f"loco without {camera}", d, t)) if progress else None
        errors = loco_errors(data, rig, camera, frames, config, min_score, device, report)
        pooled.append(errors.ravel())
        pooled_selected.append(errors[selected])
        results.append(CameraLoco(
            camera=camera, median_px=_median(errors), median_px_selected=_median(errors[selected]),
            count=int(np.isfinite(errors).sum()),
            in_sample_px=_float(figures.reprojection_px_per_camera.get(camera, float("nan"))),
        ))
    return LocoResult(cameras=results, median_px=_median(np.concatenate(pooled)),
                      median_px_selected=_median(np.concatenate(pooled_selected)),
                      frames=[int(f) for f in frames], min_score=float(min_score))

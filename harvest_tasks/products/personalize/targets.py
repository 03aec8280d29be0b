"""Fine-tuning targets: where each joint is in each view's heatmap, and whether it counts.

* `ps-sel` (the paper): the round's selected 3D joints (PS marginal means) projected into every
  view, through the lens and the stored ROI, into heatmap pixels; unselected joints are masked.
* `ps`: every PS joint projected (no selection).
* `hm`: each view's own heatmap maxima (the 2D model's argmax, sub-pixel), every joint.
* `hm-sel`: heatmap maxima, per joint type the `hm_fraction` of (frame, view) maxima with the
  largest heatmap value.

In every arm a joint that is behind the camera or projects outside the heatmap is masked.
Targets are Gaussians with std `sigma` heatmap pixels centred on those points (peak 1).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import zarr

from harvest_tasks.fusion.peaks import apply_affine
from harvest_tasks.geometry.camera import CameraGroup
from harvest_tasks.selection.rules import select_most_confident
from harvest_tasks.store.rounds import read_subject

__all__ = ["ViewAnnotations", "gaussian_heatmaps", "project_to_heatmaps", "view_annotations"]


def gaussian_heatmaps(points: np.ndarray, size: int, sigma: float = 1.0) -> np.ndarray:
    """Gaussian heatmaps (..., size, size) float32, peak 1 at `points` (..., 2) heatmap (u, v)
    (column, row; cell centres at integers). Non-finite points give all-zero heatmaps."""
    points = np.asarray(points, np.float64)
    finite = np.isfinite(points).all(-1)
    p = np.where(finite[..., None], points, 0.0)
    grid = np.arange(size, dtype=np.float64)
    gu = np.exp(-((grid - p[..., 0:1]) ** 2) / (2 * sigma ** 2))  # (..., W)
    gv = np.exp(-((grid - p[..., 1:2]) ** 2) / (2 * sigma ** 2))  # (..., H)
    out = gv[..., :, None] * gu[..., None, :]
    out[~finite] = 0.0
    return out.astype(np.float32)


def project_to_heatmaps(rig: CameraGroup, points: np.ndarray, rois: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (F, J, 3) -> heatmap (u, v) (F, C, J, 2) through rois (F, C, 2, 3), and
    in front of the camera (F, C, J) (NaN points: NaN and False)."""
    points = np.asarray(points, np.float64)
    finite = np.isfinite(points).all(-1)
    safe = np.where(finite[..., None], points, 0.0)
    pixels, depth = rig.project_with_depth(safe)  # (C, F, J, 2), (C, F, J)
    pixels, depth = np.moveaxis(pixels, 0, 1), np.moveaxis(depth, 0, 1)
    uv = apply_affine(np.asarray(rois, np.float64)[:, :, None], pixels)
    ok = finite[:, None] & (depth > 0) & np.isfinite(uv).all(-1)
    return np.where(ok[..., None], uv, np.nan), ok


@dataclass
class ViewAnnotations:
    """Per (frame, view, joint): heatmap (u, v) of the target and whether it counts."""

    frames: np.ndarray  # (F,) store-local frame indices
    uv: np.ndarray  # (F, C, J, 2) heatmap pixels of the round's ROIs
    mask: np.ndarray  # (F, C, J) bool

    @property
    def count(self) -> int:
        return int(self.mask.sum())


def view_annotations(round_group: zarr.Group, rig: CameraGroup, frames: np.ndarray, arm: str,
                     heatmap_size: int, hm_fraction: float = 0.7) -> ViewAnnotations:
    """The targets of one arm (module doc) for store-local `frames` of a harvested round."""
    frames = np.asarray(frames, dtype=np.int64)
    selection = (frames,)
    rois = np.asarray(round_group["rois"].get_orthogonal_selection(selection), np.float64)
    if arm in ("ps-sel", "ps"):
        mean = np.asarray(read_subject(round_group, "mean", frames), np.float64)
        uv, mask = project_to_heatmaps(rig, mean, rois)
        if arm == "ps-sel":
            selected = np.asarray(read_subject(round_group, "selected", frames), bool)
            mask &= selected[:, None]
    elif arm in ("hm", "hm-sel"):
        peaks = np.asarray(read_subject(round_group, "peaks", frames), np.float64)
        uv = apply_affine(rois[:, :, None], peaks[..., :2])
        scores = peaks[..., 2]
        mask = np.isfinite(uv).all(-1) & np.isfinite(scores)
        if arm == "hm-sel":
            num_frames, num_cameras, num_joints = scores.shape
            flat = select_most_confident(-scores.reshape(-1, num_joints), hm_fraction, mask.reshape(-1, num_joints))
            mask &= flat.reshape(num_frames, num_cameras, num_joints)
    else:
        raise ValueError(f"unknown personalisation arm {arm!r}; choose from ps-sel, ps, hm-sel, hm")
    inside = (uv >= -0.5).all(-1) & (uv <= heatmap_size - 0.5).all(-1)
    mask &= inside
    return ViewAnnotations(frames=frames, uv=np.where(mask[..., None], uv, np.nan), mask=mask)

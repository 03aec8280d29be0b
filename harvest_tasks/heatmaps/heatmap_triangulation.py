"""One frame's heatmaps of every view robustly triangulated into a 3D pose: the tracker's estimate
of each frame (`triangulate_heatmaps`), and the tracker state rebuilt from a stored frame's
heatmaps, where a later chunk resumes (`tracker_state_from_heatmaps`).

ROIs follow docs/formats.md, Heatmap convention: a 2x3 affine A with [u, v] = A @ [x, y, 1] from
image pixels to heatmap pixels.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from harvest_tasks.fusion.peaks import heatmap_peaks
from harvest_tasks.geometry.camera import CameraGroup
from harvest_tasks.heatmaps.models.blazepose import COCO17_NAMES
from harvest_tasks.heatmaps.tracker_state import TrackerState, TrackingParams

__all__ = ["FrameEstimate", "triangulate_heatmaps", "tracker_state_from_heatmaps"]


@dataclass
class FrameEstimate:
    points3d: np.ndarray  # (J, 3), NaN where not triangulated
    inliers: np.ndarray  # (C, J) bool
    pixels: np.ndarray  # (C, J, 2) heatmap peaks in image pixels
    scores: np.ndarray  # (C, J)

    @property
    def num_joints(self) -> int:
        return int(np.isfinite(self.points3d).all(-1).sum())

    @property
    def view_joints(self) -> np.ndarray:
        return self.inliers.sum(1)


def triangulate_heatmaps(rig: CameraGroup, heatmaps: np.ndarray, rois: np.ndarray,
                         params: TrackingParams = TrackingParams(), views: np.ndarray | None = None) -> FrameEstimate:
    """One frame's heatmaps (C, J, H, W) with rois (C, 2, 3) -> robustly triangulated joints.

    Peaks below `params.peak_threshold`, and views not in `views` (bool (C,)), are left out; the
    RANSAC threshold is `ransac_threshold_hm` heatmap pixels in the median view's image pixels.
    """
    heatmaps = np.asarray(heatmaps, np.float32)
    rois = np.asarray(rois, np.float64)
    pixels, scores = heatmap_peaks(heatmaps, rois)
    use = np.isfinite(scores) & (scores >= params.peak_threshold)
    if views is not None:
        use &= np.asarray(views, bool)[:, None]
    points2d = np.where(use[..., None], pixels, np.nan)
    hm_per_px = np.sqrt(np.abs(np.linalg.det(rois[:, :, :2])))
    threshold = params.ransac_threshold_hm / float(np.median(hm_per_px if views is None else hm_per_px[views]))
    result = rig.triangulate_ransac(points2d, np.where(use, scores, 0.0), threshold_px=threshold, min_views=2)
    return FrameEstimate(result.points3d, result.inliers, pixels, scores)


def tracker_state_from_heatmaps(rig: CameraGroup, heatmaps_last_frame: np.ndarray, rois_last_frame: np.ndarray,
                                frame: int = -1, params: TrackingParams | None = None,
                                joint_names: Sequence[str] = COCO17_NAMES) -> TrackerState:
    """Rebuild a tracker state from stored outputs of one frame: heatmaps (C, J, H, W), rois (C, 2, 3).

    `frame` is that frame's index (the next chunk starts at frame + 1). Without enough triangulated
    joints the state has no pose and the next chunk bootstraps."""
    params = params or TrackingParams()
    estimate = triangulate_heatmaps(rig, heatmaps_last_frame, rois_last_frame, params)
    state = TrackerState(len(rig), frame=frame)
    if estimate.num_joints >= min(params.min_joints, len(joint_names)):
        state.joints3d = estimate.points3d
        state.view_ok = estimate.view_joints >= params.min_view_joints
    else:
        state.lost = 1
    return state

"""A check of harvested heatmaps and ROIs: every frame's peaks robustly triangulated, with the
reprojection error of each inlier peak, the share of the triangulated joints inside each view's
heatmap and the path of the body's centre (`triangulation_summary`). `bench_heatmaps` reports its
figures; the tracking tests check them."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from harvest_tasks.fusion.peaks import apply_affine
from harvest_tasks.geometry.camera import CameraGroup
from harvest_tasks.heatmaps.heatmap_triangulation import triangulate_heatmaps
from harvest_tasks.heatmaps.tracker_state import TrackingParams

__all__ = ["TriangulationSummary", "triangulation_summary"]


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
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            centre = np.nanmedian(points, axis=1)
    return TriangulationSummary(points, inliers, errors, in_crop, centre)

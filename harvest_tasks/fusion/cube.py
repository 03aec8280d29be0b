"""Where to put the voxel cube, from the data alone: robust triangulation of heatmap peaks, the
bounding box of the robust body, a session-wide side and temporally consistent centres
(docs/method.md, The voxel cube)."""

from __future__ import annotations

import numpy as np

from storage_schemas.errors import HarvestError
from storage_schemas.configs import CubeConfig


def triangulate_peaks(rig, pixels: np.ndarray, scores: np.ndarray, peak_threshold: float,
                      threshold_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC triangulation of every frame's heatmap peaks.

    pixels (F, C, J, 2) image pixels, scores (F, C, J), threshold_px (F,) inlier threshold in image
    pixels. Peaks scoring below `peak_threshold` are not used. Returns points (F, J, 3) (NaN where
    fewer than two views agree) and inlier counts (F, J).
    """
    num_frames, _, num_joints, _ = pixels.shape
    points = np.full((num_frames, num_joints, 3), np.nan)
    inlier_count = np.zeros((num_frames, num_joints), dtype=int)
    for f in range(num_frames):
        observed = np.where((scores[f] >= peak_threshold)[..., None], pixels[f], np.nan)
        frame_points, inliers, _ = rig.triangulate_ransac(observed, scores[f], threshold_px=float(threshold_px[f]))
        points[f] = frame_points
        inlier_count[f] = inliers.sum(axis=0)
    return points, inlier_count


def _body_boxes(points: np.ndarray, inlier_count: np.ndarray, min_joints: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame bounding boxes (F, 2, 3) of the joints that survive a distance-to-median check."""
    num_frames = len(points)
    boxes = np.full((num_frames, 2, 3), np.nan)
    valid_frames = np.zeros(num_frames, dtype=bool)
    for f in range(num_frames):
        good = (inlier_count[f] >= 2) & np.isfinite(points[f]).all(axis=-1)
        if good.sum() < min_joints:
            continue
        body = points[f, good]
        # A joint triangulated consistently but wrongly (two views agreeing on a bystander)
        # lands far from the rest of the body; keep joints within 1.2 m of the median.
        body = body[np.linalg.norm(body - np.median(body, axis=0), axis=-1) < 1.2]
        if len(body) < min_joints:
            continue
        boxes[f] = body.min(axis=0), body.max(axis=0)
        valid_frames[f] = True
    return boxes, valid_frames


def _running_median(values: np.ndarray, window: int) -> np.ndarray:
    half = window // 2
    return np.stack([np.median(values[max(0, i - half): i + half + 1], axis=0) for i in range(len(values))])


def steady_centres(centres: np.ndarray, window: int, max_jump: float) -> np.ndarray:
    """Cube centres (N, 3) of one person's frames in time order, the frames it is not seen in left
    out (so the window runs along its path across them): a centre further than `max_jump` from
    the running median of `window` centres around it is replaced by that median."""
    smoothed = _running_median(centres, window)
    jumped = np.linalg.norm(centres - smoothed, axis=-1) > max_jump
    return np.where(jumped[:, None], smoothed, centres)


def place_cubes(points: np.ndarray, inlier_count: np.ndarray, config: CubeConfig) -> np.ndarray:
    """Cubes (F, 4): centre xyz and side, from robustly triangulated joints (F, J, 3).

    The centre is the centre of the body's bounding box (not the median joint: 13 of the 17 COCO
    joints are above the hips and a median-centred cube cuts the ankles off). The side is one per
    session, so a voxel, and the limb-length shell of one voxel, means the same thing in every frame.
    Centres that jump more than `max_jump` from the running median of their neighbours are
    replaced by it, and frames without a body estimate take the nearest estimated frames'.
    """
    boxes, valid = _body_boxes(points, inlier_count, config.min_joints)
    if not valid.any():
        raise HarvestError(
            f"no frame has {config.min_joints} joints seen consistently by two views: cannot place the cube "
            "(check the calibration against the videos or heatmaps)"
        )
    extent = (boxes[valid, 1] - boxes[valid, 0]).max(axis=-1)
    side = max(float(np.percentile(extent, 90)) + 2 * config.margin, config.min_side)
    frames = np.flatnonzero(valid)
    centres = steady_centres((boxes[valid, 0] + boxes[valid, 1]) / 2, config.smoothing_frames, config.max_jump)
    all_frames = np.arange(len(points))
    filled = np.stack([np.interp(all_frames, frames, centres[:, axis]) for axis in range(3)], axis=-1)
    return np.concatenate([filled, np.full((len(points), 1), side)], axis=-1)

"""How well 3D skeletons fit 2D people: reprojection distances in world units at the joint's
depth (undistorted normalized offset x depth, i.e. pixels x depth / focal length), so that one
threshold fits near and far people and any image size (`depth_distances`); their median over
the joints both have (`median_fit`); and that fit of every 2D person of every view to each
skeleton (`fit_errors`).
"""

from __future__ import annotations

import numpy as np

from harvest_tasks.multiperson.observations import Observations


def depth_distances(in_camera: np.ndarray, normalized: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reprojection distances in world units at the joint's depth (normalized distance x depth), so one
    threshold fits near and far people: 3D joints in a camera's frame (..., 3) against 2D joints
    normalized (..., 2), broadcast -> distance (...), depth (...)."""
    depth = in_camera[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        projected = in_camera[..., :2] / depth[..., None]
    return np.linalg.norm(projected - normalized, axis=-1) * depth, depth


def median_fit(distance: np.ndarray, depth: np.ndarray, common: np.ndarray, min_common_joints: int) -> np.ndarray:
    """How well 2D people fit 3D skeletons: the median of their joints' distances (..., J) (from
    `depth_distances`) over the joints both have, common (..., J), that lie in front of the camera ->
    (...), inf where fewer than `min_common_joints` such joints have a finite distance."""
    common = common & (depth > 0) & np.isfinite(distance)
    return np.where(common.sum(-1) >= max(min_common_joints, 1), _masked_median(distance, common), np.inf)


def fit_errors(points: np.ndarray, observations: Observations, min_common_joints: int) -> np.ndarray:
    """How well each 2D person fits each 3D skeleton (`median_fit` in every camera).

    points (P, J, 3) NaN where unknown -> (P, C, K), inf where fewer than `min_common_joints` joints
    are common (or the 2D person is padding).
    """
    in_camera = observations.to_camera(np.nan_to_num(points))  # (C, P, J, 3)
    distance, depth = depth_distances(in_camera[:, :, None], observations.normalized[:, None])  # (C, P, K, J)
    common = observations.valid[:, None] & np.isfinite(points).all(-1)[None, :, None]
    return np.moveaxis(median_fit(distance, depth, common, min_common_joints), 0, 1)  # (P, C, K)


def _masked_median(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Median over the last axis of the values where mask holds: (..., N) -> (...), inf where none."""
    ordered = np.sort(np.where(mask, values, np.inf), axis=-1)
    count = mask.sum(-1, keepdims=True)
    low = np.take_along_axis(ordered, np.maximum(count - 1, 0) // 2, -1)[..., 0]
    high = np.take_along_axis(ordered, count // 2 - (count == 0), -1)[..., 0]
    return np.where(count[..., 0] > 0, (low + high) / 2, np.inf)

"""The 2D people of one frame as the association sees them (`Observations`): padded to the same
number of people per view, undistorted to ideal normalized coordinates once per frame
(`view_observations`), with the rig's extrinsics, so that what follows is linear algebra on
them; and their weighted DLT triangulation (`triangulate_observations`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from storage_schemas.errors import HarvestError
from harvest_tasks.geometry.camera import DEFAULT_UNDISTORT_ITERATIONS, CameraGroup
from harvest_tasks.geometry.projection import undistort_pixels
from harvest_tasks.geometry.triangulation import projection_matrices, triangulate_dlt


@dataclass(frozen=True)
class Observations:
    """The 2D people of one frame, padded to K people per view, in ideal normalized coordinates
    (undistorted, x / z and y / z in the camera frame), with the rig's extrinsics: everything after
    one undistortion per frame is linear algebra on these."""

    normalized: np.ndarray  # (C, K, J, 2) NaN where missing or padding
    scores: np.ndarray  # (C, K, J) 0 where missing or padding
    present: np.ndarray  # (C, K) bool: a real 2D person, not padding
    rotation: np.ndarray  # (C, 3, 3) world to camera
    translation: np.ndarray  # (C, 3)

    @property
    def valid(self) -> np.ndarray:
        """(C, K, J) bool: joints seen with enough confidence."""
        return self.scores > 0

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points (..., 3) in every camera's frame: (C, ..., 3)."""
        rotation = self.rotation.reshape((len(self.rotation),) + (1,) * (points.ndim - 1) + (3, 3))
        translation = self.translation.reshape((len(self.translation),) + (1,) * (points.ndim - 1) + (3,))
        return (rotation @ points[..., None])[..., 0] + translation


def view_observations(people2d: Sequence[np.ndarray], rig: CameraGroup, min_confidence: float) -> Observations:
    """Per-view (P_v, J, 3) people (pixel x, y, confidence) -> padded, undistorted observations;
    a joint below `min_confidence` is missing."""
    num_cameras = len(rig)
    if len(people2d) != num_cameras:
        raise HarvestError(f"association: 2D people for {len(people2d)} views, the rig has {num_cameras} cameras")
    views = [np.asarray(people, dtype=np.float64) for people in people2d]
    shapes = {v.shape[1:] for v in views if v.size}
    if len(shapes) > 1 or any(v.size and (v.ndim != 3 or v.shape[-1] != 3) for v in views):
        raise HarvestError(f"association: 2D people must be (P, J, 3) per view, got shapes {[v.shape for v in views]}")
    num_joints = shapes.pop()[0] if shapes else 0
    most = max([len(v) for v in views if v.size] + [0])
    pixels = np.full((num_cameras, most, num_joints, 2), np.nan)
    scores = np.zeros((num_cameras, most, num_joints))
    present = np.zeros((num_cameras, most), dtype=bool)
    for c, people in enumerate(views):
        if not people.size:
            continue
        confident = np.isfinite(people).all(-1) & (people[..., 2] >= min_confidence)
        pixels[c, : len(people)] = np.where(confident[..., None], people[..., :2], np.nan)
        scores[c, : len(people)] = np.where(confident, people[..., 2], 0.0)
        present[c, : len(people)] = True
    cameras = rig.as_tensors()
    normalized = undistort_pixels(torch.as_tensor(pixels), cameras.matrix[:, None, None],
                                  cameras.distortions[:, None, None], DEFAULT_UNDISTORT_ITERATIONS).numpy()
    return Observations(np.where(scores[..., None] > 0, normalized, np.nan), scores, present,
                         cameras.rotation_matrix.numpy(), cameras.translation.numpy())


def triangulate_observations(observations: Observations, normalized: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted DLT of normalized (C, N, 2) observations, weights (C, N) -> (N, 3), NaN under two views."""
    projections = projection_matrices(torch.as_tensor(observations.rotation), torch.as_tensor(observations.translation))
    return triangulate_dlt(torch.as_tensor(normalized), projections, torch.as_tensor(weights)).numpy()

"""The exact pictorial structures of one associated person, from its own 2D joints only.

Per member view, the person's own 2D joints become Gaussian heatmaps in a square crop around them;
views the person is not a member of stay blank (the unaries' floor: no say). So the joints of
another person nearby cannot pull this one's PS, whatever the cube holds. The cube is centred on
the person's triangulated joints, its side one for everybody; the limb lengths are the person's
own, medians over its track of its triangulated limbs. `harvest_frame` does the rest, as for a
single subject: every joint gets a marginal, a mean and a covariance, also a joint that one view
alone sees (its ray meets the limb's shell).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from harvest_tasks.geometry.crops import Roi, heatmap_affine
from harvest_tasks.session.keypoints import render_keypoint_heatmaps
from storage_schemas.configs import PersonPSConfig


def person_limb_lengths(poses: np.ndarray, parents: Sequence[int]) -> np.ndarray:
    """Each person's limb lengths: poses (F, P, J, 3) NaN where unknown -> (P, J), the length of the
    limb from each joint's parent (NaN at the root), the median over the person's frames; a limb a
    person never shows takes the median over everyone."""
    lengths = np.full(poses.shape[1:3], np.nan)
    for joint, parent in enumerate(parents):
        if parent < 0:
            continue
        limb = np.linalg.norm(poses[:, :, joint] - poses[:, :, parent], axis=-1)  # (F, P)
        everyone = limb[np.isfinite(limb)]
        for person in range(limb.shape[1]):
            shown = limb[:, person][np.isfinite(limb[:, person])]
            if len(shown) or len(everyone):
                lengths[person, joint] = np.median(shown if len(shown) else everyone)
    return lengths


def keypoint_heatmaps(views2d: np.ndarray, config: PersonPSConfig = PersonPSConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Heatmaps of one person's own 2D joints, in a square crop around them per view.

    views2d (C, J, 3): x, y image px and confidence per view, NaN (or confidence 0) where unseen ->
    heatmaps (C, J, S, S) float32, blank in a view without a joint, and rois (C, 2, 3) image ->
    heatmap affines (identity for a blank view).
    """
    size = config.heatmap_size
    num_views, num_joints = views2d.shape[:2]
    heatmaps = np.zeros((num_views, num_joints, size, size), np.float32)
    rois = np.tile(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), (num_views, 1, 1))
    for view in range(num_views):
        joints2d = np.asarray(views2d[view], dtype=np.float64)
        seen = np.isfinite(joints2d).all(-1) & (joints2d[:, 2] > 0)
        if not seen.any():
            continue
        low, high = joints2d[seen, :2].min(0), joints2d[seen, :2].max(0)
        side = max(float((high - low).max()) * (1 + 2 * config.crop_margin), 1.0)
        rois[view] = heatmap_affine(Roi(*((low + high) / 2 + 0.5), side), size, 0.0)
        heatmaps[view] = render_keypoint_heatmaps(np.where(seen[:, None], joints2d, np.nan)[None], rois[view],
                                                  size, config.heatmap_sigma)
    return heatmaps, rois


def person_cube(joints: np.ndarray, side: float) -> np.ndarray:
    """(4,) cube centre (the middle of the known joints' (J, 3) bounding box) and side."""
    known = joints[np.isfinite(joints).all(-1)]
    return np.append((known.min(0) + known.max(0)) / 2, side)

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
from dataclasses import dataclass

import numpy as np
import torch

from harvest_tasks.fusion.unaries import FusionCamera
from harvest_tasks.geometry.crops import Roi, heatmap_affine
from harvest_tasks.multiperson.association import Person3D
from harvest_tasks.ps.frame import FrameMarginals, harvest_frame
from harvest_tasks.session.keypoints import render_keypoint_heatmaps
from storage_schemas.configs import FusionConfig, PSConfig


@dataclass(frozen=True)
class PersonPSConfig:
    heatmap_size: int = 64  # heatmap pixels per side of a person's crop
    heatmap_sigma: float = 1.5  # heatmap pixels: about 2 % of the crop, a 2D detector's spread
    crop_margin: float = 0.25  # of the 2D joints' extent, on each side
    cube_side: float = 2.2  # world units: a standing person with the arms up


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


def person_heatmaps(person: Person3D, people2d: Sequence[np.ndarray],
                    config: PersonPSConfig = PersonPSConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Heatmaps of the person's own 2D joints in its member views, blank in the others.

    people2d: per view the (P_v, J, 3) 2D people given to the association -> heatmaps (C, J, S, S)
    float32 and rois (C, 2, 3) image -> heatmap affines (identity for a blank view).
    """
    size = config.heatmap_size
    num_joints = len(person.joints)
    heatmaps = np.zeros((len(people2d), num_joints, size, size), np.float32)
    rois = np.tile(np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), (len(people2d), 1, 1))
    for view, index in person.members.items():
        joints2d = np.asarray(people2d[view][index], dtype=np.float64)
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


def refine_person(person: Person3D, people2d: Sequence[np.ndarray], cameras: list[FusionCamera],
                  limb_lengths: np.ndarray, parents: tuple[int, ...], fusion: FusionConfig = FusionConfig(),
                  ps: PSConfig = PSConfig(), config: PersonPSConfig = PersonPSConfig()) -> FrameMarginals:
    """The PS marginals of one person found by `associate_frame` in this frame.

    people2d: the frame's 2D people per view, as given to the association; cameras: the rig's
    `fusion_cameras`; limb_lengths (J,) this person's, world units (`person_limb_lengths`).
    """
    heatmaps, rois = person_heatmaps(person, people2d, config)
    dtype = cameras[0].params.matrix.dtype
    return harvest_frame(torch.as_tensor(heatmaps, dtype=dtype), torch.as_tensor(rois, dtype=dtype), cameras,
                         torch.as_tensor(person_cube(person.joints, config.cube_side), dtype=dtype), parents,
                         limb_lengths, fusion, ps)

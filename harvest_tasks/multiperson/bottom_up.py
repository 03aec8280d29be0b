"""Everyone in full-frame bottom-up heatmaps (one map per joint holds every person's peak, as OpenPose
gives them, without its part affinity fields): per-view 2D people found in 3D from the rig's geometry.

1. Candidates: per view and joint, the heatmap's local maxima above a score, sub-pixel, in image px
   (`full_frame_peaks.py`).
2. 3D joints: per joint type, the candidates of different views are matched by triangulation
   consistency, with the association's proposals, fit errors and greedy support on one-joint
   "people" (`joint_matching.py`): a true joint is supported by every view that sees it, a chance
   match of two people's joints along an epipolar line by its own two views only.
3. People: the 3D joints are assembled into people in 3D (`assembly.py`): along the skeleton tree
   from its root by optimal assignments (the default), or torso first, the previous frame's people
   first (`assembly = "torso"`).
4. Each person's supporting candidates are its 2D person in each view, in the skeleton's joint
   order, for `associate_frame` (here).

`full_frame_crops.view_people_crops` then cuts each view's 2D person its heatmaps out of the
full-frame maps onto a crop around it, so that another person's peak cannot pull its pictorial
structures.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from storage_schemas.errors import HarvestError
from harvest_tasks.geometry.camera import CameraGroup
from harvest_tasks.multiperson.assembly import Assembler, tree_assembly
from harvest_tasks.multiperson.joint_matching import joint_candidates_3d
from storage_schemas.configs import BottomUpConfig
from storage_schemas.skeleton import Skeleton


def bottom_up_frame(candidates: Sequence[Sequence[np.ndarray]], rig: CameraGroup, skeleton: Skeleton,
                    config: BottomUpConfig = BottomUpConfig(),
                    previous: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Every view's joint candidates grouped into people in 3D by the rig's geometry.

    candidates[c][j]: view c's (N, 3) candidates (x, y px, score) of joint j (`joint_candidates`),
    views in the rig's order and joints in the skeleton's; previous (K', J, 3) the previous frame's
    people, for the "torso" assembly to follow first (assembly.Assembler) -> people2d (C, K, J, 3)
    float64, each 3D person's peaks in every view (x, y px, score; NaN where the joint is not
    assigned there), and the people's 3D joints (K, J, 3), NaN where missing, the next frame's
    `previous`.
    """
    num_cameras, num_joints = len(rig), skeleton.num_joints
    if len(candidates) != num_cameras or any(len(view) != num_joints for view in candidates):
        raise HarvestError(f"bottom-up candidates: need {num_cameras} views of {num_joints} joints, got "
                           f"{[len(view) for view in candidates]}")
    joint_candidates = joint_candidates_3d(candidates, rig, config)
    if config.assembly == "tree":
        chosen = tree_assembly(joint_candidates, skeleton, config)
    else:
        chosen = Assembler(joint_candidates, skeleton, config).people(previous)
    people2d = np.full((num_cameras, len(chosen), num_joints, 3), np.nan)
    joints = np.full((len(chosen), num_joints, 3), np.nan)
    for person, picks in enumerate(chosen):
        for joint in np.flatnonzero(picks >= 0):
            people2d[:, person, joint] = joint_candidates[joint].peaks[:, picks[joint]]
            joints[person, joint] = joint_candidates[joint].points[picks[joint]]
    return people2d, joints


def bottom_up_people(candidates: Sequence[Sequence[np.ndarray]], rig: CameraGroup, skeleton: Skeleton,
                     config: BottomUpConfig = BottomUpConfig(),
                     previous: np.ndarray | None = None) -> tuple[list[np.ndarray], np.ndarray]:
    """Each view's 2D people from every view's joint candidates (`bottom_up_frame`): per view a
    (K_v, J, 3) float64 array, one row per 3D person seen there with at least
    `config.min_view_joints` joints, in the same person order in every view; and the people's 3D
    joints (K, J, 3), NaN where missing.
    """
    people2d, joints = bottom_up_frame(candidates, rig, skeleton, config, previous)
    seen = seen_in_views(people2d, config)
    return [people2d[camera, seen[camera]] for camera in range(len(rig))], joints


def seen_in_views(people2d: np.ndarray, config: BottomUpConfig = BottomUpConfig()) -> np.ndarray:
    """(C, K) bool: whether each 3D person of `bottom_up_frame`'s people2d (C, K, J, 3) is a 2D
    person of each view, with at least `config.min_view_joints` joints there."""
    return np.isfinite(people2d[..., 0]).sum(-1) >= config.min_view_joints

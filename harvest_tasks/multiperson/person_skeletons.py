"""Each associated person's 3D skeleton from the 2D people it groups: triangulated again from all
its member views by RANSAC, joint by joint, all the people at once (`triangulate_members`); a
joint no two views agree on completed from its most confident view at the depth of a neighbour
(`complete_from_one_view`); and the joints that make a limb longer than a body's dropped
(`plausible_joints`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from harvest_tasks.geometry.triangulation import triangulate_ransac
from harvest_tasks.multiperson.observations import Observations, triangulate_observations


def triangulate_members(observations: Observations, clusters: Sequence[dict[int, int]],
                        inlier_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC triangulation of people from their member views, joint by joint, all at once.

    clusters: per person, {view: 2D person} -> joints (M, J, 3) NaN where fewer than two views agree,
    view_counts (M, J) int. An observation is an inlier within `inlier_distance` at the person's
    median depth over its views (from a first DLT).
    """
    num_cameras, _, num_joints = observations.scores.shape
    if not clusters:
        return np.zeros((0, num_joints, 3)), np.zeros((0, num_joints), dtype=np.int64)
    normalized = np.full((num_cameras, len(clusters), num_joints, 2), np.nan)
    scores = np.zeros((num_cameras, len(clusters), num_joints))
    for row, members in enumerate(clusters):
        for view, person in members.items():
            normalized[view, row] = observations.normalized[view, person]
            scores[view, row] = observations.scores[view, person]
    normalized, scores = normalized.reshape(num_cameras, -1, 2), scores.reshape(num_cameras, -1)
    first = triangulate_observations(observations, normalized, scores)  # (M J, 3)
    depth = observations.to_camera(np.nan_to_num(first))[..., 2]  # (C, M J)
    seen = np.isfinite(first).all(-1)[None] & (scores > 0) & (depth > 0)
    depth, seen = depth.reshape(num_cameras, len(clusters), -1), seen.reshape(num_cameras, len(clusters), -1)
    median_depth = np.array([np.median(depth[:, row][seen[:, row]]) if seen[:, row].any() else np.nan
                             for row in range(len(clusters))])
    # RANSAC in normalized coordinates: an identity matrix and no distortion make them its "pixels".
    # Each person's threshold is its own, one per joint: triangulate_ransac uses it elementwise.
    tensors = [torch.as_tensor(a) for a in (normalized, scores, observations.rotation, observations.translation)]
    result = triangulate_ransac(
        tensors[0], tensors[1], torch.eye(3, dtype=torch.float64).expand(num_cameras, 3, 3),
        torch.zeros(num_cameras, 5, dtype=torch.float64), tensors[2], tensors[3],
        threshold_px=torch.as_tensor(np.repeat(inlier_distance / median_depth, num_joints)), min_views=2,
        undistort_iterations=0,
    )
    unseen = np.isnan(median_depth)[:, None]  # no joint of the first DLT in front of a member view
    joints = result.points.numpy().reshape(len(clusters), num_joints, 3)
    view_counts = result.inliers.sum(0).numpy().astype(np.int64).reshape(len(clusters), num_joints)
    return np.where(unseen[..., None], np.nan, joints), np.where(unseen, 0, view_counts)


def back_project(observations: Observations, view: int, normalized: np.ndarray, depth: float) -> np.ndarray:
    """(3,) the world point at camera-frame `depth` on the ray of the normalized point (2,) of `view`."""
    in_camera = np.append(normalized, 1.0) * depth
    return observations.rotation[view].T @ (in_camera - observations.translation[view])


def complete_from_one_view(observations: Observations, members: dict[int, int], joints: np.ndarray,
                           view_counts: np.ndarray, edges: Sequence[tuple[int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """joints (J, 3) with each unknown joint that a member view sees put on the ray of the member view
    most confident of it, at that camera's depth of its best-seen triangulated skeleton neighbour
    (view count 1). Joints are completed from the known ones outwards, so a chain fills in turn."""
    joints, view_counts = joints.copy(), view_counts.copy()
    neighbours: dict[int, list[int]] = {}
    for a, b in edges:
        neighbours.setdefault(a, []).append(b)
        neighbours.setdefault(b, []).append(a)
    views = list(members)
    scores = np.stack([observations.scores[v, members[v]] for v in views])  # (M, J)
    changed = True
    while changed:
        changed = False
        for joint in np.flatnonzero(np.isnan(joints).any(-1) & (scores.max(0) > 0)):
            known = [n for n in neighbours.get(int(joint), []) if np.isfinite(joints[n]).all()]
            if not known:
                continue
            anchor = max(known, key=lambda n: view_counts[n])
            view = views[int(scores[:, joint].argmax())]
            depth = float(observations.to_camera(joints[anchor])[view, 2])
            if depth > 0:
                seen_at = observations.normalized[view, members[view], joint]
                joints[joint] = back_project(observations, view, seen_at, depth)
                view_counts[joint] = 1
                changed = True
    return joints, view_counts


def plausible_joints(joints: np.ndarray, view_counts: np.ndarray, edges: Sequence[tuple[int, int]],
                     max_limb_length: float) -> np.ndarray:
    """joints (J, 3) with, for every limb longer than `max_limb_length`, the end seen by fewer views
    (the child on a tie) set to NaN; edges are (parent, child) index pairs."""
    joints = joints.copy()
    for parent, child in edges:
        length = np.linalg.norm(joints[parent] - joints[child])
        if length > max_limb_length:  # NaN (an end already unknown) compares False
            drop = parent if view_counts[parent] < view_counts[child] else child
            joints[drop] = np.nan
    return joints

"""Every joint type's 3D candidates from its 2D candidates in every view (`joint_candidates_3d`):
per joint type, the candidates of different views are matched by triangulation consistency, with
the association's proposals, fit errors and greedy support on one-joint "people"
(`match_joints`): a true joint is supported by every view that sees it, a chance match of two
people's joints along an epipolar line by its own two views only. The bottom-up grouping
(`bottom_up.py`) assembles people from them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from harvest_tasks.geometry.camera import CameraGroup
from harvest_tasks.multiperson.assembly import JointCandidates
from harvest_tasks.multiperson.greedy_selection import greedy_clusters
from harvest_tasks.multiperson.observations import Observations, triangulate_observations, view_observations
from harvest_tasks.multiperson.pair_proposals import pair_proposals
from harvest_tasks.multiperson.reprojection_fit import depth_distances
from storage_schemas.configs import BottomUpConfig


def match_joints(observations: Observations, config: BottomUpConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """Every joint type's 3D candidates from its 2D candidates in every view, all joint types at once.

    observations (C, K, J): row k of view c holds the k-th candidate of each joint type there
    (`view_observations` of the candidates stacked per view, NaN past a joint's) -> per joint type
    its points (M, 3) world, each the weighted DLT of its members, and members (M, C) int: the
    candidate of each view it was triangulated from, -1 in the others (at least two views each; a
    candidate serves one point). Each joint type is matched alone, as the association matches
    people (its pairs of two views' candidates triangulated, their support in every view, the
    greedy clusters); only the triangulations are batched over the joint types, three per frame.
    """
    num_cameras, _, num_joints = observations.scores.shape
    valid = observations.valid
    pairs, points = pair_proposals(observations)  # (P, 4), (P, J, 3): every joint type's pairs in parallel
    errors = _joint_errors(points, observations)  # (P, C, K, J)
    clusters = []
    for joint in range(num_joints):
        rows = np.flatnonzero(np.isfinite(points[:, joint]).all(-1))
        clusters.append(greedy_clusters(pairs[rows], errors[rows, ..., joint], config.match_distance))
    members = []
    for chosen in clusters:
        rows = np.full((len(chosen), num_cameras), -1, dtype=np.int64)
        for row, cluster in enumerate(chosen):
            rows[row, list(cluster)] = list(cluster.values())
        members.append(rows)
    refit_points = _triangulate_members(observations, members)
    # The fit to all members can move away from one of them (rare): that one no longer sees the joint.
    for joint, (rows, joint_points) in enumerate(zip(members, refit_points)):
        taken, view = np.nonzero(rows >= 0)
        in_camera = observations.to_camera(np.nan_to_num(joint_points))[view, taken]  # (n, 3)
        candidate = observations.normalized[view, rows[taken, view], joint]
        distance, depth = depth_distances(in_camera, candidate)
        fits = valid[view, rows[taken, view], joint] & np.isfinite(joint_points[taken]).all(-1) & (depth > 0)
        far = ~(fits & np.isfinite(distance)) | (distance >= config.match_distance)
        rows[taken[far], view[far]] = -1
        members[joint] = rows[(rows >= 0).sum(-1) >= 2]
    return list(zip(_triangulate_members(observations, members), members))


def _joint_errors(points: np.ndarray, observations: Observations) -> np.ndarray:
    """(P, C, K, J) how far each candidate of each view is from each pair's point of its joint type
    (`depth_distances`), inf where either is missing or the point is behind the camera: the
    association's `fit_errors` of one-joint people, for every joint type at once."""
    in_camera = observations.to_camera(np.nan_to_num(points))  # (C, P, J, 3)
    distance, depth = depth_distances(in_camera[:, :, None], observations.normalized[:, None])  # (C, P, K, J)
    fits = observations.valid[:, None] & np.isfinite(points).all(-1)[None, :, None] & (depth > 0) & np.isfinite(distance)
    return np.moveaxis(np.where(fits, distance, np.inf), 0, 1)


def _triangulate_members(observations: Observations, members: list[np.ndarray]) -> list[np.ndarray]:
    """Per joint type the (M, 3) weighted DLT of each row of its members (M, C) from its member views'
    candidates, in one DLT of every joint type's rows."""
    cameras = np.arange(observations.scores.shape[0])
    normalized, weights = [], []
    for joint, rows in enumerate(members):
        taken = rows.T >= 0  # (C, M)
        index = np.maximum(rows.T, 0)
        normalized.append(np.where(taken[..., None], observations.normalized[cameras[:, None], index, joint], np.nan))
        weights.append(np.where(taken, observations.scores[cameras[:, None], index, joint], 0.0))
    counts = [len(rows) for rows in members]
    if not sum(counts):
        return [np.zeros((0, 3)) for _ in members]
    points = triangulate_observations(observations, np.concatenate(normalized, axis=1), np.concatenate(weights, axis=1))
    return np.split(points.reshape(-1, 3), np.cumsum(counts)[:-1])


def joint_candidates_3d(candidates: Sequence[Sequence[np.ndarray]], rig: CameraGroup,
                        config: BottomUpConfig) -> list[JointCandidates]:
    """Every joint's 3D candidates (match_joints) from every view's 2D candidates (candidates[c][j],
    (N, 3) x, y px and score), each with its peaks in every view, their candidate index as the
    peak's identity (a peak serves one person) and its support (the peaks' summed scores)."""
    views = [[np.asarray(joint, dtype=np.float64).reshape(-1, 3) for joint in view] for view in candidates]
    num_cameras, num_joints = len(views), len(views[0])
    # Row k of a view holds the k-th candidate of each joint type: one undistortion per frame.
    most = max(1, max(len(joint) for view in views for joint in view))  # one row of padding for nobody
    stacked = np.full((num_cameras, most, num_joints, 3), np.nan)
    for c, view in enumerate(views):
        for joint, found in enumerate(view):
            stacked[c, :len(found), joint] = found
    out = []
    for joint, (points, members) in enumerate(match_joints(view_observations(list(stacked), rig, config.min_score),
                                                           config)):
        peaks = np.full((num_cameras, len(points), 3), np.nan)
        cameras, rows = np.nonzero(members.T >= 0)
        peaks[cameras, rows] = np.array([views[c][joint][members[r, c]] for c, r in zip(cameras, rows)]).reshape(-1, 3)
        out.append(JointCandidates(points, peaks, members.T.copy(), np.nan_to_num(peaks[..., 2]).sum(0)))
    return out

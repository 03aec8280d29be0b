"""Cross-view association: the 2D people of every view (grouped per view, not across views) become
3D people, one frame at a time, from the calibrated geometry alone (no learned network, no number
of people given).

1. Proposals: every pair of 2D people seen by two different views is triangulated joint by joint.
2. Support: each proposal is projected into every view; a 2D person supports it when the median
   distance over their common joints is under `support_distance`. Distances are measured in world
   units at the joint's depth (undistorted normalized offset x depth, i.e. pixels x depth / focal
   length), so one threshold fits near and far people and any image size.
3. Greedy selection: the proposal supported by the most views (then with the smallest error) becomes
   a person, with its own pair and the best supporter of each other view (at most one 2D person per
   view); those 2D people leave every other proposal; repeat while a proposal fits its own pair.
   A true person is supported by every view that sees it, a chance match of two different people
   along an epipolar line by its own two views only, so the true people are taken first.
4. Each person is triangulated again from all its views by RANSAC, joint by joint, and grows by the
   supporters its better 3D skeleton finds; a joint no two views agree on is completed from its
   most confident view at the depth of a neighbour; joints that make a limb longer than a body's
   are dropped, and a person with too few joints, larger than a body, or the double of a person
   already found is dropped.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from harvest_tasks.errors import HarvestError
from harvest_tasks.geometry.camera import DEFAULT_UNDISTORT_ITERATIONS, CameraGroup
from harvest_tasks.geometry.projection import undistort_pixels
from harvest_tasks.geometry.triangulation import projection_matrices, triangulate_dlt, triangulate_ransac
from storage_schemas.configs import AssociationConfig


@dataclass(frozen=True)
class Person3D:
    """One person found in one frame."""

    joints: np.ndarray  # (J, 3) world coordinates, NaN where unknown
    view_counts: np.ndarray  # (J,) int: the views whose 2D joint the 3D joint was triangulated from
    members: dict[int, int]  # view index -> index of that view's 2D person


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


def pair_proposals(observations: Observations) -> tuple[np.ndarray, np.ndarray]:
    """Every pair of 2D people of two different views, triangulated joint by joint (weighted DLT).

    -> pairs (P, 4) int rows (view a, person a, view b, person b) with a < b, points (P, J, 3)
    NaN where the two do not both see the joint.
    """
    num_cameras, most, num_joints = observations.scores.shape
    people = [(c, k) for c in range(num_cameras) for k in range(most) if observations.present[c, k]]
    pairs = np.array([(a, i, b, j) for a, i in people for b, j in people if a < b], dtype=np.int64).reshape(-1, 4)
    if not len(pairs):
        return pairs, np.zeros((0, num_joints, 3))
    normalized = np.full((num_cameras, len(pairs), num_joints, 2), np.nan)
    weights = np.zeros((num_cameras, len(pairs), num_joints))
    rows = np.arange(len(pairs))
    for view, person in ((pairs[:, 0], pairs[:, 1]), (pairs[:, 2], pairs[:, 3])):
        normalized[view, rows] = observations.normalized[view, person]
        weights[view, rows] = observations.scores[view, person]
    points = triangulate_observations(observations, normalized.reshape(num_cameras, -1, 2), weights.reshape(num_cameras, -1))
    return pairs, points.reshape(len(pairs), num_joints, 3)


def fit_errors(points: np.ndarray, observations: Observations, min_common_joints: int) -> np.ndarray:
    """How well each 2D person fits each 3D skeleton: the median over their common joints of the
    reprojection distance, in world units at the joint's depth (normalized distance x depth).

    points (P, J, 3) NaN where unknown -> (P, C, K), inf where fewer than `min_common_joints` joints
    are common (or the 2D person is padding).
    """
    in_camera = observations.to_camera(np.nan_to_num(points))  # (C, P, J, 3)
    depth = in_camera[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        projected = in_camera[..., :2] / depth[..., None]
    offset = np.linalg.norm(projected[:, :, None] - observations.normalized[:, None], axis=-1)  # (C, P, K, J)
    distance = offset * depth[:, :, None]
    common = (observations.valid[:, None] & np.isfinite(points).all(-1)[None, :, None]
              & (depth > 0)[:, :, None] & np.isfinite(distance))
    errors = np.where(common.sum(-1) >= max(min_common_joints, 1), _masked_median(distance, common), np.inf)
    return np.moveaxis(errors, 0, 1)  # (P, C, K)


def _masked_median(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Median over the last axis of the values where mask holds: (..., N) -> (...), inf where none."""
    ordered = np.sort(np.where(mask, values, np.inf), axis=-1)
    count = mask.sum(-1, keepdims=True)
    low = np.take_along_axis(ordered, np.maximum(count - 1, 0) // 2, -1)[..., 0]
    high = np.take_along_axis(ordered, count // 2 - (count == 0), -1)[..., 0]
    return np.where(count[..., 0] > 0, (low + high) / 2, np.inf)


def _masked_pair_errors(pairs: np.ndarray, errors: np.ndarray) -> np.ndarray:
    """errors (P, C, K) with, in a proposal's own two views, every 2D person but its own set to inf."""
    masked = errors.copy()
    rows = np.arange(len(pairs))
    for view, person in ((pairs[:, 0], pairs[:, 1]), (pairs[:, 2], pairs[:, 3])):
        own = masked[rows, view, person].copy()
        masked[rows, view] = np.inf
        masked[rows, view, person] = own
    return masked


def greedy_clusters(pairs: np.ndarray, errors: np.ndarray, support_distance: float) -> list[dict[int, int]]:
    """Clusters of 2D people, at most one per view, taken greedily by support.

    pairs (P, 4) from `pair_proposals`, errors (P, C, K) from `fit_errors` -> members per cluster,
    {view: person}, in the order they were taken.
    """
    if not len(pairs):
        return []
    masked = _masked_pair_errors(pairs, errors)
    rows = np.arange(len(pairs))
    own_fit = np.maximum(masked[rows, pairs[:, 0], pairs[:, 1]], masked[rows, pairs[:, 2], pairs[:, 3]])
    alive = own_fit < support_distance
    used = np.zeros(errors.shape[1:], dtype=bool)  # (C, K)
    clusters = []
    while alive.any():
        available = np.where(used[None], np.inf, masked)
        best_person = available.argmin(-1)  # (P, C)
        best_error = available.min(-1)
        supported = best_error < support_distance
        count = supported.sum(-1)
        mean_error = np.where(supported, best_error, 0.0).sum(-1) / np.maximum(count, 1)
        # Lexicographic (views, -error): the error term stays below one view.
        rank = np.where(alive, count - 0.5 * mean_error / support_distance, -np.inf)
        chosen = int(rank.argmax())
        members = {int(v): int(best_person[chosen, v]) for v in np.flatnonzero(supported[chosen])}
        clusters.append(members)
        for view, person in members.items():
            used[view, person] = True
        alive &= ~(used[pairs[:, 0], pairs[:, 1]] | used[pairs[:, 2], pairs[:, 3]])
    return clusters


def triangulate_members(observations: Observations, members: dict[int, int],
                        inlier_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC triangulation of one person from its member views, joint by joint.

    -> joints (J, 3) NaN where fewer than two views agree, view_counts (J,) int. An observation is an
    inlier within `inlier_distance` at the person's median depth over its views (from a first DLT).
    """
    num_cameras, _, num_joints = observations.scores.shape
    normalized = np.full((num_cameras, num_joints, 2), np.nan)
    scores = np.zeros((num_cameras, num_joints))
    for view, person in members.items():
        normalized[view], scores[view] = observations.normalized[view, person], observations.scores[view, person]
    first = triangulate_observations(observations, normalized, scores)
    depth = observations.to_camera(np.nan_to_num(first))[..., 2]  # (C, J)
    seen = np.isfinite(first).all(-1)[None] & (scores > 0) & (depth > 0)
    if not seen.any():
        return np.full((num_joints, 3), np.nan), np.zeros(num_joints, dtype=np.int64)
    # RANSAC in normalized coordinates: an identity matrix and no distortion make them its "pixels".
    tensors = [torch.as_tensor(a) for a in (normalized, scores, observations.rotation, observations.translation)]
    result = triangulate_ransac(
        tensors[0], tensors[1], torch.eye(3, dtype=torch.float64).expand(num_cameras, 3, 3),
        torch.zeros(num_cameras, 5, dtype=torch.float64), tensors[2], tensors[3],
        threshold_px=inlier_distance / float(np.median(depth[seen])), min_views=2, undistort_iterations=0,
    )
    return result.points.numpy(), result.inliers.sum(0).numpy().astype(np.int64)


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


def pose_distances(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """Mean distance over shared joints between poses first (A, J, 3) and second (B, J, 3): (A, B),
    inf where a pair shares no joint."""
    distance = np.linalg.norm(first[:, None] - second[None], axis=-1)  # (A, B, J)
    common = np.isfinite(distance)
    count = common.sum(-1)
    total = np.where(common, distance, 0.0).sum(-1)
    return np.where(count > 0, total / np.maximum(count, 1), np.inf)


def _is_body(joints: np.ndarray, config: AssociationConfig) -> bool:
    """Enough joints (J, 3) known, and no two further apart than a body is large."""
    known = joints[np.isfinite(joints).all(-1)]
    if len(known) < config.min_joints:
        return False
    extent = np.linalg.norm(known[:, None] - known[None], axis=-1).max()
    return bool(extent <= config.max_extent)


def associate_frame(people2d: Sequence[np.ndarray], rig: CameraGroup, edges: Sequence[tuple[int, int]],
                    config: AssociationConfig = AssociationConfig()) -> list[Person3D]:
    """The 3D people of one frame.

    people2d: per camera of `rig` (in its order), the view's 2D people as a (P_v, J, 3) array (or a
    list of (J, 3) arrays) of pixel x, y and confidence, NaN or a low confidence where a joint is
    missing; edges: the skeleton's (parent, child) limbs as index pairs. -> the people found, most
    supported first.
    """
    observations = view_observations(people2d, rig, config.min_confidence)
    pairs, proposals = pair_proposals(observations)
    errors = fit_errors(proposals, observations, config.min_common_joints)
    clusters = greedy_clusters(pairs, errors, config.support_distance)
    # A person grows only by 2D people no cluster took, so growing never steals a later cluster's view.
    used = np.zeros_like(observations.present)
    for members in clusters:
        for view, person in members.items():
            used[view, person] = True
    people: list[Person3D] = []
    for members in clusters:
        joints, view_counts = triangulate_members(observations, members, config.inlier_distance)
        grown = _grow(observations, joints, members, used, config)
        if grown != members:
            members = grown
            for view, person in members.items():
                used[view, person] = True
            joints, view_counts = triangulate_members(observations, members, config.inlier_distance)
        if config.complete_from_one_view:
            joints, view_counts = complete_from_one_view(observations, members, joints, view_counts, edges)
        joints = plausible_joints(joints, view_counts, edges, config.max_limb_length)
        view_counts = np.where(np.isfinite(joints).all(-1), view_counts, 0)
        if not _is_body(joints, config):
            continue
        found = np.stack([p.joints for p in people]) if people else np.empty((0,) + joints.shape)
        if (pose_distances(joints[None], found) < config.duplicate_distance).any():
            continue
        people.append(Person3D(joints, view_counts, members))
    return people


def _grow(observations: Observations, joints: np.ndarray, members: dict[int, int], used: np.ndarray,
          config: AssociationConfig) -> dict[int, int]:
    """members plus, in each view without one, the best-fitting 2D person not taken by another person
    that fits the triangulated `joints` (J, 3)."""
    errors = fit_errors(joints[None], observations, config.min_common_joints)[0]  # (C, K)
    errors = np.where(used, np.inf, errors)
    grown = dict(members)
    for view in range(len(errors)):
        if view not in grown and errors[view].size and errors[view].min() < config.support_distance:
            grown[view] = int(errors[view].argmin())
    return dict(sorted(grown.items()))

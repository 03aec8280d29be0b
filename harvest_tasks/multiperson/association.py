"""Cross-view association: the 2D people of every view (grouped per view, not across views) become
3D people, one frame at a time, from the calibrated geometry alone (no learned network, no number
of people given).

1. Proposals: every pair of 2D people seen by two different views is triangulated joint by joint,
   and kept where it fits both its own 2D people (step 2's distance under `support_distance`). All
   pairs of two views are first triangulated at once by linear least squares, a few array
   operations on (people of one view, people of the other, joints) blocks; only the pairs whose
   least-squares points fit both views within twice the support distance (SCREEN_MARGIN) are then
   triangulated by DLT, an SVD per joint, and tested. On ordinary frames this keeps every pair the
   DLT would keep (the tests compare with triangulating every pair), and a frame of 80 2D people
   per view in 4 views (40,000 pairs, most of them chance) costs about half a second of processor
   time instead of 40 s and more (`harvest bench association`).
2. Support: each proposal is projected into every view; a 2D person supports it when the median
   distance over their common joints is under `support_distance`. Distances are measured in world
   units at the joint's depth (undistorted normalized offset x depth, i.e. pixels x depth / focal
   length), so one threshold fits near and far people and any image size.
3. Greedy selection: the proposal supported by the most views (then with the smallest error) becomes
   a person, with its own pair and the best supporter of each other view (at most one 2D person per
   view); those 2D people leave every other proposal; repeat while a proposal fits its own pair.
   A true person is supported by every view that sees it, a chance match of two different people
   along an epipolar line by its own two views only, so the true people are taken first.
4. Each person is triangulated again from all its views by RANSAC, joint by joint (all the people
   at once), and grows by the supporters its better 3D skeleton finds; a joint no two views agree
   on is completed from its most confident view at the depth of a neighbour; joints that make a
   limb longer than a body's are dropped, and a person with too few joints, larger than a body, or
   the double of a person already found is dropped.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from storage_schemas.errors import HarvestError
from harvest_tasks.geometry.camera import DEFAULT_UNDISTORT_ITERATIONS, CameraGroup
from harvest_tasks.geometry.projection import undistort_pixels
from harvest_tasks.geometry.triangulation import projection_matrices, triangulate_dlt, triangulate_ransac
from storage_schemas.configs import AssociationConfig

# A pair of 2D people is triangulated by DLT only where its least-squares points fit both its views
# within this many support distances: the two differ by a small fraction of a support distance
# wherever the DLT's fit (on ordinary frames every pair that fits passes at 1.0 already); a pair the
# DLT fits while least squares does not has joints the DLT put behind a camera, where they do not
# count, a chance match of garbage that no third view supports.
SCREEN_MARGIN = 2.0
# People of one view screened against all of another's at a time: the arrays of a block (16 x K x J)
# stay in the processor's cache, several times faster than one block of all.
SCREEN_BLOCK = 16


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


def pair_proposals(observations: Observations, pairs: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of 2D people of two different views (`pairs` (P, 4), default every pair), triangulated
    joint by joint (weighted DLT).

    -> pairs (P, 4) int rows (view a, person a, view b, person b) with a < b, points (P, J, 3)
    NaN where the two do not both see the joint.
    """
    num_cameras, most, num_joints = observations.scores.shape
    if pairs is None:
        people = [(c, k) for c in range(num_cameras) for k in range(most) if observations.present[c, k]]
        pairs = np.array([(a, i, b, j) for a, i in people for b, j in people if a < b], dtype=np.int64)
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 4)
    if not len(pairs):
        return pairs, np.zeros((0, num_joints, 3))
    normalized = np.full((num_cameras, len(pairs), num_joints, 2), np.nan)
    weights = np.zeros((num_cameras, len(pairs), num_joints))
    rows = np.arange(len(pairs))
    for view, person in ((pairs[:, 0], pairs[:, 1]), (pairs[:, 2], pairs[:, 3])):
        normalized[view, rows] = observations.normalized[view, person]
        weights[view, rows] = observations.scores[view, person]
    # The DLT only where both see the joint: elsewhere it gives NaN, after an SVD each.
    both = ((weights > 0) & np.isfinite(normalized).all(-1)).sum(0) >= 2  # (P, J)
    points = np.full((len(pairs), num_joints, 3), np.nan)
    points[both] = triangulate_observations(observations, normalized[:, both], weights[:, both])
    return pairs, points


def normal_equations(observations: Observations) -> np.ndarray:
    """(9, C, K, J) each 2D joint's share of the normal equations of its point's least-squares
    triangulation, zero where the joint is missing; shares add over views.

    With the weighted DLT rows of a view written A (X, 1) = A3 X + a, the share is the 6 distinct
    entries of A3^T A3 (00, 01, 02, 11, 12, 22) and the 3 of -A3^T a.
    """
    seen = observations.valid & np.isfinite(observations.normalized).all(-1)
    normalized = np.where(seen[..., None], observations.normalized, 0.0)
    weight = np.where(seen, observations.scores, 0.0)[..., None, None]  # (C, K, J, 1, 1)
    rotation = observations.rotation[:, None, None]  # (C, 1, 1, 3, 3)
    translation = observations.translation[:, None, None]
    rows = (normalized[..., None] * rotation[..., 2:, :] - rotation[..., :2, :]) * weight  # (C, K, J, 2, 3)
    offsets = (normalized * translation[..., 2:] - translation[..., :2]) * weight[..., 0]  # (C, K, J, 2)
    gram = np.einsum("...ri,...rj->...ij", rows, rows)
    upper = gram[..., [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]
    shares = np.concatenate([upper, -np.einsum("...ri,...r->...i", rows, offsets)], -1)
    return np.ascontiguousarray(np.moveaxis(shares, -1, 0))


def least_squares_points(equations: np.ndarray) -> np.ndarray:
    """(3, ...) the points (x, y, z first) of normal equations (9, ...) (`normal_equations`, summed
    over views), solved by cofactors: the DLT's points but for its normalisation |(X, 1)| = 1, in a
    few array operations instead of an SVD each. NaN where singular (under two views, parallel rays)."""
    m00, m01, m02, m11, m12, m22, r0, r1, r2 = equations
    c00, c01, c02 = m11 * m22 - m12 * m12, m02 * m12 - m01 * m22, m01 * m12 - m02 * m11
    c11, c12, c22 = m00 * m22 - m02 * m02, m01 * m02 - m00 * m12, m00 * m11 - m01 * m01
    determinant = m00 * c00 + m01 * c01 + m02 * c02
    trace = m00 + m11 + m22
    singular = np.abs(determinant) <= 1e-12 * trace * trace * trace  # not trace ** 3: pow is slow
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = np.where(singular, np.nan, 1.0 / determinant)
    return np.stack([(c00 * r0 + c01 * r1 + c02 * r2) * inverse, (c01 * r0 + c11 * r1 + c12 * r2) * inverse,
                     (c02 * r0 + c12 * r1 + c22 * r2) * inverse])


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


def least_squares_fits(observations: Observations, equations: np.ndarray, a: int, people_a: np.ndarray, b: int,
                       people_b: np.ndarray, min_common_joints: int) -> np.ndarray:
    """(K_a, K_b) how well the least-squares points (`least_squares_points`) of every pair of the
    2D people people_a (K_a,) of view a and people_b (K_b,) of view b fit their own two views: the
    larger of the two `median_fit`s; equations from `normal_equations`."""
    valid = observations.valid & np.isfinite(observations.normalized).all(-1)
    both = valid[a, people_a][:, None] & valid[b, people_b][None]  # (K_a, K_b, J)
    x, y, z = least_squares_points(equations[:, a, people_a][:, :, None] + equations[:, b, people_b][:, None])
    fits = []
    for view, normalized in ((a, observations.normalized[a, people_a][:, None]),
                             (b, observations.normalized[b, people_b][None])):
        (r0, r1, r2), t = observations.rotation[view], observations.translation[view]
        depth = r2[0] * x + r2[1] * y + r2[2] * z + t[2]
        distance = np.hypot(r0[0] * x + r0[1] * y + r0[2] * z + t[0] - normalized[..., 0] * depth,
                            r1[0] * x + r1[1] * y + r1[2] * z + t[1] - normalized[..., 1] * depth)
        fits.append(median_fit(distance, depth, both, min_common_joints))
    return np.maximum(*fits)


def screened_pairs(observations: Observations, support_distance: float, min_common_joints: int) -> np.ndarray:
    """The pairs of `pair_proposals` (in its order, (P, 4) rows view a, person a, view b, person b)
    whose least-squares points fit both their views within SCREEN_MARGIN support distances
    (`least_squares_fits`)."""
    num_cameras = observations.scores.shape[0]
    equations = normal_equations(observations)
    kept = []
    for a in range(num_cameras):
        for b in range(a + 1, num_cameras):
            people_a, people_b = np.flatnonzero(observations.present[a]), np.flatnonzero(observations.present[b])
            # In blocks of view a's people, each block's arrays small enough to stay in the cache.
            for block in np.array_split(people_a, max(1, len(people_a) // SCREEN_BLOCK)):
                fits = least_squares_fits(observations, equations, a, block, b, people_b, min_common_joints)
                i, j = np.nonzero(fits < SCREEN_MARGIN * support_distance)
                kept.append(np.stack([np.full_like(i, a), block[i], np.full_like(j, b), people_b[j]], -1))
    pairs = np.concatenate(kept) if kept else np.zeros((0, 4), dtype=np.int64)
    return pairs[np.lexsort(pairs.T[::-1])]  # by view a, person a, view b, person b: the greedy's ties


def own_fits(pairs: np.ndarray, points: np.ndarray, observations: Observations, min_common_joints: int) -> np.ndarray:
    """(P,) how well each proposal (`pair_proposals`) fits its own pair: the larger of its two
    `fit_errors` entries, computed for those two alone."""
    in_camera = observations.to_camera(np.nan_to_num(points))  # (C, P, J, 3)
    finite = np.isfinite(points).all(-1)
    rows = np.arange(len(pairs))
    fits = [median_fit(*depth_distances(in_camera[view, rows], observations.normalized[view, person]),
                       observations.valid[view, person] & finite, min_common_joints)
            for view, person in ((pairs[:, 0], pairs[:, 1]), (pairs[:, 2], pairs[:, 3]))]
    return np.maximum(*fits)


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
    # Only the pairs that fit their own two views can become people: screened in bulk, then
    # triangulated by DLT and kept where they do; their support is then measured in every view.
    pairs = screened_pairs(observations, config.support_distance, config.min_common_joints)
    pairs, proposals = pair_proposals(observations, pairs)
    alive = own_fits(pairs, proposals, observations, config.min_common_joints) < config.support_distance
    pairs, proposals = pairs[alive], proposals[alive]
    errors = fit_errors(proposals, observations, config.min_common_joints)
    clusters = greedy_clusters(pairs, errors, config.support_distance)
    # A person grows only by 2D people no cluster took, so growing never steals a later cluster's view.
    used = np.zeros_like(observations.present)
    for members in clusters:
        for view, person in members.items():
            used[view, person] = True
    people: list[Person3D] = []
    every_joints, every_view_counts = triangulate_members(observations, clusters, config.inlier_distance)
    every_support = fit_errors(every_joints, observations, config.min_common_joints)  # (M, C, K)
    for members, joints, view_counts, support in zip(clusters, every_joints, every_view_counts, every_support):
        grown = _grow(support, members, used, config.support_distance)
        if grown != members:
            members = grown
            for view, person in members.items():
                used[view, person] = True
            (joints,), (view_counts,) = triangulate_members(observations, [members], config.inlier_distance)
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


def _grow(errors: np.ndarray, members: dict[int, int], used: np.ndarray, support_distance: float) -> dict[int, int]:
    """members plus, in each view without one, the best-fitting 2D person not taken by another person
    that fits its triangulated skeleton: errors (C, K) its `fit_errors`, used (C, K) the taken."""
    errors = np.where(used, np.inf, errors)
    grown = dict(members)
    for view in range(len(errors)):
        if view not in grown and errors[view].size and errors[view].min() < support_distance:
            grown[view] = int(errors[view].argmin())
    return dict(sorted(grown.items()))

"""Everyone in full-frame bottom-up heatmaps (one map per joint holds every person's peak, as OpenPose
gives them, without its part affinity fields): per-view 2D people grouped from the rig's geometry alone.

1. Candidates: per view and joint, the heatmap's local maxima above a score, sub-pixel, in image px.
2. 3D joints: per joint type, the candidates of different views are matched by triangulation
   consistency, with the association's proposals, fit errors and greedy support
   (`association.py`) on one-joint "people": a true joint is supported by every view that sees it,
   a chance match of two people's joints along an epipolar line by its own two views only.
3. Skeletons: the 3D joints are assembled into people along the skeleton tree from its root (the
   torso) outwards. Each joint type in turn is given to the people so far by an optimal assignment
   (`_assignment_cost`: people whose nearest known relative in the tree is fewest limbs away
   first, then the body nearest the candidate, its closest relatives counting most), gated by
   generic human limb-length ranges: a limb within its range, any two joints within the summed
   longest limbs between them. A joint nobody can take starts a person, so one missing torso
   joint does not lose a person; people with too few joints are dropped at the end.
4. Each person's supporting candidates are its 2D person in each view, in the skeleton's joint
   order, for `associate_frame`.

`person_masked_heatmaps` then cuts one person's heatmaps out of the full-frame maps, so that
another person's peak cannot pull its pictorial structures.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.ndimage import center_of_mass, label, maximum_filter
from scipy.optimize import linear_sum_assignment

from harvest_tasks.errors import HarvestError
from harvest_tasks.fusion.peaks import apply_affine, invert_affine, subpixel_offsets
from harvest_tasks.geometry.camera import CameraGroup
from harvest_tasks.multiperson.association import (
    Observations,
    fit_errors,
    greedy_clusters,
    pair_proposals,
    triangulate_observations,
    view_observations,
)
from storage_schemas.configs import BottomUpConfig
from storage_schemas.skeleton import Skeleton

SIDES = ("left_", "right_")


def joint_candidates(heatmaps: np.ndarray, roi: np.ndarray, min_score: float, nms_radius: int = 1) -> list[np.ndarray]:
    """Every joint's peaks in one view's full-frame heatmaps.

    heatmaps (J, H, W), roi (2, 3) image -> heatmap affine -> per joint an (N_j, 3) array of image
    x, y px and score, best first: the local maxima of the map (the maximum of their
    (2 nms_radius + 1)^2 window, one per plateau, none closer than nms_radius to a better one)
    scoring above `min_score`, refined to sub-pixel (`subpixel_offsets`).
    """
    maps = np.asarray(heatmaps, dtype=np.float32)
    if maps.ndim != 3 or np.shape(roi) != (2, 3):
        raise HarvestError(f"bottom-up heatmaps: need (J, H, W) maps and a (2, 3) roi, got {maps.shape} and "
                           f"{np.shape(roi)}")
    window = 2 * nms_radius + 1
    peaks = (maps == maximum_filter(maps, size=(1, window, window), mode="constant", cval=-np.inf)) & (maps > min_score)
    image_from_heatmap = invert_affine(np.asarray(roi, dtype=np.float64))
    candidates = []
    for joint, peak in enumerate(peaks):
        v, u = _plateau_centres(peak)
        order = np.argsort(-maps[joint, v, u], kind="stable")
        v, u = v[order], u[order]
        # Equal maxima closer than the window that do not touch: the best, then the first, stays.
        keep: list[int] = []
        for i in range(len(u)):
            if all(max(abs(u[i] - u[k]), abs(v[i] - v[k])) > nms_radius for k in keep):
                keep.append(i)
        v, u = v[keep], u[keep]
        offsets = subpixel_offsets(np.broadcast_to(maps[joint], (len(u),) + maps.shape[1:]), u, v)
        pixels = apply_affine(image_from_heatmap, np.stack([u, v], axis=-1) + offsets.astype(np.float64))
        candidates.append(np.concatenate([pixels.reshape(-1, 2), maps[joint, v, u, None]], axis=-1))
    return candidates


def _plateau_centres(peak: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One cell per touching group of peak cells (H, W) bool (a plateau: every cell of a flat top is
    a maximum of its window): the cell nearest the group's centroid -> rows v, columns u."""
    labels, count = label(peak, structure=np.ones((3, 3)))
    v, u = np.nonzero(peak)
    if not count:
        return v, u
    centroids = np.array(center_of_mass(peak, labels, np.arange(1, count + 1))).reshape(-1, 2)
    group = labels[v, u] - 1
    off_centre = np.hypot(v - centroids[group, 0], u - centroids[group, 1])
    first = np.unique(group[np.lexsort((off_centre, group))], return_index=True)[1]
    chosen = np.lexsort((off_centre, group))[first]
    return v[chosen], u[chosen]


def match_joint(candidates: Sequence[np.ndarray], rig: CameraGroup, config: BottomUpConfig) -> tuple[np.ndarray,
                                                                                                    np.ndarray]:
    """One joint type's 3D candidates from its 2D candidates in every view.

    candidates: per camera of `rig` an (N_v, 3) array (x, y px, score) -> points (M, 3) world, each
    the weighted DLT of its members, and members (M, C) int: the candidate of each view it was
    triangulated from, -1 in the others (at least two views each; a candidate serves one point).
    """
    num_cameras = len(rig)
    views = [np.asarray(view, dtype=np.float64).reshape(-1, 1, 3) for view in candidates]
    if sum(len(view) > 0 for view in views) < 2:
        return np.zeros((0, 3)), np.zeros((0, num_cameras), dtype=np.int64)
    # Each candidate is a one-joint person: the association's geometry is then the per-joint match.
    observations = view_observations(views, rig, config.min_score)
    pairs, proposals = pair_proposals(observations)
    errors = fit_errors(proposals, observations, min_common_joints=1)
    clusters = greedy_clusters(pairs, errors, config.match_distance)
    members = np.full((len(clusters), num_cameras), -1, dtype=np.int64)
    for row, cluster in enumerate(clusters):
        members[row, list(cluster)] = list(cluster.values())
    points = _triangulate_members(observations, members)
    # The fit to all members can move away from one of them (rare): that one no longer sees the joint.
    refit = fit_errors(points[:, None], observations, min_common_joints=1)  # (M, C, K)
    rows, cameras = np.nonzero(members >= 0)
    far = refit[rows, cameras, members[rows, cameras]] >= config.match_distance
    members[rows[far], cameras[far]] = -1
    seen = (members >= 0).sum(-1) >= 2
    members = members[seen]
    return _triangulate_members(observations, members), members


def _triangulate_members(observations: Observations, members: np.ndarray) -> np.ndarray:
    """(M, 3) weighted DLT of each row of members (M, C) from its member views' normalized candidates."""
    cameras = np.arange(members.shape[1])
    taken = members.T >= 0  # (C, M)
    index = np.maximum(members.T, 0)
    normalized = np.where(taken[..., None], observations.normalized[cameras[:, None], index, 0], np.nan)
    weights = np.where(taken, observations.scores[cameras[:, None], index, 0], 0.0)
    return triangulate_observations(observations, normalized, weights).reshape(-1, 3)


def limb_length_ranges(skeleton: Skeleton, config: BottomUpConfig) -> np.ndarray:
    """(J, 2) shortest and longest plausible length of the limb from each joint's parent, NaN at the root."""
    def kind(name: str) -> str:
        return next((name[len(side):] for side in SIDES if name.startswith(side)), name)

    ranges = np.full((skeleton.num_joints, 2), np.nan)
    for parent, child in skeleton.edges:
        a, b = kind(parent), kind(child)
        ranges[skeleton.index(child)] = config.limb_ranges.get(f"{a}-{b}", config.limb_ranges.get(
            f"{b}-{a}", config.default_limb_range))
    return ranges


def tree_distances(skeleton: Skeleton, ranges: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Between every two joints along the skeleton tree: hops (J, J) int, the number of limbs;
    shortest (J, J), a limb's shortest length (0 for joints further apart, who may be anywhere near
    each other); longest (J, J), the summed longest lengths of the limbs between. ranges from
    `limb_length_ranges`."""
    num_joints = skeleton.num_joints
    neighbours: dict[int, list[tuple[int, float]]] = {j: [] for j in range(num_joints)}
    for child, parent in enumerate(skeleton.parents):
        if parent >= 0:
            neighbours[parent].append((child, ranges[child, 1]))
            neighbours[child].append((parent, ranges[child, 1]))
    hops = np.zeros((num_joints, num_joints), dtype=np.int64)
    longest = np.zeros((num_joints, num_joints))
    for start in range(num_joints):
        frontier, seen = [start], {start}
        while frontier:
            node = frontier.pop()
            for other, length in neighbours[node]:
                if other not in seen:
                    seen.add(other)
                    hops[start, other] = hops[start, node] + 1
                    longest[start, other] = longest[start, node] + length
                    frontier.append(other)
    shortest = np.zeros((num_joints, num_joints))
    for child, parent in enumerate(skeleton.parents):
        if parent >= 0:
            shortest[parent, child] = shortest[child, parent] = ranges[child, 0]
    return hops, shortest, longest


def _tree_order(skeleton: Skeleton) -> list[int]:
    """Joint indices breadth first from the root: the torso, then outwards."""
    order = [skeleton.index(skeleton.root)]
    for joint in order:
        order.extend(child for child, parent in enumerate(skeleton.parents) if parent == joint)
    return order


def _assignment_cost(distance: np.ndarray, known: np.ndarray, hops: np.ndarray, longest: np.ndarray) -> np.ndarray:
    """(K, M) cost of giving each person each candidate of one joint: first the limbs from the
    candidate's joint to the person's nearest known joint in the tree (a nearer relative says more),
    then the mean over the person's known joints, weighted by 1 / limbs, of the distance in units of
    the longest plausible one (the nearest body wins, its own relatives counting most).

    distance (K, M, J) candidate to each person's joints, known (K, J), hops (J,) and longest (J,) from
    the candidate's joint to each joint (`tree_distances`, widened by the tolerance).
    """
    nearest = np.where(known, hops, len(hops)).min(-1)  # (K,)
    weight = np.where(known, 1.0 / np.maximum(hops, 1), 0.0)[:, None]  # (K, 1, J)
    ratio = np.where(weight > 0, distance / longest, 0.0)
    return nearest[:, None] + (weight * ratio).sum(-1) / weight.sum(-1)


def assemble_people(points: Sequence[np.ndarray], skeleton: Skeleton, config: BottomUpConfig) -> np.ndarray:
    """3D joint candidates grouped into skeletons.

    points: per joint of `skeleton` an (M_j, 3) array of that joint's 3D candidates -> (K, J) int,
    each person's candidate of each joint (-1 where it has none), in the order they were started:
    people with at least `config.min_joints` joints only, at most `config.max_people` (the most joints).
    """
    hops, shortest, longest = tree_distances(skeleton, limb_length_ranges(skeleton, config))
    num_joints = skeleton.num_joints
    assigned = np.zeros((0, num_joints), dtype=np.int64)
    positions = np.zeros((0, num_joints, 3))
    for joint in _tree_order(skeleton):
        candidates = np.asarray(points[joint], dtype=np.float64).reshape(-1, 3)
        taken = np.zeros(len(candidates), dtype=bool)
        if len(assigned) and len(candidates):
            known = assigned >= 0  # (K, J)
            distance = np.linalg.norm(positions[:, None] - candidates[None, :, None], axis=-1)  # (K, M, J)
            low, high = shortest[joint] - config.limb_tolerance, longest[joint] + config.limb_tolerance
            plausible = ((distance >= low) & (distance <= high)) | ~known[:, None]
            feasible = plausible.all(-1)
            cost = _assignment_cost(distance, known, hops[joint], high)
            # Infeasible pairs cost more than any whole feasible assignment: as many joints as can be placed are.
            rows, cols = linear_sum_assignment(np.where(feasible, cost, (num_joints + 2.0) * cost.size))
            accepted = feasible[rows, cols]
            assigned[rows[accepted], joint] = cols[accepted]
            positions[rows[accepted], joint] = candidates[cols[accepted]]
            taken[cols[accepted]] = True
        new = np.flatnonzero(~taken)
        started = np.full((len(new), num_joints), -1, dtype=np.int64)
        started[:, joint] = new
        placed = np.full((len(new), num_joints, 3), np.nan)
        placed[:, joint] = candidates[new]
        assigned, positions = np.concatenate([assigned, started]), np.concatenate([positions, placed])
    counts = (assigned >= 0).sum(-1)
    kept = np.flatnonzero(counts >= config.min_joints)
    return assigned[np.sort(kept[np.argsort(-counts[kept], kind="stable")[:config.max_people]])]


def bottom_up_people(candidates: Sequence[Sequence[np.ndarray]], rig: CameraGroup, skeleton: Skeleton,
                     config: BottomUpConfig = BottomUpConfig()) -> list[np.ndarray]:
    """Each view's 2D people from every view's joint candidates, grouped by the rig's geometry.

    candidates[c][j]: view c's (N, 3) candidates (x, y px, score) of joint j (`joint_candidates`),
    views in the rig's order and joints in the skeleton's -> per view a (K_v, J, 3) float64 array of
    2D people (x, y px, score; NaN where the joint is not assigned), one row per assembled 3D person
    seen there with at least `config.min_view_joints` joints, in the same person order in every view.
    """
    num_cameras, num_joints = len(rig), skeleton.num_joints
    if len(candidates) != num_cameras or any(len(view) != num_joints for view in candidates):
        raise HarvestError(f"bottom-up candidates: need {num_cameras} views of {num_joints} joints, got "
                           f"{[len(view) for view in candidates]}")
    views = [[np.asarray(joint, dtype=np.float64).reshape(-1, 3) for joint in view] for view in candidates]
    points, members = zip(*(match_joint([view[joint] for view in views], rig, config) for joint in range(num_joints)))
    people = assemble_people(points, skeleton, config)  # (K, J)
    people2d = np.full((num_cameras, len(people), num_joints, 3), np.nan)
    for joint in range(num_joints):
        for person in np.flatnonzero(people[:, joint] >= 0):
            for camera, index in enumerate(members[joint][people[person, joint]]):
                if index >= 0:
                    people2d[camera, person, joint] = views[camera][joint][index]
    seen = np.isfinite(people2d[..., 0]).sum(-1) >= config.min_view_joints  # (C, K)
    return [people2d[camera, seen[camera]] for camera in range(num_cameras)]


def person_masked_heatmaps(heatmaps: np.ndarray, rois: np.ndarray, own: np.ndarray, others: np.ndarray,
                           config: BottomUpConfig = BottomUpConfig()) -> np.ndarray:
    """One person's heatmaps cut out of full-frame bottom-up ones.

    heatmaps (C, J, H, W), rois (C, 2, 3) image -> heatmap affines, own (C, J, 3) this person's 2D
    joints (x, y px, score; NaN where it has none), others (C, K, J, 3) the other 2D people of each
    view -> (C, J, H, W) float32: each joint's map where a cell's centre is nearer (image px) to the
    person's own joint than to any other person's same joint, and within `config.mask_radius`
    heatmap cells of it; zero elsewhere and in a view where the person lacks the joint.
    """
    heatmaps = np.asarray(heatmaps)
    num_cameras, num_joints, height, width = heatmaps.shape
    rois, own, others = (np.asarray(a, dtype=np.float64) for a in (rois, own, others))
    if rois.shape != (num_cameras, 2, 3) or own.shape != (num_cameras, num_joints, 3) or (
            others.ndim != 4 or others.shape[0] != num_cameras or others.shape[2:] != (num_joints, 3)):
        raise HarvestError(f"person heatmaps: heatmaps {heatmaps.shape} need rois (C, 2, 3), own (C, J, 3) and "
                           f"others (C, K, J, 3), got {rois.shape}, {own.shape} and {others.shape}")
    v, u = np.mgrid[0:height, 0:width]
    cells = apply_affine(invert_affine(rois)[:, None, None], np.stack([u, v], axis=-1).astype(np.float64))  # (C,H,W,2)
    cell_px = 1.0 / np.sqrt(np.abs(np.linalg.det(rois[:, :, :2])))  # (C,) image px per heatmap cell

    def distance(joints: np.ndarray) -> np.ndarray:
        """joints (C, J, 2) -> (C, J, H, W) image px from every cell, inf where NaN."""
        offsets = cells[:, None] - joints[:, :, None, None, :]
        return np.nan_to_num(np.linalg.norm(offsets, axis=-1), nan=np.inf)

    own_distance = distance(own[..., :2])  # (C, J, H, W)
    nearest_other = np.full_like(own_distance, np.inf)
    for other in range(others.shape[1]):  # one person at a time: memory of one person's maps
        np.minimum(nearest_other, distance(others[:, other, :, :2]), out=nearest_other)
    keep = (own_distance < nearest_other) & (own_distance <= config.mask_radius * cell_px[:, None, None, None])
    return np.where(keep, heatmaps, 0).astype(np.float32)

"""Everyone in full-frame bottom-up heatmaps (one map per joint holds every person's peak, as OpenPose
gives them, without its part affinity fields): per-view 2D people found in 3D from the rig's geometry.

1. Candidates: per view and joint, the heatmap's local maxima above a score, sub-pixel, in image px.
2. 3D joints: per joint type, the candidates of different views are matched by triangulation
   consistency, with the association's proposals, fit errors and greedy support
   (`pair_proposals.py`, `reprojection_fit.py`, `greedy_selection.py`) on one-joint "people": a true joint is supported by every view that sees it,
   a chance match of two people's joints along an epipolar line by its own two views only.
3. People: the 3D joints are assembled into people in 3D (`assembly.py`): along the skeleton tree
   from its root by optimal assignments (the default), or torso first, the previous frame's people
   first (`assembly = "torso"`).
4. Each person's supporting candidates are its 2D person in each view, in the skeleton's joint
   order, for `associate_frame`.

`view_people_crops` then cuts each view's 2D person its heatmaps out of the full-frame maps onto a
crop around it, so that another person's peak cannot pull its pictorial structures.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np
from scipy.ndimage import center_of_mass, label

from storage_schemas.errors import HarvestError
from harvest_tasks.fusion.peaks import apply_affine, invert_affine, ordered_bits, subpixel_offsets
from harvest_tasks.geometry.camera import CameraGroup
from harvest_tasks.multiperson.assembly import Assembler, JointCandidates, tree_assembly
from harvest_tasks.multiperson.greedy_selection import greedy_clusters
from harvest_tasks.multiperson.observations import Observations, triangulate_observations, view_observations
from harvest_tasks.multiperson.pair_proposals import pair_proposals
from harvest_tasks.multiperson.reprojection_fit import depth_distances
from storage_schemas.configs import BottomUpConfig, PersonPSConfig
from storage_schemas.skeleton import Skeleton

def joint_candidates(heatmaps: np.ndarray, roi: np.ndarray, min_score: float, nms_radius: int = 1,
                     most: int | None = None) -> list[np.ndarray]:
    """Every joint's peaks in one view's full-frame heatmaps.

    heatmaps (J, H, W), roi (2, 3) image -> heatmap affine -> per joint an (N_j, 3) array of image
    x, y px and score, best first: the local maxima of the map (the maximum of their
    (2 nms_radius + 1)^2 window, one per plateau, none closer than nms_radius to a better one)
    scoring above `min_score`, refined to sub-pixel (`subpixel_offsets`); the `most` best only, when
    given (a map of noise can hold thousands, and the matching across views is quadratic in them).
    """
    maps = np.asarray(heatmaps)
    if maps.dtype not in (np.float16, np.float32):
        maps = maps.astype(np.float32)
    if maps.ndim != 3 or np.shape(roi) != (2, 3):
        raise HarvestError(f"bottom-up heatmaps: need (J, H, W) maps and a (2, 3) roi, got {maps.shape} and "
                           f"{np.shape(roi)}")
    joints, rows, columns = local_maxima(maps, min_score, nms_radius)
    picked: list[tuple[np.ndarray, np.ndarray]] = []
    for joint in range(len(maps)):
        mine = joints == joint
        v, u = rows[mine], columns[mine]
        if _touching(v, u):
            peak = np.zeros(maps.shape[1:], bool)
            peak[v, u] = True
            v, u = _plateau_centres(peak)
        order = np.argsort(-maps[joint, v, u].astype(np.float32), kind="stable")
        v, u = v[order], u[order]
        # Equal maxima closer than the window that do not touch: the best, then the first, stays.
        keep: list[int] = []
        for i in range(len(u)):
            if most is not None and len(keep) == most:
                break
            if all(max(abs(u[i] - u[k]), abs(v[i] - v[k])) > nms_radius for k in keep):
                keep.append(i)
        picked.append((v[keep], u[keep]))
    counts = [len(v) for v, _ in picked]
    joint = np.repeat(np.arange(len(maps)), counts)
    v = np.concatenate([v for v, _ in picked]).astype(np.int64)
    u = np.concatenate([u for _, u in picked]).astype(np.int64)
    # Every joint's candidates refined and mapped to the image at once.
    pixels = apply_affine(invert_affine(np.asarray(roi, dtype=np.float64)),
                          np.stack([u, v], axis=-1) + _peak_offsets(maps, joint, u, v))
    found = np.concatenate([pixels.reshape(-1, 2), maps[joint, v, u, None].astype(np.float32)], axis=-1)
    candidates = np.split(found, np.cumsum(counts)[:-1])
    return candidates


def local_maxima(maps: np.ndarray, min_score: float, radius: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """maps (J, H, W) -> joints, rows, columns (N,) of the cells above `min_score` that are the
    maximum of their (2 radius + 1)^2 window (cells past the border do not count), as a max-pool
    with -inf padding finds them. Only the cells above the score are compared with their
    neighbours: they are a few thousand of a frame's millions, so this costs one threshold pass."""
    height, width = maps.shape[1:]
    joints, rows, columns = np.unravel_index(_cells_above(maps, min_score), maps.shape)
    values = maps[joints, rows, columns]
    best = np.ones(len(values), bool)
    for dv in range(-radius, radius + 1):
        for du in range(-radius, radius + 1):
            if dv or du:
                row, column = rows + dv, columns + du
                inside = (row >= 0) & (row < height) & (column >= 0) & (column < width)
                neighbour = maps[joints, np.clip(row, 0, height - 1), np.clip(column, 0, width - 1)]
                best &= ~inside | (values >= neighbour)
    return joints[best], rows[best], columns[best]


def _peak_offsets(maps: np.ndarray, joint: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N, 2) float64 sub-pixel offsets (`subpixel_offsets`) of the peaks (u, v) (N,) of the maps
    (J, H, W) `joint` (N,), from the 3 x 3 cells around each in float32: a whole frame's maps (often
    float16) are not converted, only the few cells the parabolas read."""
    height, width = maps.shape[1:]
    steps = np.arange(-1, 2)
    rows = np.clip(v[:, None, None] + steps[None, :, None], 0, height - 1)
    columns = np.clip(u[:, None, None] + steps[None, None, :], 0, width - 1)
    patches = maps[joint[:, None, None], rows, columns].astype(np.float32)  # (N, 3, 3), the peak at (1, 1)
    centre = np.ones(len(u), np.int64)
    offsets = subpixel_offsets(patches, centre, centre).astype(np.float64)
    # At the map's border the parabola has no neighbour: no offset, as subpixel_offsets on the map.
    offsets[:, 0] *= (u > 0) & (u < width - 1)
    offsets[:, 1] *= (v > 0) & (v < height - 1)
    return offsets


def _cells_above(maps: np.ndarray, threshold: float) -> np.ndarray:
    """Flat indices of the cells of float maps (float16 or float32) above `threshold` >= 0,
    compared as `ordered_bits` with the largest map value not above the threshold."""
    floor = np.asarray(threshold, dtype=maps.dtype)
    if float(floor) > threshold:
        floor = np.nextafter(floor, np.asarray(-np.inf, dtype=maps.dtype))
    return np.flatnonzero(ordered_bits(maps) > ordered_bits(floor))


def _touching(v: np.ndarray, u: np.ndarray) -> bool:
    """Whether any two of the cells (v, u) touch (a plateau: equal maxima side by side)."""
    if len(v) < 2:
        return False
    gap = np.maximum(np.abs(v[:, None] - v[None]), np.abs(u[:, None] - u[None]))
    np.fill_diagonal(gap, 2)
    return bool((gap <= 1).any())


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


def view_people_crops(heatmaps: np.ndarray, roi: np.ndarray, people: np.ndarray,
                      config: BottomUpConfig = BottomUpConfig(),
                      crop: PersonPSConfig = PersonPSConfig(),
                      grouped: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Every 2D person's crop of one view: heatmaps (J, H, W), roi (2, 3), people (K, J, 3) the view's
    2D people (NaN rows past them), grouped (K, J) bool whether the grouping found each person's
    joints in 3D (`view_crop`) -> crops (K, J, S, S) float32 and their rois (K, 2, 3), NaN for a
    row without a person: `view_crop` of each person against all the others."""
    people = np.asarray(people, dtype=np.float64)
    size = crop.heatmap_size
    crops = np.zeros((len(people), people.shape[1], size, size), np.float32)
    crop_rois = np.full((len(people), 2, 3), np.nan)
    for k in np.flatnonzero(np.isfinite(people[..., :2]).all(-1).any(-1)):
        crops[k], crop_rois[k] = view_crop(heatmaps, roi, people[k], np.delete(people, k, axis=0), config, crop,
                                           None if grouped is None else grouped[k])
    return crops, crop_rois


def view_crop(heatmaps: np.ndarray, roi: np.ndarray, own: np.ndarray, others: np.ndarray,
              config: BottomUpConfig = BottomUpConfig(),
              crop: PersonPSConfig = PersonPSConfig(),
              grouped: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One person's heatmaps of one view, on a crop around it.

    heatmaps (J, H, W), roi (2, 3) image -> heatmap affine, own (J, 3) the person's 2D joints there
    (x, y px, score; NaN where it has none, at least one seen), others (K, J, 3) the view's other 2D
    people, grouped (J,) bool whether the grouping found each of the person's joints in 3D (in
    any view; None: those it has in this view) -> crop (J, S, S) float32 and its roi (2, 3). A cell
    keeps the full-frame map's value where it is nearer (image px) to the person's own joint than
    to any other person's same joint, and within `config.mask_radius` full-frame cells of it. For
    a joint the grouping did not find (with `config.unowned_evidence`), the cells inside the
    person's own box farther than twice that radius from every other person's same joint; zero
    elsewhere: a joint the grouping found in other views only stays blank here, as the views
    that saw it place it.

    The crop is a square of S = `crop.heatmap_size` cells around the person's own joints
    (`crop.crop_margin` of their extent on each side), at the full-frame maps' own resolution where
    that covers them (a copy of the cells, no resampling) and coarser, sampled bilinearly, where
    the person is larger: the PS then samples S^2 cells per map, not the whole frame's. The kept
    cells' peaks are then widened to `crop.heatmap_sigma` crop cells where narrower (`_widened`).
    """
    size = crop.heatmap_size
    out = np.zeros((heatmaps.shape[0], size, size), np.float32)
    seen = np.isfinite(own[:, :2]).all(-1)
    joints_uv = apply_affine(roi, own[:, :2])  # (J, 2) full-frame cells, NaN where unseen
    low, high = joints_uv[seen].min(0), joints_uv[seen].max(0)
    scale = max(float((high - low).max()) * (1 + 2 * crop.crop_margin) / size, 1.0)
    origin = (low + high) / 2 - scale * (size - 1) / 2
    if scale == 1.0:
        origin = np.round(origin)  # whole cells: the crop is a copy of the full-frame cells
    # crop cell (i, k) <- full-frame cell origin + scale (i, k); the crop's roi composes that.
    crop_roi = np.concatenate([roi[:, :2] / scale, ((roi[:, 2] - origin) / scale)[:, None]], axis=1)
    cell_px = 1.0 / np.sqrt(abs(np.linalg.det(roi[:, :2])))
    image_from_heatmap = invert_affine(roi)
    # Only cells within mask_radius of the own joint can be kept: each seen joint's window of
    # them, all joints at once (jw, the seen joints; r, q the window's rows and columns).
    reach = int(np.ceil(config.mask_radius / scale)) + 1
    joints = np.flatnonzero(seen)
    offsets = np.arange(-reach, reach + 1)
    centre = np.rint((joints_uv[joints] - origin) / scale).astype(np.int64)  # (jw, 2) crop cells
    columns, rows = centre[:, 0, None] + offsets, centre[:, 1, None] + offsets  # (jw, w)
    samples = _bilinear_windows(heatmaps, joints, origin[1] + scale * rows, origin[0] + scale * columns)
    u = np.broadcast_to((origin[0] + scale * columns)[:, None, :], samples.shape)
    v = np.broadcast_to((origin[1] + scale * rows)[:, :, None], samples.shape)
    cells_px = apply_affine(image_from_heatmap, np.stack([u, v], axis=-1))  # (jw, w, w, 2)
    own_distance = np.linalg.norm(cells_px - own[joints, None, None, :2], axis=-1)
    nearest_other = np.full_like(own_distance, np.inf)
    for other in others[:, joints, :2]:  # (jw, 2) one other person's joints, NaN where unseen
        distance = np.linalg.norm(cells_px - other[:, None, None], axis=-1)
        np.fmin(nearest_other, distance, out=nearest_other)  # fmin: a NaN (unseen) joint is no rival
    keep = (own_distance < nearest_other) & (own_distance <= config.mask_radius * cell_px)
    inside = ((rows >= 0) & (rows < size))[:, :, None] & ((columns >= 0) & (columns < size))[:, None, :]
    kept = keep & inside
    index = np.nonzero(kept)
    out[joints[index[0]], rows[index[0], index[1]], columns[index[0], index[2]]] = samples[kept]
    # Only a joint the grouping found nowhere: where other views place it, this view's unowned
    # cells add more spurious peaks and other people's missed joints than help (the synthetic
    # scenes, docs/method.md).
    missing = np.flatnonzero(~(seen if grouped is None else np.asarray(grouped, bool) | seen))
    if config.unowned_evidence and len(missing):
        # Whatever of its map in the crop no other person's same joint owns (farther than twice
        # mask_radius from it), for the PS to find.
        whole = np.broadcast_to(np.arange(size), (len(missing), size))
        samples = _bilinear_windows(heatmaps, missing, origin[1] + scale * whole, origin[0] + scale * whole)
        grid = origin + scale * np.stack(np.meshgrid(np.arange(size), np.arange(size)), axis=-1)  # (S, S, 2) u, v
        cells_px = apply_affine(image_from_heatmap, grid)
        nearest_other = np.full(samples.shape, np.inf)
        for other in others[:, missing, :2]:
            np.fmin(nearest_other, np.linalg.norm(cells_px[None] - other[:, None, None], axis=-1), out=nearest_other)
        # ... and only inside the person's own box in the view, where its own joints are.
        box_low = (low - origin) / scale - config.mask_radius / scale
        box_high = (high - origin) / scale + config.mask_radius / scale
        crop_cells = np.stack(np.meshgrid(np.arange(size), np.arange(size)), axis=-1)
        in_box = ((crop_cells >= box_low) & (crop_cells <= box_high)).all(-1)
        # Twice the radius: the tails of another person's peak are its too.
        unowned = (nearest_other > 2 * config.mask_radius * cell_px) & in_box[None]
        out[missing] = np.where(unowned, samples, 0)
    return _widened(out, crop.heatmap_sigma), crop_roi


def _widened(maps: np.ndarray, sigma: float) -> np.ndarray:
    """maps (J, S, S), each map's peak widened to about `sigma` cells where it is narrower, its
    maximum kept. A bottom-up model's peak (a few image pixels) on a crop coarser than its maps is
    narrower than the PS grid's voxels and falls between the voxel centres its unaries are sampled
    at; the keypoint path draws its peaks `person_heatmaps.heatmap_sigma` wide. A peak's own width
    is read off the map at its maximum (a Gaussian's ratio to its neighbours), and the blur adds
    only what is missing: a map already that wide is left as it is. The blur is scipy's
    `gaussian_filter` (constant mode, truncated at 3 sigma) as a band matrix, all maps at once."""
    out = np.array(maps, dtype=np.float32)
    num_maps, size = maps.shape[0], maps.shape[-1]
    flat = out.reshape(num_maps, -1)
    top = flat.max(axis=1)
    v, u = np.divmod(flat.argmax(axis=1), size)
    neighbour_sum, neighbour_count = np.zeros(num_maps), np.zeros(num_maps)
    for dv, du in ((0, -1), (0, 1), (-1, 0), (1, 0)):
        inside = (v + dv >= 0) & (v + dv < size) & (u + du >= 0) & (u + du < size)
        neighbour_sum += np.where(inside, out[np.arange(num_maps), np.clip(v + dv, 0, size - 1),
                                              np.clip(u + du, 0, size - 1)], 0.0)
        neighbour_count += inside
    ratio = np.clip(neighbour_sum / np.maximum(neighbour_count, 1) / np.maximum(top, 1e-30), 1e-6, 1 - 1e-6)
    ratio = np.where(neighbour_count > 0, ratio, 1e-6)
    own_width = np.sqrt(-0.5 / np.log(ratio))
    blur = np.sqrt(np.maximum(sigma**2 - own_width**2, 0.0))
    widen = np.flatnonzero((top > 0) & (blur >= 0.25))  # a blur under a quarter cell moves nothing
    if not len(widen):
        return out
    # The blur to a hundredth of a cell: maps of one peak width share one band matrix.
    blurs, which = np.unique(np.round(blur[widen], 2), return_inverse=True)
    band = np.stack([_gaussian_band(float(b), size) for b in blurs])[which.ravel()]  # (n, S, S), symmetric
    blurred = band @ out[widen] @ band
    peak = np.maximum(blurred.reshape(len(widen), -1).max(axis=1), 1e-30)
    out[widen] = (blurred * (top[widen] / peak)[:, None, None]).astype(np.float32)
    return out


@functools.lru_cache(maxsize=1024)
def _gaussian_band(sigma: float, size: int) -> np.ndarray:
    """(S, S) float32, the matrix of scipy's 1D `gaussian_filter` (constant mode, zero outside, the
    kernel truncated at radius int(3 sigma + 0.5) and normalised over it); cached, as a session's
    crops share a few widths (read-only: shared between calls)."""
    radius = int(3.0 * sigma + 0.5)
    offset = np.arange(size)[:, None] - np.arange(size)[None]
    steps = np.arange(-radius, radius + 1)
    weights = np.exp(-0.5 * (offset / sigma) ** 2) * (np.abs(offset) <= radius)
    band = (weights / np.exp(-0.5 * (steps / sigma) ** 2).sum()).astype(np.float32)
    band.flags.writeable = False
    return band


def _bilinear_windows(maps: np.ndarray, joints: np.ndarray, rows: np.ndarray, columns: np.ndarray) -> np.ndarray:
    """maps (J, H, W) sampled bilinearly on one window per joint: joints (N,), rows (N, R) and
    columns (N, Q) fractional map positions -> (N, R, Q) float32, zero outside the map. Whole-cell
    positions give the cells themselves. Gathers before widening to float32: the maps may be a
    whole frame of float16."""
    height, width = maps.shape[-2:]
    row_base, column_base = np.floor(rows).astype(np.int64), np.floor(columns).astype(np.int64)
    row_fraction, column_fraction = rows - row_base, columns - column_base
    out = np.zeros((len(joints), rows.shape[1], columns.shape[1]), np.float32)
    for row_step, row_weight in ((0, 1 - row_fraction), (1, row_fraction)):
        row = row_base + row_step
        row_weight = np.where((row >= 0) & (row < height), row_weight, 0.0)
        for column_step, column_weight in ((0, 1 - column_fraction), (1, column_fraction)):
            column = column_base + column_step
            column_weight = np.where((column >= 0) & (column < width), column_weight, 0.0)
            values = maps[joints[:, None, None], np.clip(row, 0, height - 1)[:, :, None],
                          np.clip(column, 0, width - 1)[:, None, :]].astype(np.float32)
            out += values * (row_weight[:, :, None] * column_weight[:, None, :]).astype(np.float32)
    return out

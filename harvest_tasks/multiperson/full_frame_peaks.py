"""Every joint's candidates in one view's full-frame bottom-up heatmaps (one map per joint holds
every person's peak): the map's local maxima above a score, one per plateau, refined to sub-pixel
and mapped to image pixels (`joint_candidates`), the first step of the bottom-up grouping
(`bottom_up.py`).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import center_of_mass, label

from storage_schemas.errors import HarvestError
from harvest_tasks.fusion.peaks import apply_affine, invert_affine, ordered_bits, subpixel_offsets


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

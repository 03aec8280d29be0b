"""The association's proposals: every pair of 2D people seen by two different views, triangulated
joint by joint by DLT (`pair_proposals`) and kept where it fits both its own 2D people
(`own_fits`).

All the pairs of two views are first triangulated at once by linear least squares, a few array
operations on (people of one view, people of the other, joints) blocks (`normal_equations`,
`least_squares_points`, `least_squares_fits`); only the pairs whose least-squares points fit both
views within SCREEN_MARGIN support distances go on to the DLT, an SVD per joint
(`screened_pairs`). On ordinary frames this keeps every pair the DLT would keep (the tests
compare with triangulating every pair), and a frame of 80 2D people per view in 4 views (40,000
pairs, most of them chance) costs about half a second of processor time instead of 40 s and more
(`harvest bench association`).
"""

from __future__ import annotations

import numpy as np

from harvest_tasks.multiperson.observations import Observations, triangulate_observations
from harvest_tasks.multiperson.reprojection_fit import depth_distances, median_fit

# A pair of 2D people is triangulated by DLT only where its least-squares points fit both its views
# within this many support distances: the two differ by a small fraction of a support distance
# wherever the DLT's fit (on ordinary frames every pair that fits passes at 1.0 already); a pair the
# DLT fits while least squares does not has joints the DLT put behind a camera, where they do not
# count, a chance match of garbage that no third view supports.
SCREEN_MARGIN = 2.0
# People of one view screened against all of another's at a time: the arrays of a block (16 x K x J)
# stay in the processor's cache, several times faster than one block of all.
SCREEN_BLOCK = 16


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

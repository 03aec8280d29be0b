"""One person seen twice in a frame: a wrong cross-view association can make two 3D people of one
body (each from some of its views). They are merged, not made into two identities.

Two poses of a frame are a double where most of the joints they share (`double_fraction`, at least
`double_min_joints` of them) lie within `double_distance` (10 cm) of each other. Two real people
standing close are not: at 0.2 m apart almost none of their joints are within 10 cm of the
other's same joint, while a double's are within a few cm, so the decision sits far from both."""

from __future__ import annotations

import numpy as np

from storage_schemas.configs import TrackingConfig


def double_pairs(poses: np.ndarray, config: TrackingConfig = TrackingConfig()) -> np.ndarray:
    """(P, P) bool, symmetric, False on the diagonal: which poses (P, J, 3) of one frame are the
    same person seen twice."""
    distance = np.linalg.norm(poses[:, None] - poses[None], axis=-1)  # (P, P, J), NaN where either is unknown
    shared = np.isfinite(distance).sum(-1)
    close = (np.nan_to_num(distance, nan=np.inf) < config.double_distance).sum(-1)
    doubles = (shared >= config.double_min_joints) & (close >= config.double_fraction * np.maximum(shared, 1))
    np.fill_diagonal(doubles, False)
    return doubles


def merge_doubles(poses: np.ndarray, support: np.ndarray | None = None,
                  config: TrackingConfig = TrackingConfig()) -> np.ndarray:
    """(P,) int: for each pose (P, J, 3) of one frame, the pose it is merged into, -1 for the poses
    kept. Doubles group transitively; each group keeps its best pose: the most `support` (P,)
    (e.g. the views behind it; default none), then the most joints known, then the first."""
    count = len(poses)
    merged_into = np.full(count, -1, dtype=np.int64)
    if count < 2:
        return merged_into
    doubles = double_pairs(poses, config)
    group = np.arange(count)
    for a, b in zip(*np.nonzero(np.triu(doubles))):
        low, high = sorted((group[a], group[b]))
        group[group == high] = low
    support = np.zeros(count) if support is None else np.asarray(support, dtype=np.float64)
    known = np.isfinite(poses).all(-1).sum(-1)
    for label in np.unique(group):
        members = np.flatnonzero(group == label)
        if len(members) < 2:
            continue
        best = members[np.lexsort((members, -known[members], -support[members]))[0]]
        merged_into[members[members != best]] = best
    return merged_into

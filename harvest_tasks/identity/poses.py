"""What the identity model measures of 3D poses: distances between poses, how far a pose moved,
its limb lengths. A pose is (J, 3) world coordinates (metres by default), NaN where a joint is
unknown; every measure uses only the joints both poses know."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def pose_distances(first: np.ndarray, second: np.ndarray) -> np.ndarray:
    """(A, B) mean joint distance over the joints each pair shares, poses first (A, J, 3) and
    second (B, J, 3); inf where a pair shares no joint."""
    distance = np.linalg.norm(first[:, None] - second[None], axis=-1)  # (A, B, J)
    common = np.isfinite(distance)
    count = common.sum(-1)
    total = np.where(common, distance, 0.0).sum(-1)
    return np.where(count > 0, total / np.maximum(count, 1), np.inf)


def mean_shift(before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """(..., 3) the mean displacement from poses before (..., J, 3) to after (..., J, 3) over the
    joints both know: the body's move, which a change of pose alone hardly shifts; NaN where they
    share no joint."""
    shift = after - before
    common = np.isfinite(shift).all(-1)
    count = common.sum(-1)[..., None]
    total = np.where(common[..., None], shift, 0.0).sum(-2)
    with np.errstate(invalid="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def limb_lengths(poses: np.ndarray, edges: Sequence[tuple[int, int]]) -> np.ndarray:
    """(..., E) the length of each limb (parent, child) of `edges` in poses (..., J, 3), NaN where
    either end is unknown."""
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    return np.linalg.norm(poses[..., edges[:, 1], :] - poses[..., edges[:, 0], :], axis=-1)


def known_joints(poses: np.ndarray) -> np.ndarray:
    """(...) how many joints of poses (..., J, 3) are known."""
    return np.isfinite(poses).all(-1).sum(-1)

"""The subject's limb lengths, estimated from the session itself (no ground truth; docs/method.md,
Limb lengths)."""

from __future__ import annotations

import numpy as np


def limb_distances(points3d: np.ndarray, parents: tuple[int, ...]) -> np.ndarray:
    """(F, J, 3) joints -> (F, J) distance of each joint to its tree parent (NaN for the root)."""
    distances = np.full(points3d.shape[:2], np.nan)
    for child, parent in enumerate(parents):
        if parent >= 0:
            distances[:, child] = np.linalg.norm(points3d[:, child] - points3d[:, parent], axis=-1)
    return distances


def estimate_limb_lengths(
    points3d: np.ndarray, confident: np.ndarray, parents: tuple[int, ...], joint_names: tuple[str, ...],
    min_frames: int = 5,
) -> tuple[np.ndarray, np.ndarray]:
    """Median limb lengths over frames where both ends of a limb are confident.

    points3d (F, J, 3), confident (F, J) bool. Returns lengths (J,) (entry j is the limb from j's
    parent to j, NaN at the root) and the number of frames each used. A limb with fewer than
    `min_frames` confident frames falls back to every frame where both ends are finite; one with
    none at all is an error naming it.
    """
    distances = limb_distances(points3d, parents)
    finite = np.isfinite(distances)
    lengths = np.full(len(parents), np.nan)
    counts = np.zeros(len(parents), dtype=int)
    for child, parent in enumerate(parents):
        if parent < 0:
            continue
        both = confident[:, child] & confident[:, parent] & finite[:, child]
        if both.sum() < min_frames:
            both = finite[:, child]
        if not both.any():
            raise ValueError(
                f"cannot estimate the limb {joint_names[parent]}-{joint_names[child]}: "
                "no frame sees both ends (check the heatmaps and calibration)"
            )
        lengths[child] = float(np.median(distances[both, child]))
        counts[child] = int(both.sum())
    return lengths, counts

"""3D pose metrics against ground truth. Pure numpy; NaN marks a missing joint (in either pose)
and is left out of every average.

* MPJPE: mean Euclidean distance between predicted and true joints (world units).
* PA-MPJPE: MPJPE after aligning each frame's prediction to the truth by the similarity transform
  (rotation, translation and uniform scale; Umeyama 1991) that minimises the squared error over
  that frame's joints; frames with fewer than 3 joints are left out.
* 3D PCP (percentage of correct parts, strict form, Burenius et al. 2013 / Pavlakos et al. 2017 on
  KTH Football II): a limb is correct in a frame when *both* of its endpoints lie closer to their
  true positions than `alpha` (0.5) times the limb's true length in that frame.
* Per joint: MPJPE of each joint over frames.

`mask` (F, J) bool restricts a metric to some joints (e.g. the harvested `selected` ones): for
PA-MPJPE the alignment uses them too, for PCP a limb counts only where both endpoints are in it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# The limbs of the usual 3D PCP table (upper/lower arms and legs), by COCO-17 joint names.
STANDARD_LIMBS: tuple[tuple[str, str], ...] = (
    ("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"),
    ("right_shoulder", "right_elbow"), ("right_elbow", "right_wrist"),
    ("left_hip", "left_knee"), ("left_knee", "left_ankle"),
    ("right_hip", "right_knee"), ("right_knee", "right_ankle"),
)


def _valid(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if pred.shape != gt.shape or pred.shape[-1] != 3:
        raise ValueError(f"poses must both be (F, J, 3), got {pred.shape} and {gt.shape}")
    valid = np.isfinite(pred).all(-1) & np.isfinite(gt).all(-1)
    if mask is not None:
        valid &= np.asarray(mask, bool)
    return valid


def joint_errors(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """(F, J) distance between predicted and true joints; NaN where missing or masked out."""
    valid = _valid(pred, gt, mask)
    return np.where(valid, np.linalg.norm(np.asarray(pred, np.float64) - np.asarray(gt, np.float64), axis=-1), np.nan)


def _nanmean(values: np.ndarray, axis=None):
    values = np.asarray(values, np.float64)
    count = np.isfinite(values).sum(axis=axis)
    total = np.where(np.isfinite(values), values, 0.0).sum(axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    return float(out) if np.ndim(out) == 0 else out


def mpjpe(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean per-joint position error over all valid (and masked-in) joints of all frames."""
    return _nanmean(joint_errors(pred, gt, mask))


def mpjpe_per_joint(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """(J,) MPJPE of each joint over frames (NaN for a joint never valid)."""
    return _nanmean(joint_errors(pred, gt, mask), axis=0)


def similarity_transform(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(scale s, rotation R (3, 3), translation t) minimising sum |s R source_n + t - target_n|^2
    over points (N, 3), N >= 3 (Umeyama 1991; reflections excluded)."""
    mu_s, mu_t = source.mean(0), target.mean(0)
    xs, xt = source - mu_s, target - mu_t
    covariance = xt.T @ xs / len(source)
    u, d, vt = np.linalg.svd(covariance)
    signs = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        signs[-1] = -1.0
    rotation = u @ np.diag(signs) @ vt
    variance = (xs ** 2).sum() / len(source)
    scale = float((d * signs).sum() / variance) if variance > 0 else 1.0
    return scale, rotation, mu_t - scale * rotation @ mu_s


def procrustes_align(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None,
                     scale: bool = True) -> np.ndarray:
    """(F, J, 3) prediction aligned to the truth frame by frame (see the module doc); the
    transform is fitted on the valid (and masked-in) joints and applied to all; frames with fewer
    than 3 of them are NaN."""
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    valid = _valid(pred, gt, mask)
    out = np.full_like(pred, np.nan)
    for f in range(len(pred)):
        use = valid[f]
        if use.sum() < 3:
            continue
        s, rotation, t = similarity_transform(pred[f, use], gt[f, use])
        if not scale:  # the rotation does not depend on the scale; the translation does
            s, t = 1.0, gt[f, use].mean(0) - rotation @ pred[f, use].mean(0)
        out[f] = s * pred[f] @ rotation.T + t
    return out


def pa_mpjpe(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> float:
    """MPJPE after per-frame similarity (Procrustes with scale) alignment."""
    aligned = procrustes_align(pred, gt, mask)
    return mpjpe(aligned, gt, mask)


def limb_indices(joint_names: Sequence[str], limbs: Sequence[tuple[str, str]]) -> list[tuple[int, int]]:
    names = list(joint_names)
    missing = [n for limb in limbs for n in limb if n not in names]
    if missing:
        raise ValueError(f"limbs name unknown joints {sorted(set(missing))}")
    return [(names.index(a), names.index(b)) for a, b in limbs]


def pcp_per_limb(pred: np.ndarray, gt: np.ndarray, limbs: Sequence[tuple[int, int]], alpha: float = 0.5,
                 mask: np.ndarray | None = None) -> np.ndarray:
    """(L,) fraction of frames in which each limb (a, b) (joint indices) is correct (strict PCP,
    see the module doc); NaN for a limb never valid."""
    errors = joint_errors(pred, gt, mask)
    gt = np.asarray(gt, np.float64)
    out = np.full(len(limbs), np.nan)
    for n, (a, b) in enumerate(limbs):
        length = np.linalg.norm(gt[:, a] - gt[:, b], axis=-1)
        valid = np.isfinite(errors[:, a]) & np.isfinite(errors[:, b]) & np.isfinite(length)
        if valid.any():
            threshold = alpha * length[valid]
            out[n] = float(np.mean((errors[valid, a] < threshold) & (errors[valid, b] < threshold)))
    return out


def pcp(pred: np.ndarray, gt: np.ndarray, limbs: Sequence[tuple[int, int]], alpha: float = 0.5,
        mask: np.ndarray | None = None) -> float:
    """Mean over limbs of `pcp_per_limb`."""
    return _nanmean(pcp_per_limb(pred, gt, limbs, alpha, mask))


def default_pcp_limbs(joint_names: Sequence[str], edges: Sequence[tuple[str, str]]) -> list[tuple[str, str]]:
    """STANDARD_LIMBS where the skeleton has all their joints, else the skeleton's tree edges."""
    names = set(joint_names)
    if all(a in names and b in names for a, b in STANDARD_LIMBS):
        return list(STANDARD_LIMBS)
    return [tuple(e) for e in edges]

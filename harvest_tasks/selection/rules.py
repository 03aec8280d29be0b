"""Annotation selection: per joint type, keep the most confident fraction of the session
(docs/method.md, Selection)."""

from __future__ import annotations

import math

import numpy as np


def covariance_uncertainty(covariance: np.ndarray) -> np.ndarray:
    """(..., 3, 3) covariances -> (...) determinant, the paper's uncertainty (smaller is surer).

    Near-degenerate covariances (a marginal on one voxel) give tiny or slightly negative
    determinants from round-off; they are clamped at zero, i.e. maximally confident.
    """
    return np.maximum(np.linalg.det(np.asarray(covariance, dtype=np.float64)), 0.0)


def select_most_confident(uncertainty: np.ndarray, fraction: float, valid: np.ndarray | None = None) -> np.ndarray:
    """(F, J) uncertainty -> (F, J) bool: per joint, the ceil(fraction * n) least uncertain valid frames.

    Ties are broken by frame order so the result does not depend on sort stability.
    """
    uncertainty = np.asarray(uncertainty, dtype=np.float64)
    if not 0 < fraction <= 1:
        raise ValueError(f"selection fraction must be in (0, 1], got {fraction}")
    valid = np.isfinite(uncertainty) if valid is None else (valid & np.isfinite(uncertainty))
    selected = np.zeros(uncertainty.shape, dtype=bool)
    for joint in range(uncertainty.shape[1]):
        frames = np.flatnonzero(valid[:, joint])
        keep = math.ceil(fraction * len(frames))
        order = np.lexsort((frames, uncertainty[frames, joint]))
        selected[frames[order[:keep]], joint] = True
    return selected


def select(rule: str, fraction: float, covariance: np.ndarray | None = None,
           heatmap_scores: np.ndarray | None = None, valid: np.ndarray | None = None) -> np.ndarray:
    """Pluggable selection rules.

    covariance_det: the paper's rule, smallest det(cov) per joint type.
    heatmap_max:    largest heatmap peak value (the HM+sel ablation), scores (F, J).
    all:            every valid joint (the PS and HM ablations).
    """
    if rule == "covariance_det":
        if covariance is None:
            raise ValueError("selection rule covariance_det needs covariances")
        return select_most_confident(covariance_uncertainty(covariance), fraction, valid)
    if rule == "heatmap_max":
        if heatmap_scores is None:
            raise ValueError("selection rule heatmap_max needs heatmap scores")
        return select_most_confident(-np.asarray(heatmap_scores, dtype=np.float64), fraction, valid)
    if rule == "all":
        shape = (covariance if covariance is not None else heatmap_scores).shape[:2]
        return np.ones(shape, dtype=bool) if valid is None else valid.copy()
    raise ValueError(f"unknown selection rule {rule!r} (covariance_det, heatmap_max, all)")


def select_per_person(rule: str, fraction: float, covariance: np.ndarray, present: np.ndarray,
                      peaks: np.ndarray | None = None) -> np.ndarray:
    """`select` for every person over the frames it is present in, so that every person gets
    annotations, not only the best seen one: covariance (F, P, J, 3, 3), present (F, P), peaks
    (F, P, C, J, 3) the person's 2D joints per view (heatmap_max reads their scores, NaN in a view
    it is not seen in) -> (F, P, J) bool; an empty joint (NaN covariance) is never selected."""
    valid = np.isfinite(covariance).all(axis=(-1, -2))
    # a view a person is not seen in has NaN scores: fmax passes them over
    scores = np.fmax.reduce(np.asarray(peaks, np.float64)[..., 2], axis=2) if rule == "heatmap_max" else None
    selected = np.zeros(valid.shape, bool)
    for person in range(valid.shape[1]):
        rows = present[:, person]
        with np.errstate(invalid="ignore"):  # the determinants of empty joints' NaN covariances
            selected[rows, person] = select(
                rule, fraction, covariance=covariance[rows, person],
                heatmap_scores=None if scores is None else scores[rows, person], valid=valid[rows, person])
    return selected

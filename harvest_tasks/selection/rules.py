"""Annotation selection: per joint type, keep the most confident fraction of the session
(docs/method.md, Selection), as a hard cut (`selected`) and as soft weights (`selection_weight`)
that move continuously with the input."""

from __future__ import annotations

import math

import numpy as np

# det(cov) is clamped here before the log: a marginal on one voxel has a zero determinant.
LOG_DET_FLOOR = 1e-30
# A soft weight at the hard cut's threshold: the joints weighing at least this are `selected`'s.
CUT_WEIGHT = 0.5


def covariance_uncertainty(covariance: np.ndarray) -> np.ndarray:
    """(..., 3, 3) covariances -> (...) determinant, the paper's uncertainty (smaller is surer).

    Near-degenerate covariances (a marginal on one voxel) give tiny or slightly negative
    determinants from round-off; they are clamped at zero, i.e. maximally confident.
    """
    return np.maximum(np.linalg.det(np.asarray(covariance, dtype=np.float64)), 0.0)


def _check_fraction(fraction: float) -> None:
    if not 0 < fraction <= 1:
        raise ValueError(f"selection fraction must be in (0, 1], got {fraction}")


def _valid(score: np.ndarray, valid: np.ndarray | None) -> np.ndarray:
    return np.isfinite(score) if valid is None else (valid & np.isfinite(score))


def select_most_confident(uncertainty: np.ndarray, fraction: float, valid: np.ndarray | None = None) -> np.ndarray:
    """(F, J) uncertainty -> (F, J) bool: per joint, the ceil(fraction * n) least uncertain valid frames.

    Ties are broken by frame order so the result does not depend on sort stability.
    """
    uncertainty = np.asarray(uncertainty, dtype=np.float64)
    _check_fraction(fraction)
    valid = _valid(uncertainty, valid)
    selected = np.zeros(uncertainty.shape, dtype=bool)
    for joint in range(uncertainty.shape[1]):
        frames = np.flatnonzero(valid[:, joint])
        keep = math.ceil(fraction * len(frames))
        order = np.lexsort((frames, uncertainty[frames, joint]))
        selected[frames[order[:keep]], joint] = True
    return selected


def soft_rank_weights(score: np.ndarray, fraction: float, band: float, valid: np.ndarray | None = None) -> np.ndarray:
    """(F, J) score (smaller is surer) -> (F, J) weights in [0, 1]: per joint over its valid frames,
    tau = the k-th smallest score with k = ceil(fraction * n), and weight
    clip(0.5 + (tau - score) / (2 band), 0, 1); invalid frames weigh 0.

    tau is an order statistic, so it moves by at most the largest move of any score, and each
    weight moves by at most (|score move| + |tau move|) / (2 band): no weight jumps under noise,
    where a hard cut at tau flips the frames nearest it. band > 0."""
    score = np.asarray(score, dtype=np.float64)
    _check_fraction(fraction)
    if not band > 0:
        raise ValueError(f"soft selection band must be > 0, got {band}")
    valid = _valid(score, valid)
    weights = np.zeros(score.shape, dtype=np.float64)
    for joint in range(score.shape[1]):
        frames = np.flatnonzero(valid[:, joint])
        if not len(frames):
            continue
        values = score[frames, joint]
        keep = math.ceil(fraction * len(frames))
        tau = np.partition(values, keep - 1)[keep - 1]
        weights[frames, joint] = np.clip(CUT_WEIGHT + (tau - values) / (2.0 * band), 0.0, 1.0)
    return weights


def selection_weights(uncertainty: np.ndarray, fraction: float, band: float,
                      valid: np.ndarray | None = None) -> np.ndarray:
    """(F, J) uncertainty (det cov) -> (F, J) float weights in [0, 1], soft around the hard cut of
    `select_most_confident`: `soft_rank_weights` of log(uncertainty) (clamped at LOG_DET_FLOOR), so
    `band` is in natural-log units, a relative change of the determinant. band = 0 is the hard rule
    exactly: 1 for the selected frames, 0 for every other."""
    uncertainty = np.asarray(uncertainty, dtype=np.float64)
    with np.errstate(invalid="ignore"):  # NaN uncertainties are invalid and weigh 0 anyway
        ell = np.log(np.maximum(uncertainty, LOG_DET_FLOOR))
    return _soft_or_hard(uncertainty, ell, fraction, band, valid)


def _soft_or_hard(cut_score: np.ndarray, soft_score: np.ndarray, fraction: float, band: float,
                  valid: np.ndarray | None) -> np.ndarray:
    """band 0: `select_most_confident` on `cut_score` as weights 0 and 1 (the raw score, whose ties
    it breaks by frame order: a log or a floor could merge distinct values); otherwise
    `soft_rank_weights` of `soft_score`, the same order."""
    if band == 0:
        return select_most_confident(cut_score, fraction, valid).astype(np.float64)
    return soft_rank_weights(soft_score, fraction, band, _valid(cut_score, valid))


def _check_rule_inputs(rule: str, covariance: np.ndarray | None, heatmap_scores: np.ndarray | None) -> None:
    if rule == "covariance_det" and covariance is None:
        raise ValueError("selection rule covariance_det needs covariances")
    if rule == "heatmap_max" and heatmap_scores is None:
        raise ValueError("selection rule heatmap_max needs heatmap scores")
    if rule not in ("covariance_det", "heatmap_max", "all"):
        raise ValueError(f"unknown selection rule {rule!r} (covariance_det, heatmap_max, all)")


def _every_valid(covariance: np.ndarray | None, heatmap_scores: np.ndarray | None,
                 valid: np.ndarray | None) -> np.ndarray:
    shape = (covariance if covariance is not None else heatmap_scores).shape[:2]
    return np.ones(shape, dtype=bool) if valid is None else np.array(valid, dtype=bool)


def select(rule: str, fraction: float, covariance: np.ndarray | None = None,
           heatmap_scores: np.ndarray | None = None, valid: np.ndarray | None = None) -> np.ndarray:
    """Pluggable selection rules, (F, J) bool.

    covariance_det: the paper's rule, smallest det(cov) per joint type.
    heatmap_max:    largest heatmap peak value (the HM+sel ablation), scores (F, J).
    all:            every valid joint (the PS and HM ablations).
    """
    _check_rule_inputs(rule, covariance, heatmap_scores)
    if rule == "covariance_det":
        return select_most_confident(covariance_uncertainty(covariance), fraction, valid)
    if rule == "heatmap_max":
        return select_most_confident(-np.asarray(heatmap_scores, dtype=np.float64), fraction, valid)
    return _every_valid(covariance, heatmap_scores, valid)


def weigh(rule: str, fraction: float, band: float, covariance: np.ndarray | None = None,
          heatmap_scores: np.ndarray | None = None, valid: np.ndarray | None = None) -> np.ndarray:
    """The soft counterpart of `select`, (F, J) float weights in [0, 1]: covariance_det by
    `selection_weights`, heatmap_max by the soft cut on -score, all 1 on every valid joint.
    band = 0 gives `select`'s joints weight 1 and every other 0."""
    _check_rule_inputs(rule, covariance, heatmap_scores)
    if rule == "covariance_det":
        return selection_weights(covariance_uncertainty(covariance), fraction, band, valid)
    if rule == "heatmap_max":
        negated = -np.asarray(heatmap_scores, dtype=np.float64)  # score units, not log
        return _soft_or_hard(negated, negated, fraction, band, valid)
    return _every_valid(covariance, heatmap_scores, valid).astype(np.float64)


def _per_person(of_person, rule: str, covariance: np.ndarray, present: np.ndarray, peaks: np.ndarray | None,
                dtype) -> np.ndarray:
    """`of_person(covariance, heatmap_scores, valid)` -> (F', J) for every person over the frames it
    is present in (see select_per_person); 0 where the person is absent."""
    valid = np.isfinite(covariance).all(axis=(-1, -2))
    # a view a person is not seen in has NaN scores: fmax passes them over
    scores = np.fmax.reduce(np.asarray(peaks, np.float64)[..., 2], axis=2) if rule == "heatmap_max" else None
    out = np.zeros(valid.shape, dtype)
    for person in range(valid.shape[1]):
        rows = present[:, person]
        with np.errstate(invalid="ignore"):  # the determinants of empty joints' NaN covariances
            out[rows, person] = of_person(covariance[rows, person], None if scores is None else scores[rows, person],
                                          valid[rows, person])
    return out


def select_per_person(rule: str, fraction: float, covariance: np.ndarray, present: np.ndarray,
                      peaks: np.ndarray | None = None) -> np.ndarray:
    """`select` for every person over the frames it is present in, so that every person gets
    annotations, not only the best seen one: covariance (F, P, J, 3, 3), present (F, P), peaks
    (F, P, C, J, 3) the person's 2D joints per view (heatmap_max reads their scores, NaN in a view
    it is not seen in) -> (F, P, J) bool; an empty joint (NaN covariance) is never selected."""
    return _per_person(lambda cov, scores, valid: select(rule, fraction, cov, scores, valid),
                       rule, covariance, present, peaks, bool)


def selection_weights_per_person(rule: str, fraction: float, band: float, covariance: np.ndarray,
                                 present: np.ndarray, peaks: np.ndarray | None = None) -> np.ndarray:
    """`weigh` for every person over the frames it is present in, as `select_per_person`:
    -> (F, P, J) float weights in [0, 1]; an absent person and an empty joint weigh 0."""
    return _per_person(lambda cov, scores, valid: weigh(rule, fraction, band, cov, scores, valid),
                       rule, covariance, present, peaks, np.float64)

"""Soft selection weights (harvest_tasks/selection/rules.py): the hard rule at band 0, the closed
form, and stability under a 2e-4 relative change of the determinants, which flips the hard cut."""

import numpy as np
import pytest

from harvest_tasks.selection.rules import (
    select,
    select_most_confident,
    select_per_person,
    selection_weights,
    selection_weights_per_person,
    weigh,
)

NOISE = 2e-4
BAND = 0.1


def random_determinants(rng, frames=300, joints=17):
    """Determinants of the spread a PS gives (log det over a few units), with a few empty joints."""
    uncertainty = np.exp(rng.normal(-25.0, 1.5, (frames, joints)))
    uncertainty[rng.random((frames, joints)) < 0.03] = np.nan
    return uncertainty


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("fraction", [0.7, 0.33, 1.0])
def test_band_zero_is_the_hard_rule_exactly(seed, fraction):
    rng = np.random.default_rng(seed)
    uncertainty = random_determinants(rng, frames=int(rng.integers(1, 200)), joints=5)
    uncertainty[rng.random(uncertainty.shape) < 0.1] = 0.0  # one-voxel marginals: ties at the floor
    hard = select_most_confident(uncertainty, fraction)
    weights = selection_weights(uncertainty, fraction, 0.0)
    assert weights.dtype == np.float64
    assert np.array_equal(weights, hard.astype(np.float64))
    scores = rng.random(uncertainty.shape)
    assert np.array_equal(weigh("heatmap_max", fraction, 0.0, heatmap_scores=scores),
                          select("heatmap_max", fraction, heatmap_scores=scores).astype(np.float64))


def test_closed_form_on_a_hand_example():
    # log det: 0, 0.05, 0.1, 0.3, -0.2 and an empty frame; fraction 0.6 of the 5 valid frames keeps
    # k = 3, so tau = 0.05, the third smallest; weight = clip(0.5 + (tau - ell) / (2 * 0.1), 0, 1)
    uncertainty = np.exp(np.array([[0.0], [0.05], [0.1], [0.3], [-0.2], [np.nan]]))
    weights = selection_weights(uncertainty, 0.6, 0.1)
    assert weights[:, 0] == pytest.approx([0.75, 0.5, 0.25, 0.0, 1.0, 0.0])
    # the selected joints are exactly those of weight >= 0.5
    assert select_most_confident(uncertainty, 0.6)[:, 0].tolist() == [True, True, False, False, True, False]
    # heatmap_max on -score (score units): scores 0.9, 0.8, 0.7, 0.1 keep k = 2, tau = -0.8
    scores = np.array([[0.9], [0.8], [0.7], [0.1]])
    assert weigh("heatmap_max", 0.5, 0.1, heatmap_scores=scores)[:, 0] == pytest.approx([1.0, 0.5, 0.0, 0.0])
    valid = np.array([[True], [False], [True], [True]])
    assert weigh("all", 0.5, 0.1, heatmap_scores=scores, valid=valid)[:, 0].tolist() == [1.0, 0.0, 1.0, 1.0]


def test_per_person_weights_match_the_selection_and_weigh_nothing_absent():
    rng = np.random.default_rng(3)
    frames, people, joints = 40, 2, 4
    covariance = np.eye(3) * np.exp(rng.normal(-8, 0.5, (frames, people, joints)))[..., None, None]
    covariance[5, 1, 2] = np.nan
    present = rng.random((frames, people)) < 0.8
    weights = selection_weights_per_person("covariance_det", 0.7, 0.1, covariance, present)
    selected = select_per_person("covariance_det", 0.7, covariance, present)
    assert weights.shape == (frames, people, joints)
    assert (weights[~present] == 0).all() and weights[5, 1, 2] == 0
    assert np.array_equal(weights >= 0.5, selected)  # no ties in continuous random determinants
    assert np.array_equal(selection_weights_per_person("covariance_det", 0.7, 0.0, covariance, present),
                          selected.astype(np.float64))


def test_bad_band_and_fraction_are_refused():
    with pytest.raises(ValueError, match="band"):
        weigh("heatmap_max", 0.5, -0.1, heatmap_scores=np.ones((3, 1)))
    with pytest.raises(ValueError, match="fraction"):
        selection_weights(np.ones((3, 1)), 0.0, 0.1)


def test_weights_move_within_the_lipschitz_bound_where_the_hard_cut_flips():
    """A relative 2e-4 change of every determinant moves each weight by at most
    (max |d log det| + |d tau|) / (2 band) <= 2 max |d log det| / (2 band), and so the weighted
    products move continuously; the hard boolean on the same draws flips joints."""
    fraction = 0.7
    flips = 0
    for seed in range(20):
        rng = np.random.default_rng(100 + seed)
        uncertainty = random_determinants(rng)
        noisy = uncertainty * (1 + NOISE * rng.uniform(-1, 1, uncertainty.shape))
        largest_log_move = np.nanmax(np.abs(np.log(noisy) - np.log(uncertainty)))
        bound = 2 * largest_log_move / (2 * BAND)
        assert bound <= 2 * 1.0001 * NOISE / (2 * BAND)

        before, after = selection_weights(uncertainty, fraction, BAND), selection_weights(noisy, fraction, BAND)
        assert ((before >= 0) & (before <= 1)).all()
        assert np.abs(after - before).max() <= bound + 1e-12

        # the products: each joint type's weight sum, and the weighted mean of a quantity (a joint's
        # height, say); m' - m = sum((w' - w)(q - m')) / sum(w) exactly, hence the bound
        quantity = rng.normal(1.0, 0.3, uncertainty.shape)
        move = np.abs(after - before)
        assert (np.abs(after.sum(0) - before.sum(0)) <= move.sum(0) + 1e-9).all()
        assert (move.sum(0) <= len(uncertainty) * bound).all()
        mean_before = (before * quantity).sum(0) / before.sum(0)
        mean_after = (after * quantity).sum(0) / after.sum(0)
        limit = (move * np.abs(quantity - mean_after)).sum(0) / before.sum(0)
        assert (np.abs(mean_after - mean_before) <= limit + 1e-12).all()

        flips += int((select_most_confident(uncertainty, fraction) != select_most_confident(noisy, fraction)).sum())
    # the same noise flips the hard cut of these draws (seeds 107 and 118, one swap each): what the
    # weights are for
    assert flips > 0

"""Shelf scoring: the coco17 -> Shelf mapping by hand, PCP and MPJPE on hand-made frames under both
protocols, and the real ground truth scored against itself when it is present."""

from __future__ import annotations

import numpy as np
import pytest

from bench.shelf_data import SHELF_JOINT_NAMES, read_shelf_groundtruth
from bench.shelf_scoring import (
    SHELF_PART_NAMES,
    coco17_to_shelf,
    correct_parts,
    match_actors,
    score_shelf,
    score_shelf_protocols,
)
from storage_schemas.skeleton import load_skeleton

# A person standing at the origin, Shelf joint order, metres.
STANDING = np.array([
    [-0.1, 0, 0], [-0.1, 0, 0.45], [-0.1, 0, 0.9], [0.1, 0, 0.9], [0.1, 0, 0.45], [0.1, 0, 0],
    [-0.25, 0, 0.85], [-0.25, 0, 1.1], [-0.2, 0, 1.4], [0.2, 0, 1.4], [0.25, 0, 1.1], [0.25, 0, 0.85],
    [0, 0, 1.5], [0, 0, 1.75],
])
RIGHT_WRIST, RIGHT_LOWER_ARM = 6, SHELF_PART_NAMES.index("right_lower_arm")


def person_at(x: float) -> np.ndarray:
    return STANDING + np.array([x, 0.0, 0.0])


def predictions(*poses: np.ndarray) -> np.ndarray:
    return np.array(poses, dtype=np.float64).reshape(-1, 14, 3)


def test_coco17_to_shelf_by_hand():
    coco = np.zeros((17, 3))
    coco[5], coco[6] = [0.3, 0.0, 1.4], [-0.1, 0.0, 1.4]  # shoulders: mid-point (0.1, 0, 1.4)
    coco[3], coco[4] = [0.12, 0.0, 1.6], [-0.04, 0.0, 1.6]  # ears: mid-point (0.04, 0, 1.6)
    coco[0] = [0.2, 0.1, 1.6]  # nose
    limbs = np.random.default_rng(0).normal(size=(17, 3))
    coco[7:] = limbs[7:]
    shelf = coco17_to_shelf(coco)
    assert shelf.shape == (14, 3)
    coco_names = list(load_skeleton("coco17").joint_names)
    for joint, name in enumerate(SHELF_JOINT_NAMES[:12]):
        np.testing.assert_array_equal(shelf[joint], coco[coco_names.index(name)])
    # 3/4 (s + n)/2 + 1/4 (s + e)/2 and 3/4 (s + (n - s)(.75, .75, 1.5)) + 1/4 (e + (e - (s + e)/2)).
    np.testing.assert_allclose(shelf[12], [0.13, 0.0375, 1.5])
    np.testing.assert_allclose(shelf[13], [0.13375, 0.05625, 1.7])
    batch = np.stack([coco, coco + 1.0])[:, None].repeat(3, axis=1)
    np.testing.assert_allclose(coco17_to_shelf(batch)[1, 2], shelf + 1.0)


def test_a_perfect_prediction_scores_100_under_both_protocols():
    truth = [{0: person_at(0.0), 1: person_at(2.0)}]
    for score in score_shelf_protocols([predictions(person_at(0.0), person_at(2.0))], truth, actors=(0, 1)).values():
        assert score.actor_pcp == {0: 100.0, 1: 100.0} and score.average_pcp == 100.0
        assert score.mpjpe_mm == 0.0 and score.actor_frames == {0: 1, 1: 1}


@pytest.mark.parametrize("displacement, correct", [(0.99, True), (1.01, False)])
def test_a_limb_end_moved_about_its_length_is_half_a_length_of_mean_error(displacement, correct):
    # Only the wrist moves: the mean of the two end errors is displacement / 2 limb lengths.
    length = np.linalg.norm(STANDING[6] - STANDING[7])
    moved = STANDING.copy()
    moved[RIGHT_WRIST] += [0.0, displacement * length, 0.0]
    parts = correct_parts(moved, STANDING)
    expected = np.ones(10, bool)
    expected[RIGHT_LOWER_ARM] = correct
    np.testing.assert_array_equal(parts, expected)
    score = score_shelf([predictions(moved)], [{0: STANDING}], actors=(0,))
    assert score.actor_pcp[0] == pytest.approx(100.0 if correct else 90.0)
    assert score.part_pcp["right_lower_arm"] == (100.0 if correct else 0.0)


def test_a_missed_actor_close_to_another_counts_only_one_to_one():
    # Two actors 2 cm apart, one prediction (actor 0's): VoxelPose's nearest rule hands it to both.
    truth = [{0: person_at(0.0), 1: person_at(0.02)}]
    scores = score_shelf_protocols([predictions(person_at(0.0))], truth, actors=(0, 1))
    assert scores["nearest"].actor_pcp == {0: 100.0, 1: 100.0}
    assert scores["one_to_one"].actor_pcp == {0: 100.0, 1: 0.0}
    assert scores["one_to_one"].average_pcp == 50.0
    assert scores["one_to_one"].mpjpe_mm == 0.0  # over matched actors only


def test_a_bystanders_prediction_is_not_given_to_an_actor_one_to_one():
    # Person 3 is not scored but is matched: its prediction is not actor 0's to take.
    truth = [{0: person_at(0.0), 3: person_at(0.05)}]
    scores = score_shelf_protocols([predictions(person_at(0.05))], truth, actors=(0,))
    assert scores["nearest"].actor_pcp[0] == 100.0
    assert scores["one_to_one"].actor_pcp[0] == 0.0


def test_two_predictions_in_swapped_order_match_their_actors():
    truth = [{0: person_at(0.0), 1: person_at(1.0)}]
    swapped = predictions(person_at(1.0) + 0.01, person_at(0.0))
    np.testing.assert_array_equal(match_actors(swapped, np.stack([truth[0][0], truth[0][1]]), "one_to_one"), [1, 0])
    for score in score_shelf_protocols([swapped], truth, actors=(0, 1)).values():
        assert score.actor_pcp == {0: 100.0, 1: 100.0}
        assert score.mpjpe_mm == pytest.approx(1000 * np.sqrt(3 * 0.01 ** 2) / 2)


def test_a_frame_without_predictions_is_skipped_or_wrong():
    truth = [{0: STANDING}, {0: STANDING}]
    scores = score_shelf_protocols([predictions(STANDING), np.empty((0, 14, 3))], truth, actors=(0,))
    assert scores["nearest"].actor_frames == {0: 1} and scores["nearest"].actor_pcp[0] == 100.0
    assert scores["one_to_one"].actor_frames == {0: 2} and scores["one_to_one"].actor_pcp[0] == 50.0


def test_absent_actors_and_missing_joints():
    # Actor 1 is in no frame: it has no PCP and the average is over the actors present.
    prediction = STANDING.copy()
    prediction[RIGHT_WRIST] = np.nan
    score = score_shelf([predictions(prediction)], [{0: STANDING}], actors=(0, 1))
    assert score.actor_frames == {0: 1, 1: 0} and list(score.actor_pcp) == [0]
    assert score.actor_pcp[0] == pytest.approx(90.0) and score.average_pcp == pytest.approx(90.0)
    assert score.mpjpe_mm == 0.0


def test_the_real_groundtruth_scores_100_against_itself(shelf_dir):
    groundtruth = read_shelf_groundtruth(shelf_dir / "gt.txt")
    actors_only = [predictions(*[joints[:14] for person, joints in people.items() if person in (0, 1, 2)])
                   for people in groundtruth]
    for score in score_shelf_protocols(actors_only, groundtruth).values():
        assert score.actor_pcp == {0: 100.0, 1: 100.0, 2: 100.0} and score.mpjpe_mm == 0.0
        assert score.actor_frames == {0: 279, 1: 37, 2: 161}

"""Identity figures from motmetrics against closed forms: a clean run, a swap, a ghost, a miss."""

import numpy as np
import pytest

from harvest_tasks.products.evaluation.identity_metrics import identity_score

A = np.zeros((2, 3))
B = A + np.array([2.0, 0.0, 0.0])


def test_a_clean_run_scores_perfectly():
    truth_ids = [np.array([0, 1])] * 4
    truth = [np.stack([A, B])] * 4
    score = identity_score(truth_ids, truth, [np.array([7, 3])] * 4, [np.stack([A + 0.01, B])] * 4)
    assert (score.idf1, score.id_switches, score.fragmentations, score.mota) == (1.0, 0, 0, 1.0)
    assert score.identities_per_person == {0: 1, 1: 1} and score.unmatched_identities == ()


def test_a_swap_halfway_is_two_switches_and_half_the_idf1():
    truth_ids = [np.array([0, 1])] * 4
    truth = [np.stack([A, B])] * 4
    ids = [np.array([5, 6])] * 2 + [np.array([6, 5])] * 2
    score = identity_score(truth_ids, truth, ids, truth)
    # IDF1 = 2 IDTP / (2 IDTP + IDFP + IDFN) = 8 / (8 + 4 + 4); MOTA = 1 - switches / 8.
    assert score.idf1 == pytest.approx(0.5) and score.id_switches == 2 and score.mota == pytest.approx(0.75)
    assert score.identities_per_person == {0: 2, 1: 2}


def test_a_ghost_and_a_miss_count_and_left_out_detections_do_not():
    truth_ids = [np.array([0])] * 4
    truth = [A[None]] * 4
    far = A + np.array([0.0, 3.0, 0.0])
    ids = [np.array([1, 9]), np.array([1, -1]), np.array([-1, -1]), np.array([1, -1])]
    score = identity_score(truth_ids, truth, ids, [np.stack([A, far])] * 4)
    # One false positive (9, nowhere near anyone), one miss (frame 2), which fragments person 0.
    assert score.mota == pytest.approx(1 - 2 / 4) and score.fragmentations == 1 and score.id_switches == 0
    assert score.unmatched_identities == (9,)
    with pytest.raises(ValueError, match="one entry per frame"):
        identity_score(truth_ids, truth, ids[:2], truth)

"""`harvest bench multiperson`'s scoring: an empty joint lowers joints_estimated and PCK, not MPJPE;
the identities are scored by motmetrics, a swap counted."""

import numpy as np
import pytest

from bench.bench_multiperson import score_persons


def test_score_persons_counts_empty_joints_apart_from_the_mpjpe():
    truth = np.zeros((4, 1, 2, 3))  # 4 frames, 1 person, 2 joints at the origin
    poses = np.zeros((4, 2, 2, 3))
    poses[:, 1] = 5.0  # a second track far away
    poses[:, 0, 0, 0] = 0.05  # joint 0 5 cm off in every frame
    poses[:2, 0, 1] = np.nan  # joint 1 empty in two frames
    scores = score_persons(truth, poses, poses.copy())
    assert scores["tracks"] == 2
    assert scores["joints_estimated"] == pytest.approx(6 / 8)
    assert scores["mpjpe_mm"] == pytest.approx(1000 * 0.05 * 4 / 6, abs=0.1)  # over the 6 estimated
    assert scores["pck_10cm"] == pytest.approx(6 / 8)  # the empty ones count as missed
    assert scores["frames_with_untriangulated_joint"] == pytest.approx(0.5)
    identity = scores["identity"]
    assert identity["id_switches"] == 0
    assert identity["idf1"] == pytest.approx(2 / 3, abs=1e-4)  # 4 true matches, 4 false positives
    assert identity["identities_per_person"] == {"0": 1}
    assert identity["unmatched_identities"] == [1]  # the far track: no true person within 0.5 m
    assert identity["mota"] == pytest.approx(0.0)  # each of its 4 frames a false positive, 4 matches


def test_identities_that_swap_their_people_midway_are_switches():
    truth = np.zeros((4, 2, 2, 3))
    truth[:, 1] = 2.0  # two people 3.5 m apart
    poses = truth.copy()
    poses[2:] = truth[2:, ::-1]  # the tracks exchange people after frame 1
    identity = score_persons(truth, poses, poses.copy())["identity"]
    assert identity["id_switches"] == 2  # each true person's once
    assert identity["identities_per_person"] == {"0": 2, "1": 2}
    assert identity["idf1"] == pytest.approx(0.5)
    # the tracked frames given apart from the poses: a track absent where its pose is known
    tracked = np.ones((4, 2), bool)
    tracked[2:, 1] = False
    assert score_persons(truth, poses, poses.copy(), tracked)["identity"]["mota"] < 1.0

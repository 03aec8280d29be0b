"""`harvest bench multiperson`'s scoring: an empty joint lowers joints_estimated and PCK, not MPJPE."""

import numpy as np
import pytest

from bench.bench_multiperson import identity_switches, score_persons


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
    assert scores["identity_switches"] == [0]


def test_identity_switches_count_changes_of_the_nearest_track():
    truth = np.zeros((4, 2, 3))
    poses = np.full((4, 2, 2, 3), 1.0)
    poses[[0, 1], 0] = 0.0
    poses[[2, 3], 1] = 0.0
    assert identity_switches(truth, poses) == 1

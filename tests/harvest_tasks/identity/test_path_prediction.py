"""The temporal prior's predictions from an identity's own path: exact for constant velocity,
robust to a wrong triangulation, blind to the frame itself, the same read in windows as whole."""

import numpy as np

from harvest_tasks.identity.path_prediction import predicted_frames, predicted_joints


def walk(num_frames=20, people=2, joints=3, seed=0):
    rng = np.random.default_rng(seed)
    start = rng.normal(size=(people, joints, 3))
    velocity = rng.normal(scale=0.05, size=(people, 1, 3))
    return start[None] + np.arange(num_frames)[:, None, None, None] * velocity[None]


def test_constant_velocity_is_predicted_exactly_where_a_pair_of_frames_knows_it():
    path = walk()
    predicted = predicted_joints(path, 3)
    np.testing.assert_allclose(predicted[1:-1], path[1:-1], atol=1e-12)
    assert np.isnan(predicted[[0, -1]]).all()  # no frame before the first, none after the last


def test_frame_itself_is_never_used():
    path = walk()
    changed = path.copy()
    changed[7] += 10.0
    np.testing.assert_array_equal(predicted_joints(changed, 3)[7], predicted_joints(path, 3)[7])


def test_one_wrong_triangulation_among_three_pairs_moves_nothing():
    path = walk()
    wrong = path.copy()
    wrong[9, 0, 1] += 0.8  # one joint of one person mistaken in one frame
    predicted = predicted_joints(wrong, 3)
    # Frames 8 and 10 each have that frame in one of their three pairs: the median keeps the others.
    np.testing.assert_allclose(predicted[[8, 10], 0, 1], path[[8, 10], 0, 1], atol=1e-12)
    assert np.abs(predicted[:, 1] - path[:, 1])[3:-3].max() < 1e-12  # the other person untouched


def test_unknown_neighbours_and_absent_people():
    path = walk()
    path[5:8, 1] = np.nan  # person 1 absent for three frames
    predicted = predicted_joints(path, 2)
    assert np.isfinite(predicted[6, 1]).all()  # frames 4 and 8 still straddle it
    assert np.isnan(predicted_joints(path, 1)[6, 1]).all()  # only 5 and 7, both unknown
    np.testing.assert_allclose(predicted[6, 1], (path[4, 1] + path[8, 1]) / 2)


def test_a_window_with_its_reach_predicts_as_the_whole_session():
    path = walk(num_frames=30)
    path[::4, 0, 2] += 0.3  # rough, so the medians matter
    whole = predicted_joints(path, 3)
    for start, stop in ((0, 5), (5, 12), (25, 30)):
        frames = np.arange(start, stop)
        first, last = max(start - 3, 0), min(stop + 3, 30)
        np.testing.assert_array_equal(predicted_frames(path[first:last], first, frames, 3), whole[frames])

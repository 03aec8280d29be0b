"""Steady cube centres along a person's path: a thrown-off centre is pulled back, a walk is left
as it is, and the path runs across the frames the person is unseen in."""

import numpy as np

from harvest_tasks.fusion.cube import steady_centres


def test_a_walk_is_left_as_it_is_and_one_thrown_off_centre_is_pulled_back():
    walk = np.stack([np.linspace(0, 2, 40), np.linspace(1, 0, 40), np.full(40, 0.9)], axis=-1)
    np.testing.assert_array_equal(steady_centres(walk, 5, 0.3), walk)
    thrown = walk.copy()
    thrown[17] += [0.0, 0.6, 0.0]  # a double's stray joints
    steadied = steady_centres(thrown, 5, 0.3)
    assert np.linalg.norm(steadied[17] - walk[17]) < 0.06  # the median of its neighbours on the line
    np.testing.assert_array_equal(np.delete(steadied, 17, 0), np.delete(walk, 17, 0))


def test_the_window_runs_across_a_gap_along_the_path():
    """Frames 0-9 and 30-39 of one identity, linked: the first frame after its gap is judged by the
    frames before the gap as by those after it."""
    before = np.tile([0.0, 0.0, 0.9], (10, 1))
    after = np.tile([0.2, 0.0, 0.9], (10, 1))  # it moved 0.2 m while unseen: a walk, no jump
    path = np.concatenate([before, after])
    np.testing.assert_array_equal(steady_centres(path, 5, 0.3), path)
    path[10] = [1.5, 0.0, 0.9]  # its first frame back, thrown off
    assert np.linalg.norm(steady_centres(path, 5, 0.3)[10] - after[0]) < 1e-12

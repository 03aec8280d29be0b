"""OpenPose's greedy part-affinity grouping: hand-made candidates with known people, a whole BODY_25
scene with shuffled candidates, and Shelf's real detections when they are present."""

from __future__ import annotations

import pytest
import numpy as np

from bench.paf_grouping import BODY25_TO_COCO17, group_candidate_indices, group_people
from bench.shelf_data import BODY25_PAF_PAIRS, read_shelf
from harvest_tasks.session.keypoints import KEYPOINT_LAYOUTS
from storage_schemas.skeleton import load_skeleton

CHAIN = [(0, 1), (1, 2), (2, 3)]


def candidates_of(*rows_per_joint):
    return [np.array(rows, dtype=np.float64).reshape(-1, 3) for rows in rows_per_joint]


def as_sets(people):
    return sorted(tuple(int(v) for v in person) for person in people)


def test_two_people_on_a_chain_are_separated_by_their_affinities():
    # Person A at x = 0, person B at x = 10; each joint has A's candidate first, B's second,
    # except joint 2 where the order is swapped.
    candidates = candidates_of(
        [[0, 0, 0.9], [10, 0, 0.9]], [[0, 1, 0.9], [10, 1, 0.9]],
        [[10, 2, 0.9], [0, 2, 0.9]], [[0, 3, 0.9], [10, 3, 0.9]])
    pafs = {
        (0, 1): np.array([[0.9, 0.3], [0.3, 0.8]]),
        (1, 2): np.array([[0.2, 0.7], [0.95, 0.1]]),
        (2, 3): np.array([[0.1, 0.9], [0.85, 0.4]]),
    }
    people = group_candidate_indices(candidates, pafs, CHAIN, min_joints=2)
    assert as_sets(people) == [(0, 0, 1, 0), (1, 1, 0, 1)]
    poses = group_people(candidates, pafs, CHAIN, min_joints=2)
    assert sorted(pose[0, 0] for pose in poses) == [0.0, 10.0]
    for pose in poses:
        assert np.all(pose[:, 0] == pose[0, 0])  # every joint of a person at its own x


def test_greedy_takes_the_best_pair_and_never_reuses_a_candidate():
    # One candidate of joint 0, two of joint 1: the better affinity wins; joint 2's one candidate
    # then goes to that person too, and joint 1's other candidate is left without a person.
    candidates = candidates_of([[0, 0, 0.9]], [[0, 1, 0.9], [5, 1, 0.9]], [[5, 2, 0.9]], [])
    pafs = {(0, 1): np.array([[0.6, 0.8]]), (1, 2): np.array([[0.5], [0.7]])}
    people = group_candidate_indices(candidates, pafs, CHAIN, min_joints=1)
    assert as_sets(people) == [(0, 1, 0, -1)]


def test_fragments_merge_when_a_later_limb_joins_them():
    candidates = candidates_of([[0, 0, 1]], [[0, 1, 1]], [[0, 2, 1]], [[0, 3, 1]])
    pafs = {pair: np.ones((1, 1)) for pair in CHAIN}
    # (0,1) and (2,3) first make two people; (1,2) then joins them into one.
    people = group_candidate_indices(candidates, pafs, [(0, 1), (2, 3), (1, 2)], min_joints=1)
    assert as_sets(people) == [(0, 0, 0, 0)]


def test_fragments_with_a_joint_type_in_common_do_not_merge():
    # Two candidates of joint 1: fragments {0: 0, 1: 0} and {1: 1, 2: 0}; the limb (0, 2) would
    # merge them, but both hold a joint 1.
    candidates = candidates_of([[0, 0, 1]], [[0, 1, 1], [3, 1, 1]], [[3, 2, 1]], [])
    pairs = [(0, 1), (1, 2), (0, 2)]
    pafs = {(0, 1): np.array([[0.9, 0.0]]), (1, 2): np.array([[0.0], [0.9]]), (0, 2): np.array([[0.5]])}
    people = group_candidate_indices(candidates, pafs, pairs, min_joints=1)
    assert as_sets(people) == [(-1, 1, 0, -1), (0, 0, -1, -1)]


def test_zero_scores_and_small_people_are_left_out():
    candidates = candidates_of([[0, 0, 0.0], [1, 0, 0.9]], [[0, 1, 0.9]], [[0, 2, 0.9]], [])
    # The best affinity involves a zero-score candidate; a zero affinity is no connection.
    pafs = {(0, 1): np.array([[1.0], [0.5]]), (1, 2): np.array([[0.0]])}
    people = group_people(candidates, pafs, CHAIN, min_joints=2)
    assert len(people) == 1
    np.testing.assert_array_equal(people[0][:2], [[1, 0, 0.9], [0, 1, 0.9]])
    assert np.isnan(people[0][2:, :2]).all() and (people[0][2:, 2] == 0).all()
    assert group_people(candidates, pafs, CHAIN, min_joints=3) == []


def test_a_shuffled_body25_scene_of_three_people_is_recovered_exactly():
    rng = np.random.default_rng(7)
    num_people, num_joints = 3, len(KEYPOINT_LAYOUTS["body_25"])
    truth = rng.uniform(0, 1000, (num_people, num_joints, 2))
    # Each joint's candidates in its own random order; person p's candidate of joint j is order[j][p].
    orders = [rng.permutation(num_people) for _ in range(num_joints)]
    candidates = []
    for joint, order in enumerate(orders):
        rows = np.empty((num_people, 3))
        rows[order] = np.column_stack([truth[:, joint], rng.uniform(0.3, 1.0, num_people)])
        candidates.append(rows)
    pafs = {}
    for a, b in BODY25_PAF_PAIRS:
        scores = rng.uniform(0.0, 0.4, (num_people, num_people))  # wrong pairs: weak affinity
        scores[orders[a], orders[b]] = rng.uniform(0.6, 1.0, num_people)
        pafs[(a, b)] = scores
    people = group_candidate_indices(candidates, pafs, BODY25_PAF_PAIRS)
    expected = sorted(tuple(int(orders[j][p]) for j in range(num_joints)) for p in range(num_people))
    assert as_sets(people) == expected


def test_body25_to_coco17_maps_joints_by_name():
    body25 = KEYPOINT_LAYOUTS["body_25"]
    assert [body25[i] for i in BODY25_TO_COCO17] == list(load_skeleton("coco17").joint_names)
    np.testing.assert_array_equal(BODY25_TO_COCO17, [0, 16, 15, 18, 17, 5, 2, 6, 3, 7, 4, 12, 9, 13, 10, 14, 11])


def people_in_view(camera, people: dict[int, np.ndarray]) -> list[np.ndarray]:
    """The true people with at least half their joints projecting inside the image: (15, 2) pixels each."""
    width, height = camera.size
    visible = []
    for joints in people.values():
        pixels, depth = camera.project_with_depth(joints)
        inside = ((depth > 0) & (pixels[:, 0] >= 0) & (pixels[:, 0] < width)
                  & (pixels[:, 1] >= 0) & (pixels[:, 1] < height))
        if inside.mean() >= 0.5:
            visible.append(pixels)
    return visible


def test_shelf_view0_frame0_finds_the_people_in_view(shelf_dir):
    data = read_shelf(shelf_dir)
    camera, frame = data.cameras["0"], data.candidates["0"][0]
    visible = people_in_view(camera, data.groundtruth[0])
    people = group_people(frame.joints, frame.pafs, BODY25_PAF_PAIRS)
    assert len(visible) == 2 and len(people) == 2
    # Each true person's shoulders, knees and ankles lie near one found person's.
    shelf_joints, body25_joints = [8, 9, 1, 4, 0, 5], [2, 5, 10, 13, 11, 14]
    for pixels in visible:
        errors = [np.nanmedian(np.linalg.norm(person[body25_joints, :2] - pixels[shelf_joints], axis=1))
                  for person in people]
        assert min(errors) < 30.0


@pytest.mark.slow
def test_shelf_finds_at_least_the_people_in_view_almost_always(shelf_dir):
    data = read_shelf(shelf_dir)
    too_few = total = 0
    for camera in data.cameras:
        for f in range(0, 301, 3):
            frame = data.candidates[camera.name][f]
            found = len(group_people(frame.joints, frame.pafs, BODY25_PAF_PAIRS))
            # More is expected: Shelf has people the ground truth does not annotate.
            too_few += found < len(people_in_view(camera, data.groundtruth[f]))
            total += 1
    assert too_few <= 0.02 * total

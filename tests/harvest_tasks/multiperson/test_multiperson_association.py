"""Cross-view association on synthetic scenes with known 3D people seen by a ring of cameras."""

import numpy as np
import pytest

from storage_schemas.errors import HarvestError
from harvest_tasks.geometry.camera import random_rig
from harvest_tasks.multiperson import association
from harvest_tasks.multiperson.association import associate_frame
from harvest_tasks.multiperson.observations import view_observations
from harvest_tasks.multiperson.pair_proposals import own_fits, pair_proposals, screened_pairs
from harvest_tasks.multiperson.person_skeletons import plausible_joints
from harvest_tasks.synthetic.multiperson import ViewNoise, multiperson_walks, view_people
from harvest_tasks.synthetic.scenes import body_frame_pose
from storage_schemas.configs import AssociationConfig
from storage_schemas.skeleton import load_skeleton

SKELETON = load_skeleton("coco17")
NUM_JOINTS = SKELETON.num_joints


@pytest.fixture(scope="module")
def ring():
    return random_rig(5, radius=4.5, height=1.6, size=(1280, 960), focal=1000.0, seed=3, target=(0.0, 0.0, 0.9))


def standing(position, yaw, phase=0.3) -> np.ndarray:
    """(J, 3) the walking body at `phase`, turned by `yaw` about z, pelvis above `position`."""
    rotation = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    return body_frame_pose(phase, SKELETON) @ rotation.T + np.asarray(position, dtype=float)


def views_of(rig, people, rng, noise_px=0.8, seen_by=None, order=None) -> list[np.ndarray]:
    """Each view's 2D people (P_v, J, 3) in a shuffled order; seen_by[p] lists the views that see p;
    joints outside the image are missing."""
    pixels = rig.project(np.stack(people))  # (C, P, J, 2)
    views = []
    for c, camera in enumerate(rig):
        detections = []
        for p in range(len(people)):
            if seen_by is not None and c not in seen_by[p]:
                continue
            xy = pixels[c, p] + rng.normal(0, noise_px, (NUM_JOINTS, 2))
            inside = (xy >= 0).all(-1) & (xy[:, 0] < camera.size[0]) & (xy[:, 1] < camera.size[1])
            confidence = np.where(inside, rng.uniform(0.5, 1.0, NUM_JOINTS), 0.0)
            detections.append(np.concatenate([xy, confidence[:, None]], -1))
        shuffled = rng.permutation(len(detections)) if order is None else order
        views.append(np.stack([detections[i] for i in shuffled]) if detections else np.zeros((0, NUM_JOINTS, 3)))
    return views


def match(found, people) -> np.ndarray:
    """(F, P) mean joint error of each found person to each true one."""
    return np.array([[np.nanmean(np.linalg.norm(f.joints - p, axis=-1)) for p in people] for f in found])


def assert_found_exactly(found, people, tolerance=0.02):
    errors = match(found, people)
    assert errors.shape == (len(people), len(people)), f"found {len(found)} people, expected {len(people)}"
    assert sorted(errors.argmin(1)) == list(range(len(people)))
    assert errors.min(1).max() < tolerance, errors


def test_three_people_all_found_with_small_error(ring):
    rng = np.random.default_rng(0)
    people = [standing((0.0, 0.0, 0.0), 0.2), standing((1.2, -0.4, 0.0), 1.5, 1.0), standing((-1.0, 1.0, 0.0), 3.0)]
    found = associate_frame(views_of(ring, people, rng), ring, SKELETON.edge_indices)
    assert_found_exactly(found, people)
    for person in found:
        assert len(person.members) == 5
        assert (person.view_counts >= 4).all()


def test_people_half_a_metre_apart_are_kept_apart(ring):
    rng = np.random.default_rng(1)
    for yaw in (0.0, 1.2, 2.5):
        people = [standing((0.0, 0.0, 0.0), yaw), standing((0.5 * np.cos(yaw), 0.5 * np.sin(yaw), 0.0), yaw, 2.0)]
        found = associate_frame(views_of(ring, people, rng), ring, SKELETON.edge_indices)
        assert_found_exactly(found, people)


def test_person_seen_by_two_cameras_only_is_found(ring):
    rng = np.random.default_rng(2)
    people = [standing((0.3, 0.2, 0.0), 0.7), standing((-0.8, -0.6, 0.0), 2.0, 1.5)]
    found = associate_frame(views_of(ring, people, rng, seen_by=[{0, 1, 2, 3, 4}, {1, 3}]), ring,
                            SKELETON.edge_indices)
    assert_found_exactly(found, people)
    two_view = found[int(match(found, people)[:, 1].argmin())]
    assert sorted(two_view.members) == [1, 3]
    assert (two_view.view_counts == 2).all()


def test_partial_views_and_false_detections_add_no_person(ring):
    rng = np.random.default_rng(3)
    people = [standing((0.2, 0.0, 0.0), 0.0), standing((-0.9, 0.7, 0.0), 2.2, 0.8)]
    views = views_of(ring, people, rng)
    lower_body = [SKELETON.index(n) for n in SKELETON.joint_names if n.split("_")[-1] in ("hip", "knee", "ankle")]
    views[0][:, lower_body, 2] = 0.0  # the shelf hides the legs in one view
    views[2][0, :5, :2] += 80.0  # a head grouped with the wrong body in another
    # A body-shaped false detection in one view (a poster); in every view a fragment (a few joints of
    # an unseen person) and lone stray joints.
    ghost = views_of(ring, [standing((1.5, 1.5, 0.0), 1.0)], rng)[0]
    views[0] = np.concatenate([views[0], ghost])
    for c, camera in enumerate(ring):
        fragment = views_of(ring, [standing((*rng.uniform(-2, 2, 2), 0.0), rng.uniform(0, 6))], rng)[c][0]
        fragment[5:, 2] = 0.0
        stray = np.concatenate([rng.uniform(0, camera.size[0], (NUM_JOINTS, 1)),
                                rng.uniform(0, camera.size[1], (NUM_JOINTS, 1)), np.full((NUM_JOINTS, 1), 0.3)], -1)
        views[c] = np.concatenate([views[c], fragment[None], stray[None]])
    found = associate_frame(views, ring, SKELETON.edge_indices)
    assert_found_exactly(found, people)


def test_a_joint_only_one_view_sees_lies_on_its_ray_at_its_neighbours_depth(ring):
    rng = np.random.default_rng(5)
    person = standing((0.0, 0.3, 0.0), 0.4)
    views = views_of(ring, [person], rng, noise_px=0.0)
    ear = SKELETON.index("left_ear")
    for c in range(1, len(ring)):
        views[c][0, ear, 2] = 0.0  # a profile: only camera 0 sees the ear
    (found,) = associate_frame(views, ring, SKELETON.edge_indices)
    assert found.view_counts[ear] == 1
    # On camera 0's ray through the ear, as deep as the eye it hangs from: a few centimetres off.
    np.testing.assert_allclose(ring[0].project(found.joints[ear]), views[0][0, ear, :2], atol=1e-3)
    eye = SKELETON.index("left_eye")
    np.testing.assert_allclose(ring[0].depth(found.joints[ear]), ring[0].depth(found.joints[eye]))
    assert np.linalg.norm(found.joints[ear] - person[ear]) < 0.1
    (bare,) = associate_frame(views, ring, SKELETON.edge_indices, AssociationConfig(complete_from_one_view=False))
    assert np.isnan(bare.joints[ear]).all() and bare.view_counts[ear] == 0


def test_nobody_or_one_view_gives_no_person(ring):
    rng = np.random.default_rng(4)
    empty = [np.zeros((0, NUM_JOINTS, 3)) for _ in ring]
    assert associate_frame(empty, ring, SKELETON.edge_indices) == []
    one_view = views_of(ring, [standing((0.0, 0.0, 0.0), 0.0)], rng, seen_by=[{2}])
    assert associate_frame(one_view, ring, SKELETON.edge_indices) == []


def test_a_limb_longer_than_a_body_loses_its_worse_seen_end():
    joints = np.zeros((3, 3))
    joints[1] = [0.0, 0.0, 0.4]
    joints[2] = [0.0, 0.0, 2.0]
    kept = plausible_joints(joints, np.array([5, 5, 2]), [(0, 1), (1, 2)], max_limb_length=0.75)
    assert np.isfinite(kept[:2]).all() and np.isnan(kept[2]).all()
    kept = plausible_joints(joints, np.array([5, 2, 5]), [(0, 1), (1, 2)], max_limb_length=0.75)
    assert np.isfinite(kept[[0, 2]]).all() and np.isnan(kept[1]).all()


def test_wrong_number_of_views_is_a_user_error(ring):
    with pytest.raises(HarvestError, match="rig has 5 cameras"):
        associate_frame([np.zeros((0, NUM_JOINTS, 3))] * 3, ring, SKELETON.edge_indices)


def every_pair(observations, *_) -> np.ndarray:
    """The brute-force reference of `screened_pairs`: every pair of 2D people of two views."""
    return pair_proposals(observations)[0]


def ordinary_frames(seed: int, noise: ViewNoise, num_frames: int = 12):
    """(views, rig) of the synthetic scenes' frames: six people walking, passing close, one entering late."""
    truth = multiperson_walks(num_frames, 6, 30.0, SKELETON, seed)
    rig = random_rig(5, radius=5.0, height=1.6, size=(640, 480), focal=400.0, seed=seed, target=(0.0, 0.0, 0.9))
    people, _ = view_people(truth, SKELETON, rig, SKELETON.joint_names, noise, np.random.default_rng([seed, 1]))
    return [(views, rig) for views in people]


FAULTY = ViewNoise(drop=0.15, occlusion=0.15, low_score=0.15, false_person=0.5)


@pytest.mark.slow
@pytest.mark.parametrize("seed, noise", [(0, ViewNoise(drop=0.15, occlusion=0.15)), (1, FAULTY)])
def test_screened_pairs_keep_every_pair_that_fits_its_own_views(seed, noise):
    """The screen drops only pairs that the DLT would not have kept: on ordinary frames every pair
    whose DLT fits both its views within the support distance passes it."""
    config = AssociationConfig()
    kept = 0
    for views, rig in ordinary_frames(seed, noise):
        observations = view_observations(views, rig, config.min_confidence)
        pairs, points = pair_proposals(observations)
        fits = own_fits(pairs, points, observations, config.min_common_joints)
        screened = screened_pairs(observations, config.support_distance, config.min_common_joints)
        fitting = {tuple(p) for p in pairs[fits < config.support_distance]}
        assert fitting <= {tuple(p) for p in screened}
        assert len(screened) < len(pairs)
        kept += len(fitting)
    assert kept > 100


@pytest.mark.slow
@pytest.mark.parametrize("seed, noise", [(2, ViewNoise(drop=0.15, occlusion=0.15)), (3, FAULTY)])
def test_results_are_those_of_triangulating_every_pair(seed, noise, monkeypatch):
    screened = [associate_frame(views, rig, SKELETON.edge_indices) for views, rig in ordinary_frames(seed, noise)]
    monkeypatch.setattr(association, "screened_pairs", every_pair)
    for found, (views, rig) in zip(screened, ordinary_frames(seed, noise)):
        reference = associate_frame(views, rig, SKELETON.edge_indices)
        assert [p.members for p in found] == [p.members for p in reference]
        for person, expected in zip(found, reference):
            np.testing.assert_array_equal(person.joints, expected.joints)
            np.testing.assert_array_equal(person.view_counts, expected.view_counts)


@pytest.fixture(scope="module")
def crowd():
    """A frame of two people seen by 4 cameras, each view also holding 80 2D people that are nobody."""
    from bench.bench_association import crowded_views, standing

    rig = random_rig(4, radius=4.5, height=1.6, size=(1280, 960), focal=1000.0, seed=5, target=(0.0, 0.0, 0.9))
    people = np.stack([standing(SKELETON, np.array([0.3, 0.2]), 0.7, 0.3),
                       standing(SKELETON, np.array([-0.8, -0.6]), 2.0, 1.5)])
    return rig, people, crowded_views(rig, people, 80, np.random.default_rng(0))


def test_a_crowded_frame_gives_the_true_people_only(crowd):
    rig, people, views = crowd
    assert all(len(view) == 82 for view in views)
    found = associate_frame(views, rig, SKELETON.edge_indices)
    assert_found_exactly(found, people)
    for person in found:
        assert len(person.members) == 4


def test_a_crowded_frame_with_an_empty_view_and_people_of_nothing(crowd):
    """A view with nobody in it, and in the others rows of all-NaN joints (a detector's empty slots)."""
    rig, people, views = crowd
    nothing = np.full((3, NUM_JOINTS, 3), np.nan)
    damaged = [np.zeros((0, NUM_JOINTS, 3))] + [np.concatenate([view, nothing]) for view in views[1:]]
    found = associate_frame(damaged, rig, SKELETON.edge_indices)
    assert_found_exactly(found, people)
    assert all(sorted(person.members) == [1, 2, 3] for person in found)
    assert associate_frame([np.full((5, NUM_JOINTS, 3), np.nan) for _ in rig], rig, SKELETON.edge_indices) == []


@pytest.mark.slow
def test_shelf_actors_are_found_from_openpose_candidates(shelf_dir):
    """The first 40 frames of Shelf: PAF-grouped OpenPose people of 5 views, associated; every
    scored actor in view is found, near its ground truth (OpenPose's hips alone sit 7 cm off)."""
    from bench.paf_grouping import BODY25_TO_COCO17, group_people
    from bench.shelf_data import BODY25_PAF_PAIRS, read_shelf
    from bench.shelf_scoring import coco17_to_shelf

    shelf = read_shelf(shelf_dir)
    errors = []
    for frame in range(40):
        views = []
        for camera in shelf.cameras:
            candidates = shelf.candidates[camera.name][frame]
            people = group_people(candidates.joints, candidates.pafs, BODY25_PAF_PAIRS)
            views.append(np.stack([p[BODY25_TO_COCO17] for p in people]) if people else np.zeros((0, NUM_JOINTS, 3)))
        found = associate_frame(views, shelf.cameras, SKELETON.edge_indices)
        assert len(found) <= len(shelf.groundtruth[frame]) + 1
        predictions = coco17_to_shelf(np.stack([p.joints for p in found]))
        for actor, truth in shelf.groundtruth[frame].items():
            if actor <= 2:
                errors.append(np.nanmean(np.linalg.norm(predictions - truth[None, :14], axis=-1), axis=-1).min())
    assert len(errors) >= 60  # 80 actor-frames
    assert np.max(errors) < 0.1 and np.median(errors) < 0.07, np.round(errors, 3)

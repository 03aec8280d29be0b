"""Identities over time on synthetic 3D people: crossing, entering, leaving, gaps, `persons = N`."""

import numpy as np

from harvest_tasks.geometry.camera import random_rig
from harvest_tasks.multiperson.association import associate_frame, pose_distances
from harvest_tasks.multiperson.tracking import TrackingConfig, keep_longest, track_people
from harvest_tasks.synthetic.scenes import body_frame_pose
from storage_schemas.skeleton import load_skeleton

SKELETON = load_skeleton("coco17")


def walker(start, velocity, num_frames, phase=0.0) -> np.ndarray:
    """(F, J, 3) a body walking in a straight line from `start` at `velocity` (world units per frame)."""
    velocity = np.asarray(velocity, dtype=float)
    yaw = np.arctan2(velocity[1], velocity[0])
    rotation = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    return np.stack([body_frame_pose(phase + 0.3 * f, SKELETON) @ rotation.T + np.asarray(start) + f * velocity
                     for f in range(num_frames)])


def detections(tracks_3d, present, rng, noise=0.01):
    """Per frame the present people's noisy poses in a shuffled order, and the true index of each."""
    frames, truth = [], []
    for f in range(len(present)):
        who = rng.permutation(np.flatnonzero(present[f]))
        frames.append(np.stack([tracks_3d[p][f] + rng.normal(0, noise, tracks_3d[p][f].shape) for p in who])
                      if len(who) else np.zeros((0, SKELETON.num_joints, 3)))
        truth.append(who)
    return frames, truth


def identity_map(tracks, truth):
    """{true person: set of ids it was given}."""
    given: dict[int, set[int]] = {}
    for ids, who in zip(tracks.ids, truth):
        for person, identity in zip(who, ids):
            given.setdefault(int(person), set()).add(int(identity))
    return given


def test_people_crossing_close_keep_their_ids():
    rng = np.random.default_rng(0)
    num_frames = 60
    # Head on, 0.3 m apart sideways, passing at frame 30; and one overtaking another at 0.25 m.
    starts_and_velocities = [((-1.5, 0.0, 0.0), (0.05, 0.0, 0.0)), ((1.5, 0.3, 0.0), (-0.05, 0.0, 0.0)),
                             ((-1.0, 2.0, 0.0), (0.04, 0.0, 0.0)), ((-0.5, 2.25, 0.0), (0.02, 0.0, 0.0))]
    people = [walker(start, velocity, num_frames) for start, velocity in starts_and_velocities]
    frames, truth = detections(people, np.ones((num_frames, 4), dtype=bool), rng)
    tracks = track_people(frames)
    given = identity_map(tracks, truth)
    assert all(len(ids) == 1 for ids in given.values()), given
    assert len(set.union(*given.values())) == len(tracks.persons) == 4


def test_entering_and_leaving_make_births_and_ends():
    rng = np.random.default_rng(1)
    num_frames = 50
    people = [walker((0.0, 0.0, 0.0), (0.02, 0.0, 0.0), num_frames),
              walker((0.0, 1.5, 0.0), (0.0, 0.02, 0.0), num_frames)]
    present = np.zeros((num_frames, 2), dtype=bool)
    present[:30, 0] = True  # leaves at 30 ...
    present[45:, 0] = True  # ... and is back after a gap longer than max_gap: a new person
    present[10:40, 1] = True  # enters at 10, leaves at 40
    present[20:25, 1] = False  # a gap shorter than max_gap: the same person
    frames, truth = detections(people, present, rng)
    tracks = track_people(frames, TrackingConfig(max_gap=10))
    summary = [(p.first, p.last, p.frames) for p in tracks.persons]
    assert summary == [(0, 29, 30), (10, 39, 25), (45, 49, 5)]
    assert identity_map(tracks, truth) == {0: {0, 2}, 1: {1}}


def test_a_far_detection_is_not_taken_by_a_track():
    person = walker((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 2)
    frames = [person[:1], person[1:] + np.array([2.0, 0.0, 0.0])]
    tracks = track_people(frames)
    assert [ids.tolist() for ids in tracks.ids] == [[0], [1]]


def test_keep_longest_keeps_the_longest_then_most_complete_tracks():
    rng = np.random.default_rng(2)
    num_frames = 20
    people = [walker((x, 0.0, 0.0), (0.0, 0.0, 0.0), num_frames) for x in (0.0, 1.5, 3.0)]
    people[2][:, :10] = np.nan  # as long as the second but less complete
    present = np.ones((num_frames, 3), dtype=bool)
    present[:5, 0] = False
    frames, truth = detections(people, present, rng)
    tracks = track_people(frames)
    identities = identity_map(tracks, truth)
    assert all(len(ids) == 1 for ids in identities.values())
    (short,), (complete,), (partial,) = identities[0], identities[1], identities[2]
    kept = keep_longest(tracks, 2)
    assert {p.id for p in kept.persons} == {complete, partial}
    for ids, frame_ids in zip(kept.ids, tracks.ids):
        np.testing.assert_array_equal(ids, np.where(frame_ids == short, -1, frame_ids))
    assert [p.id for p in keep_longest(tracks, 1).persons] == [complete]
    assert keep_longest(tracks, 0).persons == ()


def test_pose_distances_use_shared_joints_only():
    first = np.zeros((1, 3, 3))
    second = np.zeros((2, 3, 3))
    second[0, 0] = [3.0, 4.0, 0.0]
    second[1, :2] = np.nan
    second[1, 2] = [1.0, 0.0, 0.0]
    np.testing.assert_allclose(pose_distances(first, second), [[5.0 / 3, 1.0]])
    assert pose_distances(first, np.full((1, 3, 3), np.nan))[0, 0] == np.inf


def test_association_then_tracking_of_two_crossing_people_seen_by_a_ring():
    rng = np.random.default_rng(3)
    rig = random_rig(4, radius=4.5, height=1.6, size=(1280, 960), focal=1000.0, seed=5, target=(0.0, 0.0, 0.9))
    num_frames = 12
    people = [walker((-0.6, 0.0, 0.0), (0.1, 0.0, 0.0), num_frames),
              walker((0.6, 0.4, 0.0), (-0.1, 0.0, 0.0), num_frames)]
    frames = []
    for f in range(num_frames):
        pixels = rig.project(np.stack([p[f] for p in people]))  # (C, P, J, 2)
        views = [np.concatenate([pixels[c] + rng.normal(0, 1.0, pixels[c].shape),
                                 np.full(pixels[c].shape[:-1] + (1,), 0.9)], -1)[rng.permutation(2)]
                 for c in range(len(rig))]
        frames.append(associate_frame(views, rig, SKELETON.edge_indices))
    tracks = track_people([np.stack([p.joints for p in found]) for found in frames])
    assert len(tracks.persons) == 2
    given = set()
    for f, (found, ids) in enumerate(zip(frames, tracks.ids)):
        assert len(found) == 2
        for person, identity in zip(found, ids):
            nearest = int(np.argmin([np.nanmean(np.linalg.norm(person.joints - p[f], axis=-1)) for p in people]))
            given.add((nearest, int(identity)))
    assert len(given) == 2 and {identity for _, identity in given} == {0, 1}

"""The association's 3D people given identities over time: two people crossing, seen by a ring of
cameras. The identity model's own scenes (crossings, gaps, doubles, `persons = N`) are in
tests/harvest_tasks/identity/."""

import numpy as np

from harvest_tasks.geometry.camera import random_rig
from harvest_tasks.identity import identify_people
from harvest_tasks.multiperson.association import associate_frame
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
    tracks = identify_people([np.stack([p.joints for p in found]) for found in frames], SKELETON.edge_indices, 30.0)
    assert len(tracks.persons) == 2
    given = set()
    for f, (found, ids) in enumerate(zip(frames, tracks.ids)):
        assert len(found) == 2
        for person, identity in zip(found, ids):
            nearest = int(np.argmin([np.nanmean(np.linalg.norm(person.joints - p[f], axis=-1)) for p in people]))
            given.add((nearest, int(identity)))
    assert len(given) == 2 and {identity for _, identity in given} == {0, 1}

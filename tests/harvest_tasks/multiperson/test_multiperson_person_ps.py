"""The exact PS of one associated person, from its own 2D joints, on a synthetic ring."""

import numpy as np
import pytest
import torch

from harvest_tasks.fusion.unaries import fusion_cameras
from harvest_tasks.geometry.camera import random_rig
from harvest_tasks.multiperson.association import associate_frame
from harvest_tasks.multiperson.person_ps import keypoint_heatmaps, person_cube, person_limb_lengths
from harvest_tasks.ps.frame import harvest_frame
from harvest_tasks.synthetic.scenes import body_frame_pose
from storage_schemas.configs import CubeConfig, FusionConfig, PSConfig
from storage_schemas.skeleton import load_skeleton

SKELETON = load_skeleton("coco17")
FUSION = FusionConfig(grid_size=32)


@pytest.fixture(scope="module")
def ring():
    return random_rig(5, radius=4.5, height=1.6, size=(1280, 960), focal=1000.0, seed=3, target=(0.0, 0.0, 0.9))


def standing(position, yaw, phase=0.3):
    rotation = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    return body_frame_pose(phase, SKELETON) @ rotation.T + np.asarray(position, dtype=float)


def views_of(rig, people, rng, noise_px=1.0):
    pixels = rig.project(np.stack(people))  # (C, P, J, 2)
    noisy = pixels + rng.normal(0, noise_px, pixels.shape)
    return [np.concatenate([noisy[c], np.full(noisy[c].shape[:-1] + (1,), 0.9)], -1) for c in range(len(rig))]


def own_views(person, people2d):
    """(C, J, 3) the person's own 2D joints in each of its member views, NaN in the others (what a
    round's `peaks` hold for it)."""
    views = np.full((len(people2d), len(person.joints), 3), np.nan)
    for view, index in person.members.items():
        views[view] = people2d[view][index]
    return views


def true_limb_lengths(pose):
    return np.array([np.linalg.norm(pose[j] - pose[p]) if p >= 0 else np.nan for j, p in enumerate(SKELETON.parents)])


def test_limb_lengths_are_each_persons_median_and_fall_back_to_everyone():
    poses = np.zeros((3, 2, 2, 3))
    poses[:, 0, 1, 2] = [0.4, 0.5, 0.9]  # person 0: limb 0.4, 0.5, 0.9 -> median 0.5
    poses[:, 1, 1] = np.nan  # person 1 never shows the limb
    lengths = person_limb_lengths(poses, (-1, 0))
    assert np.isnan(lengths[:, 0]).all()
    np.testing.assert_allclose(lengths[:, 1], [0.5, 0.5])


def test_heatmaps_are_blank_outside_the_persons_views_and_peak_on_its_joints(ring):
    rng = np.random.default_rng(0)
    people = [standing((0.0, 0.0, 0.0), 0.3), standing((0.6, 0.0, 0.0), 2.0, 1.0)]
    views = views_of(ring, people, rng)
    views[4] = views[4][1:]  # camera 4 sees only the second person
    found = associate_frame(views, ring, SKELETON.edge_indices)
    first = next(p for p in found if np.nanmean(np.linalg.norm(p.joints - people[0], axis=-1)) < 0.05)
    assert 4 not in first.members
    heatmaps, rois = keypoint_heatmaps(own_views(first, views))
    assert heatmaps.shape == (5, SKELETON.num_joints, 64, 64) and not heatmaps[4].any()
    for view, index in first.members.items():
        joints2d = views[view][index]
        peaks = heatmaps[view].reshape(SKELETON.num_joints, -1).argmax(1)
        expected = joints2d[:, :2] @ rois[view][:, :2].T + rois[view][:, 2]
        np.testing.assert_allclose(np.stack([peaks % 64, peaks // 64], -1), expected, atol=0.51)


def test_ps_of_a_person_next_to_another_is_close_to_its_truth(ring):
    rng = np.random.default_rng(1)
    people = [standing((0.0, 0.2, 0.0), 0.5), standing((0.55, 0.2, 0.0), 0.5, 2.0)]
    views = views_of(ring, people, rng)
    wrist = SKELETON.index("left_wrist")
    for view in views[1:]:
        view[:, wrist, 2] = 0.0  # one camera alone sees the left wrists
    cameras = fusion_cameras(ring, torch.device("cpu"))
    found = associate_frame(views, ring, SKELETON.edge_indices)
    assert len(found) == 2
    for person in found:
        truth = people[int(np.argmin([np.nanmean(np.linalg.norm(person.joints - p, axis=-1)) for p in people]))]
        heatmaps, rois = keypoint_heatmaps(own_views(person, views))
        dtype = cameras[0].params.matrix.dtype
        marginals = harvest_frame(torch.as_tensor(heatmaps, dtype=dtype), torch.as_tensor(rois, dtype=dtype), cameras,
                                  torch.as_tensor(person_cube(person.joints, CubeConfig().person_side), dtype=dtype), SKELETON.parents,
                                  true_limb_lengths(truth), FUSION, PSConfig())
        errors = np.linalg.norm(marginals.mean - truth, axis=-1)
        assert np.isfinite(marginals.mean).all()
        assert np.median(errors) < 0.03 and errors.max() < 0.08, np.round(errors, 3)

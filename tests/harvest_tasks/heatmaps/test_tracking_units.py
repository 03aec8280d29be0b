"""Tracking without a network: state copies, subject choice (a re-bootstrap's through the identity
model), update rules and the path they keep (fast)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from harvest_tasks.geometry.camera import random_rig
from harvest_tasks.geometry.crops import heatmap_affine, roi_from_points
from harvest_tasks.heatmaps.models.blazepose import COCO17_NAMES
from harvest_tasks.heatmaps.models.blazepose_detector import PoseDetection
from harvest_tasks.heatmaps.heatmap_triangulation import tracker_state_from_heatmaps, triangulate_heatmaps
from harvest_tasks.heatmaps.subject_choice import SubjectPath
from harvest_tasks.heatmaps.tracker_state import TrackerState, TrackingParams
from harvest_tasks.heatmaps.tracking import Tracker
from harvest_tasks.synthetic.scenes import body_frame_pose
from storage_schemas.skeleton import load_skeleton

SIZE = (1920, 1080)
FPS = 30.0


@pytest.fixture(scope="module")
def rig():
    return random_rig(4, radius=4.0, size=SIZE, seed=3)


@pytest.fixture(scope="module")
def pose():
    return body_frame_pose(0.3, load_skeleton("coco17"))  # (17, 3) metres, standing at the origin


def _tracker(rig, detector=None, model=None, **params):
    model = model or SimpleNamespace(joint_names=COCO17_NAMES, device="cpu", heatmap_size=64, heatmap_offset=0.5)
    return Tracker(rig, model, [SIZE] * len(rig), 0.25, TrackingParams(**params), detector, fps=FPS)


def _render(rig, joints3d, sigma=1.5, size=64):
    """Gaussian heatmaps (C, J, 64, 64) of joints3d seen by rig, crops around the projections."""
    pixels = rig.project(joints3d)
    heatmaps, rois = [], []
    grid_v, grid_u = np.mgrid[0:size, 0:size]
    for c in range(len(rig)):
        roi = roi_from_points(pixels[c], 0.25)
        affine = heatmap_affine(roi, size, 0.5)
        uv = pixels[c] @ affine[:, :2].T + affine[:, 2]
        heatmaps.append(np.exp(-((grid_u[None] - uv[:, 0, None, None]) ** 2 + (grid_v[None] - uv[:, 1, None, None]) ** 2)
                               / (2 * sigma ** 2)))
        rois.append(affine)
    return np.asarray(heatmaps, np.float32), np.asarray(rois)


def test_a_state_is_copied_for_its_own_rig_only():
    state = TrackerState(4, frame=41, joints3d=np.r_[np.ones((16, 3)), np.full((1, 3), np.nan)],
                         velocity=[0.01, 0, 0], view_ok=[True, False, True, True], lost=0)
    copy = TrackerState.coerce(state, 4)
    copy.joints3d[0] = 5.0
    copy.view_ok[1] = True
    np.testing.assert_array_equal(state.joints3d[0], [1.0, 1.0, 1.0])
    assert not state.view_ok[1]
    assert copy.frame == 41 and copy.tracking
    with pytest.raises(ValueError, match="the rig has 3"):
        TrackerState.coerce(state, 3)


def test_state_from_synthetic_heatmaps_recovers_the_pose(rig, pose):
    heatmaps, rois = _render(rig, pose)
    state = tracker_state_from_heatmaps(rig, heatmaps, rois, frame=9)
    assert state.tracking
    assert state.frame == 9
    np.testing.assert_allclose(state.joints3d, pose, atol=0.01)
    bad = tracker_state_from_heatmaps(rig, np.zeros_like(heatmaps), rois, frame=9)
    assert not bad.tracking
    assert not bad.has_pose


def _detections(rig, people, scores):
    """Per view PoseDetections (mid-hip kp0, mid-shoulder kp2) of the 3D people (hip, shoulder)."""
    out = []
    for c in range(len(rig)):
        dets = []
        for (hip, shoulder), score in zip(people, scores):
            px = rig[c].project(np.stack([hip, shoulder]))
            kp = np.zeros((4, 2))
            kp[0], kp[2] = (px[0] + 0.5) / SIZE, (px[1] + 0.5) / SIZE
            kp[1], kp[3] = kp[0] + (kp[2] - kp[0]) * 2, kp[2]
            dets.append(PoseDetection(score, np.r_[kp.min(0), kp.max(0)], kp))
        out.append(sorted(dets, key=lambda d: -d.score))
    return out


def _torso(pose, at):
    hip = pose[[11, 12]].mean(0) + at
    shoulder = pose[[5, 6]].mean(0) + at
    return hip, shoulder


def _standing(torso, frames=6):
    """A SubjectPath of `frames` frames standing still at torso (hip, shoulder), 1 frame ago."""
    return SubjectPath(np.repeat(np.stack(torso)[None], frames, axis=0), 1)


def test_subject_is_the_cross_view_consistent_person(rig, pose):
    tracker = _tracker(rig)
    a, b = _torso(pose, [0.0, 0.0, 0.0]), _torso(pose, [1.2, 0.6, 0.0])
    dets = _detections(rig, [a, b], [0.9, 0.8])
    choice = tracker.choose_subject(dets, previous=None)
    assert sorted(choice.detections) == [0, 1, 2, 3]
    assert all(d.score == 0.9 for d in choice.detections.values())  # the stronger person without a prior
    assert choice.continuation is None
    tracked_b = _standing(_torso(pose, [1.25, 0.6, 0.0]))
    choice = tracker.choose_subject(dets, previous=tracked_b)
    assert all(d.score == 0.8 for d in choice.detections.values())  # the tracked person, not the stronger one
    assert not (choice.vetoed or choice.ambiguous)
    # b seen by two views only still beats a when b was being tracked
    partial = [d if c < 2 else [x for x in d if x.score == 0.9] for c, d in enumerate(dets)]
    chosen = tracker.choose_subject(partial, previous=tracked_b).detections
    assert chosen[0].score == chosen[1].score == 0.8  # (a view where a hides b may vote for a too)
    # one view alone cannot place anyone
    assert tracker.choose_subject([dets[0], [], [], []], previous=None).detections == {}


# Re-bootstrap scenes: the subject walked along x at 1.5 m/s (0.05 m a frame at 30 fps) for 6
# frames to x = 0.25 and was lost; `gap` frames later the detectors see the subject (seen by two
# views only in the second scene: occluded in the others) and a stronger bystander (every view).
# The choice before the identity model (nearest the last mid-torso, + 0.25 m per view missing)
# took the bystander in the first and a proposal mixing the two in the second.
REBOOTSTRAPS = {
    # the subject where its path predicts it (x = 0.75), the bystander nearer its last place, off its path
    "off the path": dict(gap=10, subject=0.75, subject_views=4, bystander=(-0.05, 0.0)),
    # the subject 0.2 m on; the bystander 0.65 m from its last place in 4 frames (2/15 s: at most
    # 3 m/s x 2/15 s + 0.2 m = 0.6 m), within the gate of the subject's prediction, and nearer it
    # by that key (0.65 m against 0.2 m + 0.5 m)
    "too fast": dict(gap=4, subject=0.45, subject_views=2, bystander=(0.25, -0.65)),
}


def _rebootstrap(rig, pose, scene, nudge=None):
    """(the walked SubjectPath, the frame's detections: the subject's score 0.7, the bystander's 0.9)."""
    steps = np.arange(6)[:, None] * np.array([0.05, 0.0, 0.0])
    path = np.stack([np.stack(_torso(pose, step)) for step in steps])
    subject = np.stack(_torso(pose, [scene["subject"], 0.0, 0.0]))
    bystander = np.stack(_torso(pose, [*scene["bystander"], 0.0]))
    if nudge is not None:
        subject, bystander = subject + nudge[0], bystander + nudge[1]
    dets = _detections(rig, [subject, bystander], [0.7, 0.9])
    dets = [d if c < scene["subject_views"] else [x for x in d if x.score == 0.9] for c, d in enumerate(dets)]
    return SubjectPath(path, scene["gap"]), dets


@pytest.mark.parametrize("name", REBOOTSTRAPS)
def test_a_rebootstrap_takes_who_continues_the_path_not_the_nearest_bystander(rig, pose, name):
    tracker = _tracker(rig)
    previous, dets = _rebootstrap(rig, pose, REBOOTSTRAPS[name])
    choice = tracker.choose_subject(dets, previous)
    assert sorted(choice.detections) == list(range(REBOOTSTRAPS[name]["subject_views"]))
    assert all(d.score == 0.7 for d in choice.detections.values())
    assert not (choice.vetoed or choice.ambiguous)
    # with no previous subject the stronger bystander is taken, as before
    assert all(d.score == 0.9 for d in tracker.choose_subject(dets, None).detections.values())


@pytest.mark.parametrize("name", REBOOTSTRAPS)
def test_a_nudge_of_the_people_leaves_a_rebootstrap_choice_as_it_was(rig, pose, name):
    tracker = _tracker(rig)
    rng = np.random.default_rng(11)
    for _ in range(3):
        previous, dets = _rebootstrap(rig, pose, REBOOTSTRAPS[name], rng.choice([-2e-4, 2e-4], (2, 2, 3)))
        choice = tracker.choose_subject(dets, previous)
        assert all(d.score == 0.7 for d in choice.detections.values())
        assert not (choice.vetoed or choice.ambiguous)


def test_a_vetoed_or_ambiguous_rebootstrap_takes_the_strongest_and_is_counted(rig, pose):
    """Through Tracker.bootstrap, with a stand-in detector and a model whose heatmaps are blank
    (no pose triangulates: the bootstrap fails after choosing, the state stays as it was)."""
    frames_of_detections = []
    detector = SimpleNamespace(detect=lambda image, min_score, max_detections: frames_of_detections.pop(0))
    model = SimpleNamespace(joint_names=COCO17_NAMES, device="cpu", heatmap_size=64, heatmap_offset=0.5,
                            input_size=256, heatmaps=lambda x: torch.zeros((len(x), 17, 64, 64)))
    tracker = _tracker(rig, detector, model)
    images = [np.zeros((SIZE[1], SIZE[0], 3), np.uint8)] * len(rig)
    walked = np.stack([pose + [0.05 * k, 0.0, 0.0] for k in range(6)])
    state = TrackerState(len(rig), frame=5, joints3d=walked[-1], path=walked, lost=1)
    far = _torso(pose, [2.5, 0.0, 0.0]), _torso(pose, [2.5, 1.0, 0.0])  # both 2.25 m on in 2 frames
    near = _torso(pose, [0.35, 0.1, 0.0]), _torso(pose, [0.35, -0.1, 0.0])  # both 0.1 m off the prediction
    for people, counter in ((far, "rebootstrap_vetoed"), (near, "rebootstrap_ambiguous")):
        frames_of_detections.extend(_detections(rig, people, [0.9, 0.8]))
        choice = tracker.choose_subject(_detections(rig, people, [0.9, 0.8]), tracker.subject_path(state, 7))
        assert all(d.score == 0.9 for d in choice.detections.values())  # the strongest, as without a path
        after, fallback = tracker.bootstrap(state, 7, images)
        assert fallback is not None and after.frame == 5
        assert tracker.stats[counter] == 1
    assert tracker.stats["bootstraps"] == 2
    # a fresh tracker meets no previous subject: nothing counted
    fresh = _tracker(rig, SimpleNamespace(detect=lambda image, min_score, max_detections: []), model)
    fresh.bootstrap(TrackerState(len(rig)), 0, images)
    assert fresh.stats["rebootstrap_vetoed"] == fresh.stats["rebootstrap_ambiguous"] == 0


def test_update_accepts_motion_and_rejects_a_jump(rig, pose):
    tracker = _tracker(rig)
    heatmaps, rois = _render(rig, pose)
    state = tracker_state_from_heatmaps(rig, heatmaps, rois, frame=10)
    moved = pose + [0.02, 0.0, 0.0]
    state, replan = tracker.update(state, 11, *_render(rig, moved))
    assert not replan
    assert state.tracking
    assert state.frame == 11
    np.testing.assert_allclose(state.joints3d, moved, atol=0.01)
    assert state.velocity[0] == pytest.approx(0.01, abs=0.005)  # half-smoothed from zero
    jumped, _ = tracker.update(state, 12, *_render(rig, pose + [1.5, 0.0, 0.0]))
    assert not jumped.tracking
    assert jumped.lost == 1
    assert tracker.stats["rejected_jumps"] == 1
    np.testing.assert_allclose(jumped.joints3d, state.joints3d)  # the old pose stays the prior


def test_the_state_keeps_the_path_of_consecutive_tracked_frames(rig, pose):
    tracker = _tracker(rig)
    state = tracker_state_from_heatmaps(rig, *_render(rig, pose), frame=10)
    assert state.recent_poses.shape == (1, 17, 3)  # a rebuilt state knows its last pose alone
    for frame in range(11, 19):
        state, _ = tracker.update(state, frame, *_render(rig, pose + [0.01 * (frame - 10), 0.0, 0.0]))
    assert len(state.path) == tracker.identity.velocity_frames + 1  # what the prediction reads
    np.testing.assert_allclose(state.path[-1], state.joints3d)
    np.testing.assert_allclose(np.diff(state.path[:, 0, 0]), 0.01, atol=0.005)
    assert TrackerState.coerce(state, 4).path is not state.path
    state, _ = tracker.update(state, 21, *_render(rig, pose + [0.11, 0.0, 0.0]))  # frames 19, 20 not seen
    assert state.path.shape == (1, 17, 3)


def test_triangulation_ignores_weak_peaks(rig, pose):
    heatmaps, rois = _render(rig, pose)
    heatmaps[:, 3] *= 0.1  # left ear below the peak threshold in every view
    estimate = triangulate_heatmaps(rig, heatmaps, rois, TrackingParams(peak_threshold=0.3))
    assert np.isnan(estimate.points3d[3]).all()
    assert estimate.num_joints == 16

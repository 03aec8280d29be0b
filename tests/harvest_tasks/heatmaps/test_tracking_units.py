"""Tracking without a network: state copies, subject choice, update rules (fast)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from harvest_tasks.geometry.camera import random_rig
from harvest_tasks.geometry.crops import heatmap_affine, roi_from_points
from harvest_tasks.heatmaps.models.blazepose import COCO17_NAMES
from harvest_tasks.heatmaps.models.blazepose_detector import PoseDetection
from harvest_tasks.heatmaps.heatmap_triangulation import tracker_state_from_heatmaps, triangulate_heatmaps
from harvest_tasks.heatmaps.tracker_state import TrackerState, TrackingParams
from harvest_tasks.heatmaps.tracking import Tracker
from harvest_tasks.synthetic.scenes import body_frame_pose
from storage_schemas.skeleton import load_skeleton

SIZE = (1920, 1080)


@pytest.fixture(scope="module")
def rig():
    return random_rig(4, radius=4.0, size=SIZE, seed=3)


@pytest.fixture(scope="module")
def pose():
    return body_frame_pose(0.3, load_skeleton("coco17"))  # (17, 3) metres, standing at the origin


def _tracker(rig, **params):
    model = SimpleNamespace(joint_names=COCO17_NAMES, device="cpu", heatmap_size=64, heatmap_offset=0.5)
    return Tracker(rig, model, [SIZE] * len(rig), 0.25, TrackingParams(**params))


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


def test_subject_is_the_cross_view_consistent_person(rig, pose):
    tracker = _tracker(rig)
    a, b = _torso(pose, [0.0, 0.0, 0.0]), _torso(pose, [1.2, 0.6, 0.0])
    dets = _detections(rig, [a, b], [0.9, 0.8])
    chosen = tracker.choose_subject(dets, prior=None)
    assert sorted(chosen) == [0, 1, 2, 3]
    assert all(chosen[c].score == 0.9 for c in chosen)  # the stronger person without a prior
    prior_b = (b[0] + b[1]) / 2 + [0.1, 0.0, 0.0]
    chosen = tracker.choose_subject(dets, prior=prior_b)
    assert all(chosen[c].score == 0.8 for c in chosen)  # the tracked person, not the stronger one
    # b seen by two views only still beats a when b was being tracked
    partial = [d if c < 2 else [x for x in d if x.score == 0.9] for c, d in enumerate(dets)]
    chosen = tracker.choose_subject(partial, prior=prior_b)
    assert chosen[0].score == chosen[1].score == 0.8  # (a view where a hides b may vote for a too)
    # one view alone cannot place anyone
    assert tracker.choose_subject([dets[0], [], [], []], prior=None) == {}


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


def test_triangulation_ignores_weak_peaks(rig, pose):
    heatmaps, rois = _render(rig, pose)
    heatmaps[:, 3] *= 0.1  # left ear below the peak threshold in every view
    estimate = triangulate_heatmaps(rig, heatmaps, rois, TrackingParams(peak_threshold=0.3))
    assert np.isnan(estimate.points3d[3]).all()
    assert estimate.num_joints == 16

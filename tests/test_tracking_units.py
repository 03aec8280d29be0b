"""Tracking without a network: ROI geometry, state serialisation, subject choice, update rules (fast)."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from harvest_tasks.geometry.camera import random_rig
from harvest_tasks.geometry.crops import Roi, heatmap_affine
from harvest_tasks.heatmaps.models.blazepose import COCO17_NAMES
from harvest_tasks.heatmaps.models.blazepose_detector import PoseDetection
from harvest_tasks.heatmaps.tracking import (
    Tracker,
    TrackerState,
    TrackingParams,
    crop_images,
    roi_from_points,
    tracker_state_from_heatmaps,
    triangulate_heatmaps,
)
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


def test_heatmap_affine_inverts_the_crop_map():
    roi = Roi(812.3, 401.7, 517.0, 0.7)
    to_image = roi.crop_to_image_matrix(64)
    ij = np.array([[0.0, 0.0], [63.0, 0.0], [10.5, 40.25], [31.5, 31.5]])
    image = ij @ to_image[:, :2].T + to_image[:, 2]
    for offset, shift in ((0.5, 0.0), (0.0, 0.5)):
        a = heatmap_affine(roi, 64, offset)
        np.testing.assert_allclose(image @ a[:, :2].T + a[:, 2], ij + shift, atol=1e-9)


def test_crop_pixels_land_where_the_roi_says():
    """A dot in the image is found in the 256 crop where the heatmap affine puts it (x4 stride)."""
    image = np.zeros((1080, 1920, 3), np.uint8)
    x, y = 1000, 500
    image[y - 2:y + 3, x - 2:x + 3] = 255
    roi = Roi(980.0, 530.0, 400.0, 0.4)
    crop = crop_images([image], [roi], 256)[0, ..., 0].astype(float)
    vs, us = np.mgrid[0:256, 0:256]
    found = np.array([(us * crop).sum(), (vs * crop).sum()]) / crop.sum()  # crop pixel indices
    a = heatmap_affine(roi, 64, 0.5)
    uv = a @ [x, y, 1.0]
    np.testing.assert_allclose((found + 0.5) / 4 - 0.5, uv, atol=0.05)


def test_roi_from_points_contains_the_points_upright():
    rng = np.random.default_rng(0)
    body = np.c_[rng.uniform(-40, 40, 30), rng.uniform(-200, 200, 30)]  # tall, thin
    body[:2] = [[0, -200], [0, 200]]
    angle = 0.6
    turn = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    points = body @ turn.T + [700, 500]
    hip, shoulder = turn @ [0, 150] + [700, 500], turn @ [0, -150] + [700, 500]
    roi = roi_from_points(points, 0.25, up=(hip, shoulder))
    assert roi.rotation == pytest.approx(angle, abs=1e-9)
    uv = points @ heatmap_affine(roi, 64, 0.5)[:, :2].T + heatmap_affine(roi, 64, 0.5)[:, 2]
    assert uv.min() > 64 * 0.25 / 1.5 - 1
    assert uv.max() < 64 - 64 * 0.25 / 1.5
    assert roi.side == pytest.approx(400 * 1.5, rel=0.05)
    assert roi_from_points(np.full((3, 2), np.nan), 0.25) is None


def test_state_round_trips_through_strict_json():
    state = TrackerState(4, frame=41, joints3d=np.r_[np.ones((16, 3)), np.full((1, 3), np.nan)],
                         velocity=[0.01, 0, 0], view_ok=[True, False, True, True], lost=0)
    text = json.dumps(state.to_dict(), allow_nan=False)
    back = TrackerState.from_dict(json.loads(text))
    np.testing.assert_array_equal(back.joints3d, state.joints3d)
    np.testing.assert_array_equal(back.view_ok, state.view_ok)
    assert back.frame == 41
    assert back.tracking
    with pytest.raises(ValueError, match="the rig has 3"):
        TrackerState.coerce(state.to_dict(), 3)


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

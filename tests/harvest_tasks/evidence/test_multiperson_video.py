"""Several people in real video (Pose2Sim's Demo_MultiPerson, frames 0-11, 4 views of 1080p): one
crop per 2D person per view, its heatmaps stored (`crop_heatmaps`), and each tracked person's PS
made from its own crops alone (the conftest's `multiperson_demo_round`). Skips when the demo or the
model cannot be fetched (fails under CI). ~40 s."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import MULTIPERSON_DEMO_FRAMES as FRAMES
from harvest_tasks.evidence.people import member_crops
from harvest_tasks.products.rounds import read_finished_persons


@pytest.fixture(scope="module")
def harvested(multiperson_demo_round):
    return multiperson_demo_round


@pytest.mark.slow
@pytest.mark.model
def test_every_view_person_has_its_own_crop_heatmaps(harvested):
    group = harvested.round
    keypoints2d = np.asarray(group["keypoints2d"][:])  # (F, C, K, J, 3)
    crop_heatmaps = np.asarray(group["crop_heatmaps"][:], np.float32)  # (F, C, K, J, H, W)
    crop_rois = np.asarray(group["crop_rois"][:])
    assert "heatmaps" not in group and "rois" not in group
    filled = ~np.isnan(keypoints2d).all(axis=(-1, -2))  # (F, C, K)
    assert filled.sum() >= 2 * FRAMES * 4 * 0.6  # both people on the mats in most views
    np.testing.assert_array_equal(np.isfinite(crop_rois).all(axis=(-1, -2)), filled)
    assert (crop_heatmaps[filled].max(axis=(-1, -2)) > 0).all(-1).mean() > 0.9
    assert not crop_heatmaps[~filled].any()
    # Each stored 2D person is its crop's heatmap peak mapped back to the image: its argmax cell is
    # where its ROI sends the person's joint (within the sub-pixel refinement).
    f, c, k = np.argwhere(filled)[0]
    joint = int(np.nanargmax(keypoints2d[f, c, k, :, 2]))
    cell = crop_rois[f, c, k] @ np.array([*keypoints2d[f, c, k, joint, :2], 1.0])
    peak = np.unravel_index(np.argmax(crop_heatmaps[f, c, k, joint]), crop_heatmaps.shape[-2:])[::-1]
    np.testing.assert_allclose(peak, cell, atol=1.5)


@pytest.mark.model
def test_each_person_is_harvested_from_its_own_crops(harvested):
    persons = read_finished_persons(harvested.store_uri, harvested.session.session_id)
    assert len(persons) >= 2
    longest = sorted(persons, key=lambda p: -p.present.sum())[:2]
    assert all(p.present.sum() >= FRAMES - 2 for p in longest)
    group, rig = harvested.round, harvested.session.rig
    members = np.asarray(group["members"][:])
    for person in longest:
        rois = person.rois  # (F, C, 2, 3): its own crop, NaN where not in the view
        inside = members[:, person.person_index] >= 0
        np.testing.assert_array_equal(np.isfinite(rois).all(axis=(-1, -2)), inside)
        frame = int(np.flatnonzero(person.present)[0])
        heatmaps = person.heatmaps(frame)
        assert heatmaps.shape[:2] == (4, person.num_joints)
        assert not heatmaps[~inside[frame]].any()
        # The harvested joints reproject onto the person's own 2D joints in its views.
        mean = person.mean[person.present]
        pixels = np.moveaxis(rig.project(np.nan_to_num(mean)), 0, 1)  # (F', C, J, 2)
        own = person.peaks[person.present]
        seen = np.isfinite(own[..., :2]).all(-1) & (own[..., 2] > 0.5) & np.isfinite(mean).all(-1)[:, None]
        error = np.linalg.norm(pixels - own[..., :2], axis=-1)[seen]
        assert np.median(error) < 25.0  # px at 1080p; a heatmap cell is ~10-20 px of these crops
    # Two people never share a crop in a view.
    for f in range(members.shape[0]):
        for c in range(members.shape[2]):
            taken = members[f, :, c][members[f, :, c] >= 0]
            assert len(taken) == len(set(taken.tolist()))


def test_member_crops_blank_the_views_a_person_is_not_in():
    crop_heatmaps = np.arange(2 * 3 * 1 * 2 * 2, dtype=np.float16).reshape(2, 3, 1, 2, 2)
    crop_rois = np.stack([np.full((3, 2, 3), view + 1.0) for view in range(2)])
    heatmaps, rois = member_crops(crop_heatmaps, crop_rois, np.array([2, -1]))
    np.testing.assert_array_equal(heatmaps[0], crop_heatmaps[0, 2])
    assert not heatmaps[1].any()
    np.testing.assert_array_equal(rois[0], np.full((2, 3), 1.0))
    np.testing.assert_array_equal(rois[1], np.eye(2, 3))

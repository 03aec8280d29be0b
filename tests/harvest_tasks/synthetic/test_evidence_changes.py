"""The changes to a synthetic session's 2D evidence: a camera blanked in some frames, and nudges
of every keypoint and every heatmap logit bounded as they say."""

import numpy as np
import zarr
from scipy.special import logit

from harvest_tasks.session.loading import load_session
from harvest_tasks.synthetic.evidence_changes import blank_camera, nudged_keypoints, nudged_logits, rewrite_heatmaps
from harvest_tasks.synthetic.multiperson import make_multiperson_session


def test_a_blanked_camera_delivers_nobody_in_those_frames_only(tmp_path):
    synthetic = make_multiperson_session(tmp_path / "keypoints", num_frames=6, num_people=2, cameras=3)
    blanked = blank_camera(synthetic, camera=1, frames=range(2, 4))
    keypoints = load_session(blanked.path).keypoints  # (F, C, K, J, 3)
    assert np.isnan(keypoints[2:4, 1]).all()
    assert np.isfinite(keypoints[[0, 1, 4, 5], 1]).any(axis=(-1, -2, -3)).all()
    assert np.isfinite(keypoints[2:4][:, [0, 2]]).any()
    assert not blanked.visible[2:4, 1].any()
    np.testing.assert_array_equal(np.delete(blanked.visible, 1, axis=1), np.delete(synthetic.visible, 1, axis=1))


def test_a_blanked_camera_of_heatmaps_is_zero_there(tmp_path):
    synthetic = make_multiperson_session(tmp_path / "heatmaps", num_frames=3, num_people=2, cameras=3,
                                         form="heatmaps", heatmap_size=32)
    before = zarr.open_group(str(synthetic.path / "heatmaps.zarr"), mode="r")["heatmaps"][:]
    blank_camera(synthetic, camera=2, frames=range(1, 2))
    after = zarr.open_group(str(synthetic.path / "heatmaps.zarr"), mode="r")["heatmaps"][:]
    assert before[1, 2].max() > 0 and after[1, 2].max() == 0
    np.testing.assert_array_equal(np.delete(after, 1, axis=0), np.delete(before, 1, axis=0))


def test_nudged_keypoints_move_every_value_by_at_most_the_amount():
    rng = np.random.default_rng(0)
    keypoints = np.stack([rng.uniform(0, 640, 500), rng.uniform(0, 480, 500), rng.uniform(0.1, 1.0, 500)], axis=-1)
    keypoints[:50] = np.nan  # rows past a view's people
    keypoints[50:100] = 0.0  # joints not found, as OpenPose writes them
    nudged = nudged_keypoints(keypoints, 2e-4, np.random.default_rng(1))
    assert nudged.dtype == keypoints.dtype and np.isnan(nudged[:50]).all()
    change = nudged[50:] - keypoints[50:]
    assert (np.abs(change[:, :2]) <= 2e-4).all() and (change[:, :2] != 0).all()
    assert (np.abs(change[:, 2]) <= 2e-4 * keypoints[50:, 2]).all()
    assert (nudged[50:100, 2] == 0).all() and (nudged[100:, 2] != keypoints[100:, 2]).all()
    assert nudged_keypoints(keypoints.astype(np.float32), 2e-4, np.random.default_rng(1)).dtype == np.float32


def test_nudged_logits_move_every_logit_by_at_most_the_amount():
    heatmaps = np.concatenate([[0.0, 1.0], np.random.default_rng(0).uniform(1e-4, 1 - 1e-4, 1000)])
    nudged = nudged_logits(heatmaps, 2e-4, np.random.default_rng(1))
    assert nudged.dtype == np.float32 and nudged[0] == 0 and nudged[1] == 1
    change = logit(nudged[2:].astype(np.float64)) - logit(heatmaps[2:])
    rounding = np.finfo(np.float32).eps / (1 - heatmaps[2:])  # float32's rounding of the score, as a logit
    assert (np.abs(change) <= 2e-4 + rounding).all()
    assert (nudged[2:] != heatmaps[2:].astype(np.float32)).mean() > 0.9


def test_rewritten_heatmaps_are_float32_and_changed_as_asked(tmp_path):
    synthetic = make_multiperson_session(tmp_path / "heatmaps", num_frames=2, num_people=2, cameras=3,
                                         form="heatmaps", heatmap_size=32)
    before = zarr.open_group(str(synthetic.path / "heatmaps.zarr"), mode="r")
    maps, rois, attributes = before["heatmaps"][:], before["rois"][:], dict(before.attrs)
    rewrite_heatmaps(synthetic)
    after = zarr.open_group(str(synthetic.path / "heatmaps.zarr"), mode="r")
    assert after["heatmaps"].dtype == np.float32 and dict(after.attrs) == attributes
    np.testing.assert_array_equal(after["heatmaps"][:], maps.astype(np.float32))
    np.testing.assert_array_equal(after["rois"][:], rois)
    rewrite_heatmaps(synthetic, lambda heatmaps: heatmaps / 2)
    np.testing.assert_array_equal(zarr.open_group(str(synthetic.path / "heatmaps.zarr"), mode="r")["heatmaps"][:],
                                  maps.astype(np.float32) / 2)
    assert load_session(synthetic.path).external_heatmaps["heatmaps"].dtype == np.float32

"""Ground-truth metrics against closed forms."""

import numpy as np
import pytest

from harvest_tasks.products.evaluation import metrics


def random_poses(rng, frames=5, joints=17):
    return rng.normal(0, 0.3, (frames, joints, 3)) + np.array([0.0, 0.0, 1.0])


def random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def test_mpjpe_of_a_known_offset_is_the_offset():
    rng = np.random.default_rng(0)
    gt = random_poses(rng)
    offset = np.array([0.03, -0.04, 0.0])  # |offset| = 0.05
    assert metrics.mpjpe(gt + offset, gt) == pytest.approx(0.05, abs=1e-12)
    assert np.allclose(metrics.mpjpe_per_joint(gt + offset, gt), 0.05)
    # a translation is removed by Procrustes
    assert metrics.pa_mpjpe(gt + offset, gt) == pytest.approx(0.0, abs=1e-9)


def test_mpjpe_ignores_missing_and_masked_joints():
    gt = np.zeros((2, 3, 3))
    pred = gt.copy()
    pred[:, 0, 0] = 1.0  # joint 0 off by 1
    pred[0, 1] = np.nan  # missing
    assert metrics.mpjpe(pred, gt) == pytest.approx(2 / 5)
    mask = np.array([[False, True, True], [False, True, True]])
    assert metrics.mpjpe(pred, gt, mask) == 0.0
    per_joint = metrics.mpjpe_per_joint(pred, gt, mask)
    assert np.isnan(per_joint[0])
    assert per_joint[1] == 0
    assert per_joint[2] == 0


def test_pa_mpjpe_of_a_rotated_scaled_shifted_copy_is_zero():
    rng = np.random.default_rng(1)
    gt = random_poses(rng)
    pred = np.stack([1.7 * g @ random_rotation(rng).T + rng.normal(size=3) for g in gt])
    assert metrics.mpjpe(pred, gt) > 0.1
    assert metrics.pa_mpjpe(pred, gt) == pytest.approx(0.0, abs=1e-9)
    aligned = metrics.procrustes_align(pred, gt)
    assert np.allclose(aligned, gt, atol=1e-9)


def test_similarity_transform_recovers_the_transform():
    rng = np.random.default_rng(2)
    source = rng.normal(size=(10, 3))
    rotation, scale, shift = random_rotation(rng), 0.6, np.array([1.0, 2.0, -3.0])
    s, r, t = metrics.similarity_transform(source, scale * source @ rotation.T + shift)
    assert s == pytest.approx(scale)
    assert np.allclose(r, rotation)
    assert np.allclose(t, shift)


def test_pa_mpjpe_removes_scale_but_not_a_reflection():
    rng = np.random.default_rng(3)
    gt = random_poses(rng, frames=1)
    mirrored = gt * np.array([-1.0, 1.0, 1.0])  # a reflection is not a rotation: the error stays
    assert metrics.pa_mpjpe(mirrored, gt) > 0.05
    # isotropic scaling about the centroid is fully removed
    centre = gt.mean(axis=1, keepdims=True)
    assert metrics.pa_mpjpe(centre + 0.5 * (gt - centre), gt) == pytest.approx(0.0, abs=1e-9)


def test_pa_mpjpe_skips_frames_with_fewer_than_three_joints():
    gt = np.random.default_rng(4).normal(size=(2, 4, 3))
    pred = gt + 0.1
    mask = np.array([[True, True, False, False], [True, True, True, True]])
    assert np.isnan(metrics.procrustes_align(pred, gt, mask)[0]).all()
    assert metrics.pa_mpjpe(pred, gt, mask) == pytest.approx(0.0, abs=1e-9)


def test_rigid_procrustes_keeps_the_scale_error():
    gt = np.random.default_rng(5).normal(size=(1, 6, 3))
    centre = gt.mean(axis=1, keepdims=True)
    pred = centre + 2.0 * (gt - centre)
    rigid = metrics.procrustes_align(pred, gt, scale=False)
    assert np.allclose(rigid, pred, atol=1e-9)  # already optimally rotated and placed


def test_pcp_threshold_is_half_the_true_limb_length_on_both_endpoints():
    # one limb of length 1 along x; alpha = 0.5: both endpoints must be within 0.5
    gt = np.array([[[0.0, 0, 0], [1.0, 0, 0]]]).repeat(4, axis=0)
    pred = gt.copy()
    pred[1, 0, 1] = 0.49  # start off by 0.49: correct
    pred[2, 1, 1] = 0.51  # end off by 0.51: wrong
    pred[3, 0, 1], pred[3, 1, 1] = 0.3, 0.3  # both within: correct
    per_limb = metrics.pcp_per_limb(pred, gt, [(0, 1)])
    assert per_limb[0] == pytest.approx(3 / 4)
    assert metrics.pcp(pred, gt, [(0, 1)], alpha=0.2) == pytest.approx(1 / 4)


def test_pcp_standard_limbs_on_coco_and_perfect_prediction():
    from storage_schemas.skeleton import load_skeleton

    skeleton = load_skeleton("coco17")
    limbs = metrics.default_pcp_limbs(skeleton.joint_names, skeleton.edges)
    assert limbs == list(metrics.STANDARD_LIMBS)
    gt = random_poses(np.random.default_rng(6))
    index = metrics.limb_indices(skeleton.joint_names, limbs)
    assert metrics.pcp(gt, gt, index) == 1.0
    assert metrics.pcp(gt + 10.0, gt, index) == 0.0
    with pytest.raises(ValueError, match="unknown joints"):
        metrics.limb_indices(skeleton.joint_names, [("nose", "tail")])


def test_shapes_must_match():
    with pytest.raises(ValueError, match="poses must both be"):
        metrics.mpjpe(np.zeros((2, 3, 3)), np.zeros((2, 4, 3)))

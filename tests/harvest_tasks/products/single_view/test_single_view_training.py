"""The single-view network's target normalisation (training mean pose and per-coordinate std),
its start at the mean pose, the resampled input, learning beyond the mean-pose baseline, and the
checkpoint formats."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from harvest_tasks.products.single_view import (
    SingleView3D,
    SingleViewConfig,
    SingleViewPredictor,
    SingleViewSet,
    evaluate_single_view,
    load_single_view,
    make_batch,
    mean_pose,
    mean_pose_errors,
    save_single_view,
    target_statistics,
    train_single_view,
)
from harvest_tasks.products.single_view.train import CHECKPOINT_FORMAT
from storage_schemas.skeleton import load_skeleton

SKELETON = load_skeleton("coco17")
J = SKELETON.num_joints
TINY = dict(channels=16, depth=2)


def _random_set(n: int, crop: int = 256, seed: int = 0) -> SingleViewSet:
    rng = np.random.default_rng(seed)
    xyz = np.concatenate([rng.uniform(20, crop - 20, (n, J, 2)), rng.normal(0, 0.2, (n, J, 1))], -1)
    mask = rng.random((n, J)) < 0.7
    mask[:, 3] = False  # one joint never selected
    side = crop * 3 // 2
    return SingleViewSet(rng.integers(0, 255, (n, side, side, 3), dtype=np.uint8), xyz, mask, np.arange(n),
                         np.zeros(n, int), np.zeros(n, int), crop, SKELETON.joint_names)


def test_statistics_are_the_masked_mean_pose_and_std_and_encode_decode_round_trip():
    data = _random_set(30)
    mean = mean_pose(data)
    j = 5
    np.testing.assert_allclose(mean[j], data.xyz[data.mask[:, j], j].mean(0))
    np.testing.assert_allclose(mean[3], [127.5, 127.5, 0.0])  # never selected: crop centre, root depth
    m128, std128 = target_statistics(data, 128)
    np.testing.assert_allclose(m128[j, :2], (mean[j, :2] + 0.5) / 2 - 0.5)  # same crop, half the pixels
    np.testing.assert_allclose(m128[:, 2], mean[:, 2])
    residual = data.xyz - mean
    np.testing.assert_allclose(std128[2], np.sqrt((residual[data.mask][:, 2] ** 2).mean()))
    np.testing.assert_allclose(std128[:2], np.sqrt((residual[data.mask][:, :2] ** 2).mean(0)) / 2)
    model = SingleView3D(J, input_size=128, target_mean=m128, target_std=std128, **TINY)
    np.testing.assert_allclose(model.encode(m128).numpy(), 0.0, atol=1e-5)
    np.testing.assert_allclose(model.encode(m128 + std128).numpy(), 1.0, atol=1e-5)
    xyz = np.concatenate([np.random.default_rng(1).uniform(0, 127, (4, J, 2)), np.full((4, J, 1), -0.3)], -1)
    np.testing.assert_allclose(model.decode(model.encode(xyz)).numpy(), xyz, atol=1e-4)
    with pytest.raises(ValueError, match="target_std must be 3 finite positive"):
        SingleView3D(J, input_size=128, target_mean=m128, target_std=[1.0, 0.0, 1.0], **TINY)
    with pytest.raises(ValueError, match=r"target_mean must be finite \(17, 3\)"):
        SingleView3D(J, input_size=128, target_mean=m128[:5], target_std=std128, **TINY)


def test_a_fresh_network_predicts_the_training_mean_pose_exactly():
    train, test = _random_set(12, seed=0), _random_set(6, seed=1)
    mean, std = target_statistics(train, 128)
    model = SingleView3D(J, input_size=128, target_mean=mean, target_std=std, **TINY).train()
    with torch.no_grad():
        out = model(torch.rand(3, 3, 128, 128))
    assert torch.count_nonzero(out) == 0
    pred = SingleViewPredictor(model, SKELETON.joint_names).predict(torch.rand(2, 3, 128, 128))
    np.testing.assert_allclose(pred, np.broadcast_to(mean, (2, J, 3)), atol=1e-4)
    # evaluated in the data's 256-pixel crops, it is exactly the mean-pose baseline
    fresh, baseline = evaluate_single_view(model.eval(), test), mean_pose_errors(train, test)
    assert fresh["joints"] == baseline["joints"] == int(test.mask.sum())
    for key in ("xy_px_mean", "xy_px_median", "z_abs_mean", "z_abs_median"):
        assert fresh[key] == pytest.approx(baseline[key], abs=2e-3)


def test_resampled_batches_keep_targets_on_the_image_content():
    """A bright dot drawn at each view's joint 0: after augmentation and resampling to the network's
    input it still sits at the target (half the crop's pixel indices at 128 of 256)."""
    rng = np.random.default_rng(0)
    data = _random_set(4)
    data.contexts[:] = 0
    for i in range(len(data)):
        x, y = np.round(data.xyz[i, 0, :2]).astype(int) + 64  # context index = crop index + 64
        data.contexts[i, y - 3:y + 4, x - 3:x + 4] = 255
        data.xyz[i, 0, :2] = [x - 64, y - 64]
        data.mask[i, 0] = True
    config = SingleViewConfig(rotation_deg=20, scale=0.2, flip=False)
    x, xyz, mask = make_batch(data, range(len(data)), rng, config, range(J), output_size=128)
    assert x.shape == (4, 3, 128, 128)
    assert xyz.shape == (4, J, 3)
    for i in range(len(data)):
        if not mask[i, 0]:
            continue
        image = x[i, 0].numpy()
        peak = np.array(np.unravel_index(image.argmax(), image.shape))[::-1]
        assert np.linalg.norm(peak - xyz[i, 0, :2]) < 1.5
    np.testing.assert_allclose(xyz[..., 2], data.xyz[..., 2])  # depth does not change with the image


def _blob_set(n: int, seed: int) -> SingleViewSet:
    """A learnable signal: a bright square whose centre moves the whole pose in x, y and whose side
    sets the depth of every joint (each joint with its own fixed offset and depth weight)."""
    rng = np.random.default_rng(seed)
    crop, side = 64, 96
    offsets = np.random.default_rng(99).uniform(-8, 8, (J, 2))
    weights = np.random.default_rng(98).uniform(-1, 1, J)
    contexts = np.zeros((n, side, side, 3), np.uint8)
    xyz = np.zeros((n, J, 3))
    for i in range(n):
        cx, cy = rng.uniform(16, 48, 2)
        half = int(rng.integers(3, 9))
        ix, iy = int(round(cx)) + 16, int(round(cy)) + 16
        contexts[i, iy - half:iy + half + 1, ix - half:ix + half + 1] = 255
        xyz[i, :, :2] = np.array([ix - 16, iy - 16]) + offsets
        xyz[i, :, 2] = weights * (half - 6) / 10.0
    mask = np.ones((n, J), bool)
    return SingleViewSet(contexts, xyz, mask, np.arange(n), np.zeros(n, int), np.zeros(n, int), crop, SKELETON.joint_names)


@pytest.mark.slow
def test_training_on_a_learnable_signal_beats_the_mean_pose_on_held_out_views():
    train, test = _blob_set(64, seed=0), _blob_set(32, seed=1)
    config = SingleViewConfig(epochs=12, batch_size=8, input_size=64, learning_rate=1e-3, rotation_deg=0, scale=0,
                              flip=False, **TINY)
    model, figures = train_single_view(train, config, device="cpu")
    assert figures["steps"] == 12 * 8
    assert figures["epoch_losses"][-1] < figures["epoch_losses"][0]
    trained, baseline = evaluate_single_view(model, test), mean_pose_errors(train, test)
    assert trained["xy_px_mean"] < 0.6 * baseline["xy_px_mean"]
    assert trained["z_abs_mean"] < 0.8 * baseline["z_abs_mean"]


def test_checkpoint_keeps_the_normalisation_and_old_or_foreign_checkpoints_are_refused(tmp_path):
    data = _random_set(10)
    mean, std = target_statistics(data, 128)
    torch.manual_seed(0)
    model = SingleView3D(J, input_size=128, target_mean=mean, target_std=std, **TINY).eval()
    torch.nn.init.normal_(model.fc.weight, std=0.05)  # predictions that depend on the image
    x = torch.rand(2, 3, 128, 128)
    with torch.no_grad():
        expected = model.decode(model(x)).numpy()
    path = save_single_view(model, tmp_path / "sv.pt", SKELETON.joint_names)
    loaded = load_single_view(path, device="cpu")
    np.testing.assert_allclose(loaded.model.target_mean.numpy(), mean, atol=1e-4)
    np.testing.assert_allclose(loaded.model.target_std.numpy(), std, rtol=1e-6)
    np.testing.assert_allclose(loaded.predict(x), expected, atol=1e-4)
    assert loaded.input_size == 128

    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    old = {"num_joints": J, "channels": 16, "depth": 2, "input_size": 256, "depth_scale": 1.0}
    torch.save({"format": "harvest-single-view-3d/1", "hyperparameters": old, "joint_names": list(SKELETON.joint_names),
                "meta": {}, "state_dict": state}, tmp_path / "old.pt")
    with pytest.raises(ValueError, match=r"older format \(harvest-single-view-3d/1.*retrain it with `harvest train3d`"):
        load_single_view(tmp_path / "old.pt")
    torch.save({"format": CHECKPOINT_FORMAT, "hyperparameters": {**old, "target_std": [1.0, 1.0]},
                "joint_names": [], "meta": {}, "state_dict": state}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="bad single-view hyperparameters"):
        load_single_view(tmp_path / "bad.pt")
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="is not a single-view model checkpoint") as err:
        load_single_view(tmp_path / "garbage.pt")
    assert "\n" not in str(err.value)


def test_single_view_holds_out_the_frames_personalisation_holds_out():
    from harvest_tasks.products.personalize import PersonalizeConfig, split_frames
    from harvest_tasks.products.single_view.pipeline import heldout_mask

    for block, every in ((20, 2), (7, 3)):
        _, held = split_frames(100, PersonalizeConfig(block_frames=block, holdout_every=every))
        mask = heldout_mask(np.arange(100), SingleViewConfig(block_frames=block, holdout_every=every))
        np.testing.assert_array_equal(np.flatnonzero(mask), held)

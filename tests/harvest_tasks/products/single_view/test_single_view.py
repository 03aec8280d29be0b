"""The single-view 3D ConvNet: shapes, targets (crop pixels + root-relative camera depth), one
training step, checkpoints and prediction, training from a harvested round end to end."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
import zarr
from tests.conftest import write_noise_video_session

from harvest_tasks.fusion.peaks import apply_affine
from harvest_tasks.geometry.crops import Roi, crop_affine
from harvest_tasks.products.single_view import (
    SingleView3D,
    SingleViewConfig,
    SingleViewPredictor,
    SingleViewSet,
    camera_targets,
    load_single_view,
    make_batch,
    masked_l2_loss,
    root_indices,
    save_single_view,
    single_view_samples,
    train3d,
)
from harvest_tasks.session.loading import load_session
from harvest_tasks.store.layout import open_session, round_group
from harvest_tasks.synthetic.scenes import person_roi, walking_sequence
from storage_schemas.skeleton import load_skeleton

SKELETON = load_skeleton("coco17")
J = SKELETON.num_joints
SMALL = dict(channels=16, depth=2)


def test_forward_shape_and_input_check():
    model = SingleView3D(J, **SMALL).eval()
    with torch.no_grad():
        out = model(torch.rand(2, 3, 256, 256))
    assert out.shape == (2, J, 3)
    with pytest.raises(ValueError, match=r"expected crops \(B, 3, 256, 256\)"):
        model(torch.rand(2, 3, 128, 128))
    xyz = np.tile([[[128.0, 64.0, 0.25]]], (1, J, 1))
    decoded = model.decode(model.encode(xyz))
    np.testing.assert_allclose(decoded.numpy(), xyz, atol=1e-5)


@pytest.mark.slow
def test_masked_l2_loss_and_one_training_step():
    torch.manual_seed(0)
    model = SingleView3D(J, **SMALL).train()
    x = torch.rand(4, 3, 256, 256)
    target = torch.randn(4, J, 3) * 0.2
    mask = torch.rand(4, J) < 0.7
    pred = model(x)
    loss = masked_l2_loss(pred, target, mask)
    manual = ((pred - target).pow(2).sum(-1)[mask]).mean()
    assert float(loss.detach()) == pytest.approx(float(manual.detach()), rel=1e-5)
    changed = target.clone()
    changed[~mask] = 100.0
    assert float(masked_l2_loss(pred, changed, mask).detach()) == pytest.approx(float(loss.detach()), rel=1e-6)
    weight = torch.rand(4, J) * mask  # selection weights: each joint's term times its weight
    weighted = ((pred - target).pow(2).sum(-1) * weight).sum() / weight.sum()
    assert float(masked_l2_loss(pred, changed, weight).detach()) == pytest.approx(float(weighted.detach()), rel=1e-5)
    # PyTorch's RMSprop starts its square average at zero: its first step is ~10x the rate
    optimizer = torch.optim.RMSprop(model.parameters(), lr=1e-5)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    with torch.no_grad():
        after = masked_l2_loss(model(x), target, mask)
    assert float(after) < float(loss.detach())


def test_predict_shapes_and_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    model = SingleView3D(J, **SMALL).eval()
    predictor = SingleViewPredictor(model, SKELETON.joint_names)
    crop = np.random.default_rng(0).integers(0, 255, (256, 256, 3), dtype=np.uint8)
    one = predictor.predict(crop)
    assert one.shape == (J, 3)
    batch = predictor.predict(torch.rand(3, 3, 256, 256))
    assert batch.shape == (3, J, 3)
    path = save_single_view(model, tmp_path / "sv.pt", SKELETON.joint_names, {"note": "test"})
    loaded = load_single_view(path, device="cpu")
    np.testing.assert_allclose(loaded.predict(crop), one, atol=1e-6)
    assert loaded.joint_names == SKELETON.joint_names
    assert loaded.meta["note"] == "test"
    image = np.random.default_rng(1).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    in_image = loaded.predict_image(image, Roi(320.0, 240.0, 300.0, 0.0))
    assert in_image.shape == (J, 3)
    assert np.all(np.abs(in_image[:, 0] - 320) < 400)
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a single-view model checkpoint"):
        load_single_view(tmp_path / "other.pt")
    with pytest.raises(ValueError, match="does not exist"):
        load_single_view(tmp_path / "missing.pt")


def test_targets_are_crop_pixels_and_root_relative_camera_depth(rig):
    from types import SimpleNamespace

    mean = walking_sequence(3, 30.0, SKELETON)
    pixels = np.moveaxis(rig.project(mean), 0, 1)
    rois = np.stack([[person_roi(pixels[f, c], 64) for c in range(4)] for f in range(3)])
    session = SimpleNamespace(camera_names=rig.names, rig=rig)
    xyz, ok = camera_targets(session, mean, rois, 256, 64, 0.5, root_indices(SKELETON.joint_names))
    assert xyz.shape == (3, 4, J, 3)
    assert ok.all()
    lh, rh = SKELETON.index("left_hip"), SKELETON.index("right_hip")
    np.testing.assert_allclose(xyz[..., lh, 2] + xyz[..., rh, 2], 0.0, atol=1e-9)
    cam = rig[2]
    depth = cam.to_camera(mean)[..., 2]
    np.testing.assert_allclose(xyz[:, 2, :, 2], depth - depth[:, [lh, rh]].mean(-1, keepdims=True), atol=1e-9)
    expected_xy = apply_affine(crop_affine(rois, 256, 64, 0.5)[:, 2, None], pixels[:, 2])
    np.testing.assert_allclose(xyz[:, 2, :, :2], expected_xy, atol=1e-6)
    with pytest.raises(ValueError, match="no root joints"):
        root_indices(["a", "b"])


def test_figures_are_scored_on_the_selections_cut_whatever_the_band():
    """Joints of weight in (0, 0.5) are targets (mask) but not scored: the held-out figures of two
    soft bands count the same joints, those of `selected`."""
    from harvest_tasks.products.single_view.train import mean_pose_errors

    rng = np.random.default_rng(1)
    xyz = np.concatenate([rng.uniform(20, 230, (4, J, 2)), rng.normal(0, 0.2, (4, J, 1))], -1)
    weight = np.zeros((4, J), np.float32)
    weight[:, :4] = [1.0, 0.6, 0.5, 0.3]
    data = SingleViewSet(np.zeros((4, 8, 8, 3), np.uint8), xyz, weight, np.arange(4), np.zeros(4), np.zeros(4), 256,
                         SKELETON.joint_names)
    assert data.mask[:, :4].all() and not data.mask[:, 4:].any()
    assert data.scored[:, :3].all() and not data.scored[:, 3:].any()
    errors = mean_pose_errors(data, data)
    assert errors["joints"] == 4 * 3
    scored = xyz[:, :3]
    expected = np.linalg.norm(scored[..., :2] - scored[..., :2].mean(0), axis=-1).mean()
    assert errors["xy_px_mean"] == pytest.approx(expected, abs=1e-3)


def test_flip_batch_mirrors_x_and_swaps_joints_keeping_depth():
    rng = np.random.default_rng(0)
    data = SingleViewSet(rng.integers(0, 255, (1, 384, 384, 3), dtype=np.uint8),
                         np.concatenate([rng.uniform(20, 230, (1, J, 2)), rng.normal(0, 0.2, (1, J, 1))], -1),
                         np.ones((1, J), bool), np.zeros(1), np.zeros(1), np.zeros(1), 256, SKELETON.joint_names)

    class AlwaysFlip:
        def uniform(self, lo, hi):
            return (lo + hi) / 2

        def random(self):
            return 0.0
    _, xyz, _ = make_batch(data, [0], AlwaysFlip(), SingleViewConfig(), SKELETON.flip_permutation)
    perm = np.asarray(SKELETON.flip_permutation)
    np.testing.assert_allclose(xyz[0, :, 0], 255 - data.xyz[0, perm, 0], atol=1e-9)
    np.testing.assert_allclose(xyz[0, :, 2], data.xyz[0, perm, 2])


def _tiny_harvested_session(tmp_path, rig, num_frames=12):
    rng = np.random.default_rng(0)
    root = write_noise_video_session(tmp_path / "tiny", rig, num_frames, rng)
    session = load_session(root)
    store = str(tmp_path / "store")
    group = open_session(store, session.session_id, joint_names=list(SKELETON.joint_names), camera_names=rig.names)
    mean = walking_sequence(num_frames, 30.0, SKELETON)
    pixels = np.moveaxis(rig.project(mean), 0, 1)
    r = round_group(group, 0)
    r.create_array("mean", data=mean.astype(np.float32)[:, None])  # one subject: a person axis of 1
    selected = rng.random((num_frames, J)) < 0.7
    r.create_array("selected", data=selected[:, None])
    # soft weights, >= 0.5 exactly where selected, 0 on a tenth of the others
    weight = np.where(selected, rng.uniform(0.5, 1.0, selected.shape), rng.uniform(0.0, 0.5, selected.shape))
    weight[~selected & (rng.random(selected.shape) < 0.1)] = 0.0
    r.create_array("selection_weight", data=weight.astype(np.float32)[:, None])
    r.create_array("rois", data=np.stack([[person_roi(pixels[f, c], 64) for c in range(4)] for f in range(num_frames)]))
    for stage in ("ps", "selection"):
        r.create_array(f"done/{stage}", data=np.ones(1, bool))
    r.attrs.update({"heatmap_model": "hourglass", "frame_start": 0, "evidence": "subject"})
    return session, store


@pytest.mark.slow
def test_train3d_from_a_harvested_round(rig, tmp_path):
    session, store = _tiny_harvested_session(tmp_path, rig)
    data = single_view_samples(session, store)
    assert len(data) == 48
    assert data.contexts.shape[1:] == (384, 384, 3)
    assert data.mask.mean() > 0.5
    # each joint carries its stored selection weight wherever it is a target
    stored = np.asarray(zarr.open_group(store)["tiny.zarr/round-0/selection_weight"][:, 0])[data.frames]
    assert data.weight.dtype == np.float32
    np.testing.assert_array_equal(data.weight[data.mask], stored[data.mask])
    assert not (data.mask & (stored == 0)).any() and ((data.weight > 0) & (data.weight < 0.5)).any()
    config = SingleViewConfig(epochs=1, batch_size=8, block_frames=3, **SMALL)
    figures = train3d([session.root], store, tmp_path / "model.pt", config, device="cpu")
    assert figures["rounds"] == [0]
    assert figures["heldout"]["views"] == 24
    assert figures["train"]["steps"] == 3
    assert figures["heldout_mean_pose"]["joints"] == figures["heldout"]["joints"] > 0
    predictor = load_single_view(tmp_path / "model.pt")
    assert predictor.input_size == config.input_size == 128  # the round's 256-pixel crops, resampled
    crop = cv2.resize(data.contexts[0, 64:320, 64:320], (128, 128), interpolation=cv2.INTER_AREA)
    assert predictor.predict(crop).shape == (J, 3)
    assert predictor.meta["sessions"] == ["tiny"]
    assert predictor.meta["heldout_views"] == 24
    with pytest.raises(ValueError, match="no session 'tiny' in store"):
        train3d([session.root], str(tmp_path / "empty-store"), tmp_path / "m.pt", config)


def test_sessions_without_video_are_refused(tmp_path):
    from harvest_tasks.synthetic.scenes import make_synthetic_session

    synthetic = make_synthetic_session(tmp_path / "syn", num_frames=4)
    with pytest.raises(ValueError, match="heatmaps but no videos"):
        single_view_samples(load_session(synthetic.path), str(tmp_path / "store"))


@pytest.mark.slow
def test_cli_train3d_and_predict3d(rig, tmp_path, capfd):
    import json

    from flows.cli import main

    session, store = _tiny_harvested_session(tmp_path, rig)
    out = tmp_path / "sv.pt"
    assert main(["train3d", str(session.root), "--store", store, "--epochs", "1", "--input-size", "64",
                 "--out", str(out)]) == 0
    figures = json.loads(capfd.readouterr().out)
    assert figures["model"] == str(out)
    assert out.is_file()
    assert load_single_view(out).input_size == 64
    assert "heldout_mean_pose" in figures
    assert main(["train3d", str(session.root), "--store", store, "--input-size", "100", "--out", str(tmp_path / "x.pt")]) == 2
    assert "multiple of 32" in capfd.readouterr().err
    assert not (tmp_path / "x.pt").exists()
    image = tmp_path / "person.png"
    cv2.imwrite(str(image), np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8))
    assert main(["predict3d", str(image), "--model", str(out), "--roi", "160,120,200"]) == 0
    result = json.loads(capfd.readouterr().out)
    assert len(result["joints"]) == J
    assert len(result["joints"][0]) == 3
    assert result["roi"][:3] == [160.0, 120.0, 200.0]
    assert main(["predict3d", str(image), "--model", str(out), "--roi", "1,2"]) == 2
    assert "expected X,Y,SIDE" in capfd.readouterr().err

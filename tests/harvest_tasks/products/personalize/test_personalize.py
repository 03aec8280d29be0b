"""Personalisation: targets, masked loss, augmentation, a fine-tuning step, checkpoints through the
model registry, versioned rounds with their cache, and bad input."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import torch
from tests.conftest import FAST_PERSONALIZE, fake_round, skip_or_fail, tiny_video_session

from harvest_tasks.fusion.peaks import apply_affine, invert_affine
from harvest_tasks.geometry.crops import Roi, crop_affine, heatmap_affine
from harvest_tasks.heatmaps.models.cache import FetchError
from harvest_tasks.heatmaps.checkpoints import state_dict_sha256
from harvest_tasks.heatmaps.models.hourglass import StackedHourglass
from harvest_tasks.heatmaps.registry import load_heatmap_model
from harvest_tasks.products.personalize import (
    PersonalizeConfig,
    TrainingSet,
    augment_sample,
    augmentation_affine,
    gaussian_heatmaps,
    masked_heatmap_loss,
    next_round_config,
    personalize_round,
    project_to_heatmaps,
    spec_with_checkpoint,
    split_frames,
    training_step,
    view_annotations,
)
from harvest_tasks.session.loading import SessionError, load_session
from harvest_tasks.store.layout import open_session
from harvest_tasks.synthetic.scenes import make_synthetic_session
from storage_schemas.configs import PipelineConfig
from storage_schemas.skeleton import load_skeleton

SKELETON = load_skeleton("coco17")
J = SKELETON.num_joints


# --------------------------------------------------------------------------- targets

def test_gaussian_targets_closed_form():
    points = np.array([[10.3, 20.7], [np.nan, 3.0], [63.0, 0.0]])
    maps = gaussian_heatmaps(points, 64, sigma=1.0)
    assert maps.shape == (3, 64, 64)
    assert maps.dtype == np.float32
    v, u = np.mgrid[0:64, 0:64]
    expected = np.exp(-((u - 10.3) ** 2 + (v - 20.7) ** 2) / 2.0)
    np.testing.assert_allclose(maps[0], expected, atol=1e-6)
    assert np.unravel_index(maps[0].argmax(), maps[0].shape) == (21, 10)
    assert not maps[1].any()  # a missing joint has no target
    assert maps[2][0, 63] == pytest.approx(1.0)
    wide = gaussian_heatmaps(np.array([32.0, 32.0]), 64, sigma=2.0)
    assert wide[32, 34] == pytest.approx(math.exp(-0.5), rel=1e-5)


def test_crop_affine_matches_the_tracker_crops():
    roi = Roi(500.3, 800.7, 733.0, 0.4)
    for offset in (0.0, 0.5):
        image_to_crop = crop_affine(heatmap_affine(roi, 64, offset), 256, 64, offset)
        np.testing.assert_allclose(image_to_crop, invert_affine(roi.crop_to_image_matrix(256)), atol=1e-9)


def test_targets_centred_on_projected_selected_joints(tmp_path, rig):
    group = open_session(tmp_path / "store", "s", joint_names=list(SKELETON.joint_names), camera_names=rig.names)
    r, mean, selected, rois, peaks = fake_round(group, rig)
    frames = np.array([0, 3, 7])
    ann = view_annotations(r, rig, frames, "ps-sel", 64)
    expected = apply_affine(rois[frames][:, :, None], np.moveaxis(rig.project(mean[frames]), 0, 1))
    inside = (expected >= -0.5).all(-1) & (expected <= 63.5).all(-1)
    np.testing.assert_array_equal(ann.mask, selected[frames][:, None] & inside)
    np.testing.assert_allclose(ann.uv[ann.mask], expected[ann.mask], atol=1e-4)
    assert np.isnan(ann.uv[~ann.mask]).all()
    maps = gaussian_heatmaps(ann.uv, 64)
    f, c, j = np.argwhere(ann.mask)[0]
    v, u = np.unravel_index(maps[f, c, j].argmax(), (64, 64))
    assert abs(u - expected[f, c, j, 0]) <= 0.5
    assert abs(v - expected[f, c, j, 1]) <= 0.5

    everything = view_annotations(r, rig, frames, "ps", 64)
    np.testing.assert_array_equal(everything.mask, np.broadcast_to(inside, everything.mask.shape))
    hm = view_annotations(r, rig, frames, "hm", 64)
    peak_uv = apply_affine(rois[frames][:, :, None], peaks[frames][..., :2].astype(np.float64))
    np.testing.assert_allclose(hm.uv[hm.mask], peak_uv[hm.mask], atol=1e-3)
    hm_sel = view_annotations(r, rig, np.arange(24), "hm-sel", 64, hm_fraction=0.7)
    all_hm = view_annotations(r, rig, np.arange(24), "hm", 64)
    share = hm_sel.mask.sum((0, 1)) / all_hm.mask.sum((0, 1))
    assert np.all(share > 0.6)
    assert np.all(share < 0.8)
    scores = peaks[..., 2]
    for j in range(J):  # the kept maxima are the strongest of their joint type
        kept, dropped = scores[..., j][hm_sel.mask[..., j]], scores[..., j][all_hm.mask[..., j] & ~hm_sel.mask[..., j]]
        assert kept.min() >= dropped.max()
    with pytest.raises(ValueError, match="unknown personalisation arm"):
        view_annotations(r, rig, frames, "gt", 64)


def test_projection_behind_the_camera_is_masked(rig):
    behind = 2 * rig[0].center - np.array([0.0, 0.0, 0.9])  # on the far side of camera 0
    points = np.array([[[0.0, 0.0, 0.9], behind.tolist()]])
    rois = np.broadcast_to(np.array([[0.2, 0, 0], [0, 0.2, 0]]), (1, len(rig), 2, 3))
    uv, ok = project_to_heatmaps(rig, points, rois)
    assert ok[0, :, 0].all()
    assert not ok[0, 0, 1]
    assert np.isnan(uv[0, 0, 1]).all()


# --------------------------------------------------------------------------- loss and augmentation

def test_masked_loss_ignores_unselected_joints():
    torch.manual_seed(0)
    logits = torch.randn(2, J, 8, 8, requires_grad=True)
    targets = torch.rand(2, J, 8, 8)
    mask = torch.ones(2, J, dtype=torch.bool)
    mask[0, 3] = mask[1, 9] = False
    loss = masked_heatmap_loss(logits, targets, mask)
    per = (torch.sigmoid(logits) - targets).pow(2).mean((-1, -2))
    assert float(loss.detach()) == pytest.approx(float(per[mask].mean().detach()), rel=1e-6)
    loss.backward()
    assert logits.grad[0, 3].abs().max() == 0
    assert logits.grad[1, 9].abs().max() == 0
    assert logits.grad[0, 4].abs().max() > 0
    assert logits.grad[1, 3].abs().max() > 0
    changed = targets.clone()
    changed[0, 3] = 5.0  # an unselected joint's target does not matter at all
    assert float(masked_heatmap_loss(logits, changed, mask)) == pytest.approx(float(loss), rel=1e-6)
    assert float(masked_heatmap_loss(logits, targets, torch.zeros_like(mask))) == 0.0


def test_weighted_loss_multiplies_each_joint_term_by_its_selection_weight():
    torch.manual_seed(1)
    logits = torch.randn(2, J, 8, 8)
    targets = torch.rand(2, J, 8, 8)
    weight = torch.rand(2, J)
    weight[0, 3] = 0.0
    per = (torch.sigmoid(logits) - targets).pow(2).mean((-1, -2))
    loss = masked_heatmap_loss(logits, targets, weight)
    assert float(loss) == pytest.approx(float((per * weight).sum() / weight.sum()), rel=1e-6)
    changed = targets.clone()
    changed[0, 3] = 5.0  # a joint of weight 0 does not matter at all
    assert float(masked_heatmap_loss(logits, changed, weight)) == pytest.approx(float(loss), rel=1e-6)
    # weights 0 and 1 are the bool mask's loss; a small change of the weights, a small change of the loss
    mask = torch.rand(2, J) < 0.7
    assert float(masked_heatmap_loss(logits, targets, mask.float())) == pytest.approx(
        float(masked_heatmap_loss(logits, targets, mask)), rel=1e-6)
    nudged = masked_heatmap_loss(logits, targets, (weight + 1e-3 * torch.rand(2, J)).clamp(0, 1))
    assert abs(float(nudged) - float(loss)) < 1e-3


def test_a_training_set_s_weights_follow_their_joints():
    data = _tiny_set()
    data.weight[:] = np.random.default_rng(2).uniform(0.1, 1.0, data.weight.shape).astype(np.float32)
    _, _, weight = data.batch(range(4), None, PersonalizeConfig())
    assert weight.dtype == torch.float32
    np.testing.assert_array_equal(weight.numpy(), data.weight)  # _tiny_set's joints all lie inside the heatmap
    context = np.zeros((128, 128, 3), np.uint8)
    _, _, flipped = augment_sample(context, 64, np.full((J, 2), 32.0), data.weight[0],
                                   augmentation_affine(64, flip=True), True, SKELETON.flip_permutation)
    np.testing.assert_array_equal(flipped, data.weight[0][np.asarray(SKELETON.flip_permutation)])


def test_flip_swaps_left_right_channels_and_mirrors_coordinates():
    rng = np.random.default_rng(0)
    s = 64
    context = rng.integers(0, 255, (2 * s, 2 * s, 3), dtype=np.uint8)
    crop = context[s // 2:s // 2 + s, s // 2:s // 2 + s]
    points = rng.uniform(5, s - 5, (J, 2))
    mask = rng.random(J) < 0.8
    image, moved, moved_mask = augment_sample(context, s, points, mask, augmentation_affine(s, flip=True), True,
                                              SKELETON.flip_permutation)
    np.testing.assert_array_equal(image, crop[:, ::-1])
    perm = np.asarray(SKELETON.flip_permutation)
    np.testing.assert_allclose(moved[:, 0], s - 1 - points[perm, 0])
    np.testing.assert_allclose(moved[:, 1], points[perm, 1])
    np.testing.assert_array_equal(moved_mask, mask[perm])
    lw, rw = SKELETON.index("left_wrist"), SKELETON.index("right_wrist")
    assert moved[lw, 0] == pytest.approx(s - 1 - points[rw, 0])
    assert moved[SKELETON.index("nose"), 0] == pytest.approx(s - 1 - points[SKELETON.index("nose"), 0])
    # no augmentation: the crop itself
    same, unmoved, _ = augment_sample(context, s, points, mask, augmentation_affine(s), False, SKELETON.flip_permutation)
    np.testing.assert_array_equal(same, crop)
    np.testing.assert_allclose(unmoved, points)


def test_rotation_and_scale_move_image_and_joints_together():
    s = 128
    context = np.zeros((2 * s, 2 * s, 3), np.uint8)
    point = np.array([[90.0, 40.0]])
    cv2.circle(context, (int(point[0, 0]) + s // 2, int(point[0, 1]) + s // 2), 3, (255, 255, 255), -1)
    affine = augmentation_affine(s, rotation_deg=25.0, scale=0.8)
    image, moved, _ = augment_sample(context, s, point, np.ones(1, bool), affine, False, [0])
    ys, xs = np.nonzero(image[..., 0] > 128)
    assert abs(xs.mean() - moved[0, 0]) < 1.0
    assert abs(ys.mean() - moved[0, 1]) < 1.0


def _tiny_set(n=4, s=256, h=64, seed=0):
    rng = np.random.default_rng(seed)
    contexts = rng.integers(0, 255, (n, 2 * s, 2 * s, 3), dtype=np.uint8)
    uv = rng.uniform(8, h - 8, (n, J, 2))
    mask = rng.random((n, J)) < 0.7
    return TrainingSet.from_heatmap_points(contexts, uv, mask, s, h, 0.5, SKELETON.flip_permutation)


@pytest.mark.slow
def test_one_fine_tuning_step_reduces_the_loss():
    torch.manual_seed(0)
    module = StackedHourglass(num_joints=J, channels=32, stacks=1, depth=3).train()
    data = _tiny_set()
    x, targets, mask = data.batch(range(4), None, PersonalizeConfig())
    assert x.shape == (4, 3, 256, 256)
    assert targets.shape == (4, J, 64, 64)
    assert mask.shape == (4, J)
    optimizer = torch.optim.RMSprop(module.parameters(), lr=2.5e-4)
    before = training_step(module, optimizer, x, targets, mask)
    with torch.no_grad():
        after = float(masked_heatmap_loss(module.forward_stacks(x), targets, mask))
    assert after < before


# --------------------------------------------------------------------------- splits and specs

def test_split_alternates_blocks():
    train, held = split_frames(100, PersonalizeConfig(block_frames=20))
    assert list(held) == list(range(20, 40)) + list(range(60, 80))
    assert len(train) == 60
    assert not set(train) & set(held)
    train, _ = split_frames(100, PersonalizeConfig(block_frames=20, max_train_frames=10))
    assert len(train) == 10
    with pytest.raises(ValueError, match="no held-out frames"):
        split_frames(15, PersonalizeConfig(block_frames=20))


def test_spec_with_checkpoint():
    assert spec_with_checkpoint("blazepose-full", "/a/b.pt") == "blazepose-full@/a/b.pt"
    assert spec_with_checkpoint("blazepose-full@/old.pt", "/new.pt") == "blazepose-full@/new.pt"
    assert spec_with_checkpoint("torch:pkg.mod:Net@/old.pt", "/n.pt") == "torch:pkg.mod:Net@/n.pt"
    config = next_round_config(PipelineConfig(), "hourglass@/x.pt")
    assert config.heatmaps.model == "hourglass@/x.pt"
    assert config.ps == PipelineConfig().ps
    with pytest.raises(ValueError, match="unknown heatmap model"):
        spec_with_checkpoint("nonet", "/x.pt")
    # the paper's rate for networks like its hourglass; the converted BlazePose needs a far smaller one
    assert PersonalizeConfig().learning_rate_for("hourglass@/x.pt") == 2.5e-4
    assert PersonalizeConfig().learning_rate_for("blazepose-full@/x.pt") == 2.5e-6
    assert PersonalizeConfig(learning_rate=1e-3).learning_rate_for("blazepose-full") == 1e-3


@pytest.mark.parametrize("spec", ["blazepose-heavy", "blazepose-lite", "blazepose-heavy@ckpt.pt", " blazepose-lite@/a/b.pt"])
def test_every_blazepose_variant_gets_full_learning_rate(spec):
    # heavy and lite are fine-tuned at full's rate, never the paper's (which collapses BlazePose heatmaps)
    assert PersonalizeConfig().learning_rate_for(spec) == PersonalizeConfig().learning_rate_for("blazepose-full") == 2.5e-6


# --------------------------------------------------------------------------- checkpoints

@pytest.fixture(scope="module")
def blazepose():
    try:
        return load_heatmap_model("blazepose-full", device="cpu")
    except FetchError as exc:
        skip_or_fail(f"cannot download the mediapipe wheel: {exc}")


@pytest.mark.model
def test_blazepose_checkpoint_round_trip_through_the_registry(blazepose, tmp_path):
    module = blazepose.module
    original = {k: v.clone() for k, v in module.state_dict().items()}
    try:
        with torch.no_grad():
            for p in list(module.parameters())[:5]:
                p.add_(0.01)
        path = tmp_path / "round-1.pt"
        torch.save({k: v.detach().cpu() for k, v in module.state_dict().items()}, path)
        x = torch.rand(2, 3, 256, 256)
        with torch.inference_mode():
            expected = torch.sigmoid(module(x))
        loaded = load_heatmap_model(f"blazepose-full@{path}", device="cpu")
        assert loaded.weights_sha256 == state_dict_sha256(module) != blazepose.weights_sha256
        assert torch.equal(loaded.heatmaps(x), expected)
    finally:
        module.load_state_dict(original)


@pytest.mark.model
def test_checkpoint_of_another_architecture_is_a_clear_error(blazepose, tmp_path):
    path = tmp_path / "hourglass.pt"
    torch.save(StackedHourglass().state_dict(), path)
    with pytest.raises(ValueError, match="does not fit blazepose-full"):
        load_heatmap_model(f"blazepose-full@{path}", device="cpu")


# --------------------------------------------------------------------------- rounds on a tiny video session

@pytest.mark.slow
def test_round_is_versioned_cached_and_loads_for_the_next_round(tiny_round, tmp_path):
    session, store, _ = tiny_round
    config = PipelineConfig(heatmaps={"model": "hourglass"})
    pconfig = PersonalizeConfig(**FAST_PERSONALIZE)
    result = personalize_round(session, store, config, 0, pconfig, device="cpu")
    assert not result.reused
    assert result.round_index == 1
    assert result.arm == "ps-sel"
    assert result.checkpoint.endswith(f"tiny.models/round-1-{result.weights_sha256[:16]}.pt")
    assert result.model_spec == f"hourglass@{result.checkpoint}"
    assert len(result.train_frames) == 2
    assert set(result.heldout_frames) == set(range(6, 12)) | set(range(18, 24))
    assert result.figures["steps"] == 2
    assert result.figures["views"] == 8
    models = tmp_path / "store" / "tiny.models"
    record = json.loads((models / f"round-1-{result.key}.json").read_text())
    assert record["key"] == result.key
    assert record["config"]["epochs"] == 1
    assert json.loads((models / "round-1.json").read_text()) == record
    model = load_heatmap_model(result.model_spec, device="cpu")
    assert model.weights_sha256 == result.weights_sha256
    assert next_round_config(config, result.model_spec).heatmaps.model == result.model_spec

    again = personalize_round(session, store, config, 0, pconfig, device="cpu")
    assert again.reused
    assert again.key == result.key
    assert again.weights_sha256 == result.weights_sha256
    other = personalize_round(session, store, config, 0, PersonalizeConfig(**{**FAST_PERSONALIZE, "arm": "hm"}), device="cpu")
    assert not other.reused
    assert other.key != result.key
    assert other.checkpoint != result.checkpoint
    assert personalize_round(session, store, config, 0, pconfig, device="cpu").reused  # the other arm did not evict it


def test_too_few_annotations_refuses_and_writes_nothing(tiny_round, tmp_path):
    session, store, _ = tiny_round
    with pytest.raises(ValueError, match="fewer than min_annotations=100000: not fine-tuning"):
        personalize_round(session, store, PipelineConfig(), 0, PersonalizeConfig(**{**FAST_PERSONALIZE, "min_annotations": 100000}),
                          device="cpu")
    assert not (tmp_path / "store" / "tiny.models").exists()


def test_unfinished_round_and_heatmap_only_sessions_are_refused(tiny_round, tmp_path):
    session, store, _ = tiny_round
    with pytest.raises(ValueError, match="has no round-3"):
        personalize_round(session, store, PipelineConfig(), 3, PersonalizeConfig(**FAST_PERSONALIZE), device="cpu")
    synthetic = make_synthetic_session(tmp_path / "synthetic", num_frames=4)
    with pytest.raises(SessionError, match="brings its own heatmaps .* needs videos"):
        personalize_round(load_session(synthetic.path), store, PipelineConfig(), 0, PersonalizeConfig(), device="cpu")


@pytest.mark.slow
def test_remote_store_keeps_the_checkpoint_there_and_a_local_copy_for_the_registry(tmp_path, rig, monkeypatch):
    import fsspec

    monkeypatch.setenv("HARVEST_CACHE", str(tmp_path / "cache"))
    session = load_session(tiny_video_session(tmp_path, rig))
    store = "memory://personalize-test-store"
    group = open_session(store, session.session_id, joint_names=list(SKELETON.joint_names), camera_names=rig.names)
    r, *_ = fake_round(group, session.rig)
    r.attrs.update({"heatmap_model": "hourglass", "frame_start": 0})
    try:
        result = personalize_round(session, store, PipelineConfig(), 0, PersonalizeConfig(**FAST_PERSONALIZE), device="cpu")
        assert result.checkpoint == f"{store}/tiny.models/round-1-{result.weights_sha256[:16]}.pt"
        assert fsspec.filesystem("memory").exists(f"/personalize-test-store/tiny.models/round-1-{result.key}.json")
        local = result.model_spec.partition("@")[2]
        assert local.startswith(str(tmp_path / "cache"))
        assert load_heatmap_model(result.model_spec, device="cpu").weights_sha256 == result.weights_sha256
        assert personalize_round(session, store, PipelineConfig(), 0, PersonalizeConfig(**FAST_PERSONALIZE), device="cpu").reused
    finally:
        fsspec.filesystem("memory").rm("/personalize-test-store", recursive=True)

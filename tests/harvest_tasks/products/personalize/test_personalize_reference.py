"""Harvesting from a subset of the cameras (session.toml `cameras`) and measuring a round against a
reference harvest of the same recording: 3D joint errors and the 2D error in the cameras the round
left out."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch
from tests.conftest import write_noise_video_session

from harvest_tasks import stages
from harvest_tasks.fusion.peaks import apply_affine
from harvest_tasks.geometry.camera import random_rig
from harvest_tasks.products.personalize.evaluate import reference_figures, reference_joint_errors, unseen_camera_errors
from harvest_tasks.products.personalize.targets import gaussian_heatmaps
from harvest_tasks.session.loading import SessionError, load_session
from harvest_tasks.store.layout import open_session, round_group
from harvest_tasks.products.rounds import finished_round_group
from harvest_tasks.synthetic.scenes import make_synthetic_session, person_roi, walking_sequence
from storage_schemas.configs import PipelineConfig
from storage_schemas.skeleton import load_skeleton

SKELETON = load_skeleton("coco17")


def _with_cameras(path, cameras):
    toml = path / "session.toml"
    toml.write_text(toml.read_text() + "cameras = [" + ", ".join(f'"{c}"' for c in cameras) + "]\n")


def _harvest(session, store):
    ctx = stages.HarvestContext(session, str(store), PipelineConfig(chunk_frames=8))
    stages.run_all_stages(ctx)
    return ctx


@pytest.fixture(scope="module")
def harvests(tmp_path_factory):
    """One synthetic walk harvested from all 4 cameras and from 3 of them (reordered)."""
    root = tmp_path_factory.mktemp("subset")
    synthetic = make_synthetic_session(root / "walk", num_frames=8, seed=2)
    full = load_session(synthetic.path)
    shutil.copytree(synthetic.path, root / "walk3")
    names = full.camera_names
    _with_cameras(root / "walk3", [names[2], names[0], names[1]])
    subset = load_session(root / "walk3")
    _harvest(full, root / "store-full")
    ctx = _harvest(subset, root / "store-subset")
    return synthetic, full, subset, root, ctx


@pytest.mark.slow
def test_heldout_figures_skip_leave_one_camera_out_below_three_cameras(harvests):
    from harvest_tasks.products.personalize import heldout_figures

    synthetic, full, subset, root, _ = harvests
    three = heldout_figures(subset, str(root / "store-subset"), 0, np.arange(4, 8))
    assert three["frames"] == 4
    assert three["loco_count"] > 0
    assert set(three["loco_median_px_per_camera"]) == set(subset.camera_names)
    assert "loco_skipped" not in three
    assert three["reprojection_count"] > 0

    shutil.copytree(synthetic.path, root / "walk2")
    _with_cameras(root / "walk2", full.camera_names[:2])
    two = load_session(root / "walk2")
    _harvest(two, root / "store-two")
    figures = heldout_figures(two, str(root / "store-two"), 0, np.arange(4, 8))
    assert figures["loco_skipped"].startswith("2 cameras")
    assert "loco_median_px" not in figures
    assert figures["reprojection_median_px"] > 0
    assert 0 < figures["selected_fraction"] <= 1


@pytest.mark.slow
def test_cameras_list_selects_and_orders_the_rig_and_the_harvest_uses_only_those(harvests):
    synthetic, full, subset, root, ctx = harvests
    names = full.camera_names
    assert subset.camera_names == [names[2], names[0], names[1]]
    assert subset.rig[names[2]].to_spec() == full.rig[names[2]].to_spec()
    assert subset.input_digest() != full.input_digest()
    assert subset.external_camera_map == [2, 0, 1]
    group = finished_round_group(str(root / "store-subset"), subset.session_id, 0)
    assert group["peaks"].shape[1:3] == (1, 3)  # one person, three cameras
    assert list(ctx.group.attrs["camera_names"]) == subset.camera_names
    error = np.linalg.norm(group["mean"][:, 0] - synthetic.joints3d, axis=-1)
    assert np.nanmedian(error) < 0.06  # three cameras still harvest the walk to a few centimetres


@pytest.mark.slow
def test_evaluate_round_against_a_reference_harvest(harvests, tmp_path):
    from harvest_tasks.products.evaluation import evaluate_round

    synthetic, full, subset, root, _ = harvests
    result = evaluate_round(root / "store-subset", subset, loco=False, write=False,
                            reference_store=root / "store-full", reference_session=full)
    subset_group = finished_round_group(str(root / "store-subset"), subset.session_id, 0)
    full_group = finished_round_group(str(root / "store-full"), full.session_id, 0)
    errors = reference_joint_errors(subset_group, full_group, np.arange(8))
    assert result.reference.mpjpe_all == pytest.approx(np.nanmean(errors), rel=1e-5)
    assert result.groundtruth is not None
    assert result.reference_source.endswith("round 0")
    assert any("against" in line for line in result.summary_lines())
    assert "against the reference" in result.markdown()
    itself = evaluate_round(root / "store-full", full, loco=False, write=False, reference_store=root / "store-full")
    assert itself.reference.mpjpe_all == 0.0
    assert itself.reference.pcp == 1.0

    short = root / "walk-short"
    shutil.copytree(synthetic.path, short)
    toml = short / "session.toml"
    toml.write_text(toml.read_text() + "[frames]\nstart = 2\nstop = 6\n")
    _harvest(load_session(short), tmp_path / "store-short")
    with pytest.raises(ValueError, match="covers frames 2-5 .* needs frames 0-7"):
        evaluate_round(root / "store-subset", subset, loco=False, write=False, reference_store=tmp_path / "store-short",
                       reference_session=short)


@pytest.mark.parametrize("cameras, message", [(["nope"], "unknown: \\['nope'\\]"), (["cam_0", "cam_0"], "distinct")])
def test_bad_cameras_list_is_a_one_line_error(tmp_path, cameras, message):
    synthetic = make_synthetic_session(tmp_path / "walk", num_frames=4, seed=2)
    _with_cameras(synthetic.path, [c if c != "cam_0" else synthetic.camera_names[0] for c in cameras])
    with pytest.raises(SessionError, match=message):
        load_session(synthetic.path)


def _round(group, mean, selected, rois=None, frame_stop=None):
    r = round_group(group, 0)
    r.create_array("mean", data=mean.astype(np.float32)[:, None])  # one subject: a person axis of 1
    r.create_array("selected", data=selected[:, None])
    r.create_array("selection_weight", data=np.asarray(selected, np.float32)[:, None])  # soft_band 0's weights
    if rois is not None:
        r.create_array("rois", data=rois)
    r.attrs.update({"frame_start": 0, "frame_stop": frame_stop or len(mean), "evidence": "subject"})
    return r


class _Cameras:
    def __init__(self, names):
        self.camera_names = list(names)


def test_reference_joint_errors_and_figures_in_closed_form(tmp_path):
    rng = np.random.default_rng(0)
    mean = walking_sequence(6, 30.0, SKELETON, seed=0)
    selected = rng.random(mean.shape[:2]) < 0.5
    names = ["a", "b", "c"]
    ref = _round(open_session(str(tmp_path / "ref"), "s", joint_names=list(SKELETON.joint_names), camera_names=names,
                              skeleton=SKELETON.model_dump(mode="json")), mean, selected)
    shift = np.zeros_like(mean)
    shift[:, :, 0] = np.where(rng.random(mean.shape[:2]) < 0.25, 0.2, 0.03)  # some joints 20 cm off, the rest 3 cm
    sub = _round(open_session(str(tmp_path / "sub"), "s", joint_names=list(SKELETON.joint_names), camera_names=names[:2],
                              skeleton=SKELETON.model_dump(mode="json")), mean + shift, np.ones_like(selected))
    frames = np.array([1, 2, 4])
    errors = reference_joint_errors(sub, ref, frames)
    np.testing.assert_allclose(errors, shift[frames, :, 0], atol=1e-6)
    figures = reference_figures(_Cameras(names[:2]), sub, _Cameras(names), ref, frames)
    e = shift[frames, :, 0]
    assert figures["reference_3d_mean"] == pytest.approx(e.mean(), abs=1e-5)
    assert figures["reference_3d_selected_mean"] == pytest.approx(e[selected[frames]].mean(), abs=1e-5)
    assert figures["reference_3d_within_0.05"] == pytest.approx((e <= 0.05).mean(), abs=1e-4)
    assert figures["reference_3d_count"] == e.size
    assert "unseen_camera_median_px" not in figures

    other = _round(open_session(str(tmp_path / "other"), "s", joint_names=list(SKELETON.joint_names), camera_names=names,
                                skeleton=SKELETON.model_dump(mode="json")), mean, selected, frame_stop=99)
    with pytest.raises(ValueError, match="harvest both over the same frames"):
        reference_joint_errors(sub, other, frames)


class _ScriptedModel:
    """A heatmap model whose outputs are given in advance, batch after batch (crops ignored)."""

    joint_names = SKELETON.joint_names
    input_size, heatmap_size, heatmap_offset = 256, 64, 0.5

    def __init__(self, heatmaps: np.ndarray):
        self.queue = list(heatmaps)

    def heatmaps(self, crops: torch.Tensor) -> torch.Tensor:
        out = [self.queue.pop(0) for _ in range(len(crops))]
        return torch.from_numpy(np.stack(out))


def test_unseen_camera_error_is_the_image_distance_of_the_model_peaks_to_the_projected_reference(tmp_path):
    rig = random_rig(3, radius=4.5, height=1.6, size=(320, 240), focal=180.0, seed=1, target=(0.0, 0.0, 0.9))
    root = write_noise_video_session(tmp_path / "tiny", rig, 6, np.random.default_rng(0))
    session = load_session(root)
    mean = walking_sequence(6, 30.0, SKELETON, seed=0)
    pixels = np.moveaxis(rig.project(mean), 0, 1)  # (F, C, J, 2)
    rois = np.stack([[person_roi(pixels[f, c], 64) for c in range(3)] for f in range(6)])
    group = open_session(str(tmp_path / "store"), session.session_id, joint_names=list(SKELETON.joint_names),
                         camera_names=rig.names, skeleton=SKELETON.model_dump(mode="json"))
    ref = _round(group, mean, np.ones(mean.shape[:2], bool), rois)
    frames = np.array([0, 3, 5])
    unseen = [rig.names[2], rig.names[0]]
    uv = apply_affine(rois[frames][:, [2, 0], None], pixels[frames][:, [2, 0]])  # (F, 2, J, 2) heatmap px
    shift = np.array([1.0, 0.0])  # one heatmap pixel to the right
    model = _ScriptedModel(gaussian_heatmaps((uv + shift).reshape(-1, *uv.shape[2:]), 64, 1.5))
    errors = unseen_camera_errors(model, session, ref, unseen, frames)
    assert errors.shape == (3, 2, SKELETON.num_joints)
    # one heatmap pixel is the ROI's inverse scale in image pixels
    scale = 1.0 / np.linalg.norm(rois[frames][:, [2, 0]][..., 0], axis=-1)
    np.testing.assert_allclose(errors, np.broadcast_to(scale[..., None], errors.shape), rtol=0.05)


@pytest.mark.slow
def test_cli_evaluate_against_a_reference_store(harvests, tmp_path, capfd):
    import json

    from flows.cli import main

    _, full, subset, root, _ = harvests
    code = main(["evaluate", str(subset.root), "--store", str(root / "store-subset"), "--out", str(tmp_path / "ev"),
                 "--reference-store", str(root / "store-full"), "--reference-session", str(full.root)])
    out, err = capfd.readouterr()
    assert code == 0, err
    assert "against " in out
    assert "leave-one-camera-out error" in out
    result = json.loads((tmp_path / "ev" / "evaluation.json").read_text())
    assert result["reference"]["mpjpe_all"] > 0
    assert result["num_cameras"] == 3

    code = main(["evaluate", str(subset.root), "--store", str(root / "store-subset"), "--reference-session", str(full.root)])
    out, err = capfd.readouterr()
    assert code == 2
    assert len(err.strip().splitlines()) == 1
    assert "--reference-store" in err

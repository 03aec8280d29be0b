"""Training-set export: crops cut by the stored ROI affines out of real video files, targets in
heatmap pixels, masks and weights; heatmap-only sessions and unfinished rounds refused."""

import json
import shutil

import cv2
import numpy as np
import pytest
import torch

from harvest_tasks import stages
from harvest_tasks.fusion.peaks import apply_affine
from harvest_tasks.products.exports import ExportError, export_coco, export_training_set, open_training_set
from harvest_tasks.products.exports.training_set import model_heatmap_offset
from harvest_tasks.session.loading import load_session
from harvest_tasks.products.rounds import read_finished_round
from harvest_tasks.synthetic.scenes import make_synthetic_session
from storage_schemas.configs import PipelineConfig

NUM_FRAMES = 6
# joints far apart, each painted as a disc of its own colour (RGB)
PAINTED = {"nose": (255, 0, 0), "left_wrist": (0, 255, 0), "right_ankle": (0, 0, 255)}
RADIUS = 18


@pytest.fixture(scope="module")
def video_session(tmp_path_factory):
    """A round harvested from synthetic heatmaps, and the same session recorded as mp4 files in
    which the harvested means of three joints are painted as coloured discs."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("training")
    synthetic = make_synthetic_session(root / "heatmaps" / "walk", num_frames=NUM_FRAMES, seed=3)
    heatmap_session = load_session(synthetic.path)
    store = str(root / "store")
    ctx = stages.HarvestContext(heatmap_session, store, PipelineConfig(chunk_frames=NUM_FRAMES))
    for name in stages.STAGES:
        getattr(stages, f"{name}_stage")(ctx)
    data = read_finished_round(store, "walk")
    pixels = heatmap_session.rig.project(data.mean)  # (C, F, J, 2)
    video_dir = root / "videos" / "walk"
    (video_dir / "videos").mkdir(parents=True)
    shutil.copy(synthetic.path / "calibration.toml", video_dir / "calibration.toml")
    (video_dir / "session.toml").write_text('session_id = "walk"\nfps = 30\ncalibration = "calibration.toml"\n')
    for c, camera in enumerate(heatmap_session.camera_names):
        width, height = heatmap_session.rig[camera].size
        writer = cv2.VideoWriter(str(video_dir / "videos" / f"{camera}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30,
                                 (width, height))
        for f in range(NUM_FRAMES):
            image = np.full((height, width, 3), 40, np.uint8)
            for joint, rgb in PAINTED.items():
                x, y = pixels[c, f, data.joint_names.index(joint)]
                cv2.circle(image, (int(round(x)), int(round(y))), RADIUS, rgb[::-1], -1)
            writer.write(image)
        writer.release()
    return {"store": store, "session": load_session(video_dir), "heatmap_session": heatmap_session, "data": data}


@pytest.mark.slow
def test_training_set_round_trip(video_session, tmp_path):
    session, data = video_session["session"], video_session["data"]
    out = export_training_set(video_session["store"], session, tmp_path / "walk-train.zarr")
    group = open_training_set(out)
    cameras = session.camera_names
    assert group.attrs["joint_names"] == list(data.joint_names)
    assert group.attrs["camera_names"] == cameras
    assert group.attrs["input_size"] == 256
    assert group.attrs["heatmap_size"] == 64
    assert group.attrs["heatmap_offset"] == 0.5  # the user's own heatmaps: cell centres
    crops, targets, mask = group["crops"][:], group["targets"][:], group["mask"][:]
    assert crops.shape == (NUM_FRAMES, len(cameras), 1, 256, 256, 3)  # one subject: one person
    assert crops.dtype == np.uint8
    assert targets.shape == (NUM_FRAMES, len(cameras), 1, 17, 2)
    assert targets.dtype == np.float32
    assert mask.shape == (NUM_FRAMES, len(cameras), 1, 17)
    assert mask.dtype == bool
    assert group["frames"][:].tolist() == list(range(NUM_FRAMES))
    assert group["person_ids"][:].tolist() == [0]
    crops, targets, mask = crops[:, :, 0], targets[:, :, 0], mask[:, :, 0]
    assert np.array_equal(group["rois"][:, :, 0], data.rois)

    # targets: the harvested means projected into each view, through the ROI affine
    pixels = np.moveaxis(session.rig.project(data.mean), 0, 1)  # (F, C, J, 2)
    expected = apply_affine(data.rois[:, :, None], pixels)
    assert np.allclose(targets, expected, atol=1e-3)
    inside = ((expected >= -0.5) & (expected <= 63.5)).all(-1)
    # every joint the selection weighs, carrying its weight
    weight = group["weight"][:, :, 0]
    assert weight.dtype == np.float32
    assert np.array_equal(mask, (data.selection_weight[:, None, :] > 0) & inside)
    assert np.allclose(weight, np.where(mask, data.selection_weight[:, None, :], 0.0), atol=1e-7)
    assert mask.any() and ((weight > 0) & (weight < 1)).any()  # some joints in the soft band

    # crops: at crop pixel 4 (u + 0.5) - 0.5 of each painted joint lies that joint's colour
    checked = 0
    for joint, rgb in PAINTED.items():
        j = data.joint_names.index(joint)
        for f in range(NUM_FRAMES):
            for c in range(len(cameras)):
                u, v = targets[f, c, j]
                if not inside[f, c, j]:
                    continue
                p = np.round(4 * (np.array([u, v]) + 0.5) - 0.5).astype(int)
                if not ((0 <= p) & (p < 256)).all():
                    continue
                pixel = crops[f, c, p[1], p[0]].astype(int)
                assert np.abs(pixel - np.array(rgb)).max() < 80, (joint, f, c, pixel)
                checked += 1
    assert checked >= 0.8 * len(PAINTED) * NUM_FRAMES * len(cameras)
    # crop_affine maps image pixels to crop pixels consistently with the targets
    affine = group["crop_affine"][:, :, 0]
    assert np.allclose(apply_affine(affine[:, :, None], pixels), 4 * (expected + 0.5) - 0.5, atol=1e-6)


def test_heatmap_offset_of_a_model_spec_without_loading_it():
    assert model_heatmap_offset("blazepose-full") == 0.0
    assert model_heatmap_offset("hourglass@x.pt") == 0.5
    assert model_heatmap_offset(None) == 0.5


@pytest.mark.parametrize("spec", ["blazepose-heavy", "blazepose-lite", "blazepose-heavy@ckpt.pt", "blazepose-lite@/a/b.pt"])
def test_every_blazepose_variant_has_full_heatmap_offset(spec):
    # a round harvested with heavy or lite exports like one of full (no "unknown heatmap offset")
    assert model_heatmap_offset(spec) == model_heatmap_offset("blazepose-full") == 0.0


@pytest.mark.slow
def test_coco_full_frames_and_crops_from_videos(video_session, tmp_path):
    session = video_session["session"]
    camera = session.camera_names[0]
    export_coco(video_session["store"], session, tmp_path / "full", images="full")
    jpgs = sorted((tmp_path / "full" / "images" / camera).glob("*.jpg"))
    assert [p.name for p in jpgs] == [f"{f:06d}.jpg" for f in range(NUM_FRAMES)]
    assert cv2.imread(str(jpgs[0])).shape == (1080, 1920, 3)
    export_coco(video_session["store"], session, tmp_path / "crops", images="crops")
    dataset = json.loads((tmp_path / "crops" / f"{camera}.json").read_text())
    for image in dataset["images"]:
        crop = cv2.imread(str(tmp_path / "crops" / "images" / image["file_name"]))
        assert crop.shape[:2] == (image["height"], image["width"])


@pytest.mark.slow
def test_heatmap_only_session_has_no_training_set(video_session, tmp_path):
    with pytest.raises(ExportError, match="has no video: a training set needs images"):
        export_training_set(video_session["store"], video_session["heatmap_session"], tmp_path / "t.zarr")
    assert list(tmp_path.iterdir()) == []


def test_training_set_refuses_to_replace_foreign_data(video_session, tmp_path):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "x.txt").write_text("keep")
    with pytest.raises(ExportError, match="not a Harvest training set"):
        export_training_set(video_session["store"], video_session["session"], tmp_path / "data")
    assert (tmp_path / "data" / "x.txt").exists()
    with pytest.raises(ExportError, match="no training set at"):
        open_training_set(tmp_path / "data")


@pytest.mark.parametrize("added", ["notes.txt", "crops/notes.txt", "frames/c/0.bak"])
def test_training_set_replaces_an_earlier_one_but_never_a_file_it_did_not_write(video_session, tmp_path, added):
    out = tmp_path / "walk-train.zarr"
    export_training_set(video_session["store"], video_session["session"], out)
    written = sorted(str(p.relative_to(out)) for p in out.rglob("*"))
    assert {p.name for p in out.iterdir()} == {"zarr.json", "crops", "targets", "mask", "weight", "rois",
                                                "crop_affine", "frames", "person_ids"}
    export_training_set(video_session["store"], video_session["session"], out)  # its own: replaced whole
    assert sorted(str(p.relative_to(out)) for p in out.rglob("*")) == written
    (out / added).write_text("the user's")
    with pytest.raises(ExportError, match="not a Harvest training set") as err:
        export_training_set(video_session["store"], video_session["session"], out)
    assert "\n" not in str(err.value)
    assert (out / added).read_text() == "the user's"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["walk-train.zarr"]  # no temporary left

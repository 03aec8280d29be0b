"""COCO-keypoints and TRC exports of a finished synthetic round, the export dispatcher and CLI, and
one-line refusals of unfinished rounds with nothing written."""

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch
import zarr
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from flows.cli import main
from harvest_tasks import stages
from harvest_tasks.geometry.camera import CameraGroup
from storage_schemas.file_names import UnsafeNameError
from harvest_tasks.products.exports import (
    ExportError,
    coco_dataset,
    export_coco,
    export_round,
    export_trc,
    read_trc,
    trc_to_world,
    world_to_trc,
)
from harvest_tasks.products.exports._common import atomic_dir, check_replaceable
from harvest_tasks.products.exports.trc import pose2sim_marker_name, trc_text
from harvest_tasks.session.loading import load_session
from harvest_tasks.store.errors import StoreError
from harvest_tasks.products.rounds import read_finished_round
from harvest_tasks.synthetic.scenes import make_synthetic_session
from harvest_tasks.selection.rules import selection_weights_per_person
from storage_schemas.configs import PipelineConfig

NUM_FRAMES = 8


def harvest(session_path, store, upto=stages.STAGES):
    ctx = stages.HarvestContext(load_session(session_path), str(store), PipelineConfig(chunk_frames=NUM_FRAMES))
    for name in upto:
        getattr(stages, f"{name}_stage")(ctx)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("export")
    synthetic = make_synthetic_session(root / "walk", num_frames=NUM_FRAMES, seed=0)
    harvest(synthetic.path, root / "store")
    unfinished = root / "unfinished"
    harvest(synthetic.path, unfinished, upto=("evidence", "persons", "cubes"))
    return {"session": load_session(synthetic.path), "store": str(root / "store"), "unfinished": str(unfinished),
            "path": synthetic.path}


def run_cli(capfd, *args):
    code = main([str(a) for a in args])
    captured = capfd.readouterr()
    return code, captured.out, captured.err


# --------------------------------------------------------------------------- COCO

@pytest.mark.slow
def test_coco_json_structure(finished, tmp_path):
    session = finished["session"]
    paths = export_coco(finished["store"], session, tmp_path / "coco")
    assert sorted(paths) == sorted(session.camera_names)
    data = read_finished_round(finished["store"], session.session_id)
    pixels_all, depth_all = session.rig.project_with_depth(data.mean)
    names = list(data.joint_names)
    for c, camera in enumerate(session.camera_names):
        dataset = json.loads(paths[camera].read_text())
        assert set(dataset) >= {"info", "licenses", "images", "annotations", "categories"}
        (category,) = dataset["categories"]
        assert category["id"] == 1
        assert category["name"] == "person"
        assert category["keypoints"] == names
        assert category["skeleton"] == [[names.index(p) + 1, names.index(ch) + 1] for p, ch in session.skeleton.edges]
        assert min(min(pair) for pair in category["skeleton"]) == 1
        width, height = session.rig[camera].size
        assert len(dataset["images"]) == NUM_FRAMES
        for f, image in enumerate(dataset["images"]):
            assert image == {"id": f + 1, "file_name": f"{camera}/{f:06d}.jpg", "width": width, "height": height,
                             "frame": f}
        assert len(dataset["annotations"]) == NUM_FRAMES  # the subject is in every view
        for ann in dataset["annotations"]:
            f = ann["image_id"] - 1
            assert ann["id"] == ann["image_id"]
            assert ann["category_id"] == 1
            assert ann["iscrowd"] == 0
            keypoints = np.array(ann["keypoints"], dtype=np.float64).reshape(-1, 3)
            assert keypoints.shape == (len(names), 3)
            v = keypoints[:, 2]
            assert set(v) <= {0.0, 2.0}
            assert (keypoints[v == 0, :2] == 0).all()
            px = pixels_all[c, f]
            inside = (depth_all[c, f] > 0) & (px[:, 0] >= -0.5) & (px[:, 0] <= width - 0.5) \
                & (px[:, 1] >= -0.5) & (px[:, 1] <= height - 0.5)
            # an annotation wherever the selection weighs the joint, carrying its weight
            weights = np.array(ann["keypoint_weights"])
            assert np.array_equal(v == 2, (np.round(data.selection_weight[f], 6) > 0) & inside)
            assert np.allclose(weights[v == 2], data.selection_weight[f][v == 2], atol=1e-6)
            assert (weights[v == 0] == 0).all() and (weights <= 1).all()
            assert not (data.selected[f] & inside & (v == 0)).any()  # every selected joint is one
            assert np.allclose(keypoints[v == 2, :2], px[v == 2], atol=0.006)
            assert ann["num_keypoints"] == int((v == 2).sum()) > 0
            x, y, w, h = ann["bbox"]
            assert w > 0
            assert h > 0
            assert ann["area"] == pytest.approx(w * h, abs=0.01)
            labelled = keypoints[v == 2, :2]
            assert (labelled[:, 0] >= x).all()
            assert (labelled[:, 0] <= x + w).all()
            assert (labelled[:, 1] >= y).all()
            assert (labelled[:, 1] <= y + h).all()
            assert 0 <= x
            assert 0 <= y
            assert x + w <= width + 0.01
            assert y + h <= height + 0.01
    assert (tmp_path / "coco" / "harvest_export.json").exists()
    assert not list(tmp_path.glob(".coco.*"))  # no temporary left


@pytest.mark.slow
def test_coco_loads_and_scores_perfectly_in_pycocotools(finished, tmp_path):
    camera = finished["session"].camera_names[0]
    path = export_coco(finished["store"], finished["session"], tmp_path / "coco")[camera]
    gt = COCO(str(path))
    assert len(gt.getImgIds()) == NUM_FRAMES
    assert len(gt.getAnnIds(catIds=[1])) == NUM_FRAMES
    results = [{"image_id": a["image_id"], "category_id": 1, "keypoints": a["keypoints"], "score": 1.0}
               for a in gt.loadAnns(gt.getAnnIds())]
    evaluation = COCOeval(gt, gt.loadRes(results), iouType="keypoints")
    evaluation.evaluate()
    evaluation.accumulate()
    evaluation.summarize()
    assert evaluation.stats[0] == pytest.approx(1.0)  # its own annotations as detections: AP 1


@pytest.mark.slow
def test_coco_crop_coordinates_are_frame_coordinates_minus_the_offset(finished):
    session = finished["session"]
    data = read_finished_round(finished["store"], session.session_id)
    camera = session.camera_names[1]
    full = coco_dataset(data, session.rig, camera)
    crops = coco_dataset(data, session.rig, camera, crops=True)
    for image, a_full, a_crop in zip(crops["images"], full["annotations"], crops["annotations"]):
        x0, y0 = image["crop_offset"]
        k_full = np.array(a_full["keypoints"], float).reshape(-1, 3)
        k_crop = np.array(a_crop["keypoints"], float).reshape(-1, 3)
        labelled = k_full[:, 2] == 2
        assert np.array_equal(labelled, k_crop[:, 2] == 2)
        assert np.allclose(k_crop[labelled, :2] + [x0, y0], k_full[labelled, :2], atol=0.011)
        assert 0 < image["width"] <= session.rig[camera].size[0]


def test_coco_images_need_videos_and_nothing_is_written(finished, tmp_path):
    with pytest.raises(ExportError, match="has no video"):
        export_coco(finished["store"], finished["session"], tmp_path / "coco", images="full")
    assert not (tmp_path / "coco").exists()


def test_coco_refuses_to_replace_a_folder_that_is_not_an_export(finished, tmp_path):
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "keep.txt").write_text("precious")
    with pytest.raises(ExportError, match="not a Harvest COCO export"):
        export_coco(finished["store"], finished["session"], tmp_path / "mine")
    assert (tmp_path / "mine" / "keep.txt").read_text() == "precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]  # no temporary left beside it


def test_coco_replaces_an_earlier_export_whole_with_the_files_it_wrote(finished, tmp_path):
    out = tmp_path / "again"
    export_coco(finished["store"], finished["session"], out)
    marker = json.loads((out / "harvest_export.json").read_text())
    assert marker["files"] == ["cam01.json", "cam02.json", "cam03.json", "cam04.json"]
    # as if the earlier export had a fifth camera: its file is the export's own, replaced with the rest
    marker["files"].append("cam05.json")
    (out / "harvest_export.json").write_text(json.dumps(marker))
    (out / "cam05.json").write_text("{}")
    export_coco(finished["store"], finished["session"], out)
    assert sorted(p.name for p in out.iterdir()) == [*marker["files"][:4], "harvest_export.json"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["again"]


@pytest.mark.parametrize("added", ["notes.txt", "stale.json", "images/cam01/000000.jpg"])
def test_coco_never_deletes_a_file_it_did_not_write_in_an_earlier_export(finished, tmp_path, added):
    out = tmp_path / "again"
    export_coco(finished["store"], finished["session"], out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    (out / added).parent.mkdir(parents=True, exist_ok=True)
    (out / added).write_text("the user's")  # images/ too: this export wrote none
    with pytest.raises(ExportError, match="not a Harvest COCO export") as err:
        export_coco(finished["store"], finished["session"], out)
    assert "\n" not in str(err.value)
    assert (out / added).read_text() == "the user's"
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file() and p.name in before} == before


def test_coco_refuses_a_link_and_an_export_without_its_file_list(finished, tmp_path):
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "harvest_export.json").write_text(json.dumps({"format": "coco"}))  # no "files"
    (tmp_path / "home" / "cam01.json").write_text("the user's")
    with pytest.raises(ExportError, match="not a Harvest COCO export"):
        export_coco(finished["store"], finished["session"], tmp_path / "home")
    assert (tmp_path / "home" / "cam01.json").read_text() == "the user's"
    export_coco(finished["store"], finished["session"], tmp_path / "real")
    (tmp_path / "link").symlink_to(tmp_path / "real")
    with pytest.raises(ExportError, match="is a symbolic link"):
        export_coco(finished["store"], finished["session"], tmp_path / "link")
    assert (tmp_path / "link").is_symlink() and (tmp_path / "real" / "harvest_export.json").exists()


def test_a_file_added_to_the_target_during_the_export_is_not_deleted(tmp_path):
    out = tmp_path / "out"

    def only_our_files(folder):
        check_replaceable(folder, "test", lambda path: sorted(p.name for p in path.iterdir()) == ["ours"])

    out.mkdir()
    (out / "ours").write_text("old")
    with pytest.raises(ExportError, match="not a Harvest test export"):
        with atomic_dir(out, only_our_files) as root:
            (root / "ours").write_text("new")
            (out / "theirs").write_text("written meanwhile")
    assert sorted(p.name for p in out.iterdir()) == ["ours", "theirs"]
    assert (out / "ours").read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    with atomic_dir(out, lambda folder: None) as root:  # the check passes: replaced whole
        (root / "ours").write_text("new")
    assert [p.read_text() for p in out.iterdir()] == ["new"]



def test_coco_never_writes_outside_out_even_for_a_store_with_path_camera_names(finished, tmp_path):
    """The loaders refuse such names; a store written by hand or by another tool is not trusted either."""
    store = tmp_path / "store"
    shutil.copytree(finished["store"], store)
    session = finished["session"]
    group = zarr.open_group(str(store / f"{session.session_id}.zarr"), mode="a")
    group.attrs["camera_names"] = ["../../x", *session.camera_names[1:]]
    rig = CameraGroup([replace(session.rig.cameras[0], name="../../x"), *session.rig.cameras[1:]])
    forged = replace(session, rig=rig)
    work = tmp_path / "work"
    work.mkdir()
    with pytest.raises(UnsafeNameError, match=r"camera name '\.\./\.\./x'"):
        export_coco(store, forged, work / "out" / "coco")
    assert list(work.iterdir()) == []
    assert not (tmp_path / "x.json").exists()


# --------------------------------------------------------------------------- TRC

def test_trc_axes_put_world_z_on_trc_y():
    assert np.array_equal(world_to_trc(np.array([0.0, 0.0, 1.0])), [0.0, 1.0, 0.0])
    assert np.array_equal(world_to_trc(np.array([1.0, 2.0, 3.0])), [2.0, 3.0, 1.0])  # Pose2Sim's zup2yup
    point = np.random.default_rng(0).normal(size=(4, 3))
    assert np.array_equal(trc_to_world(world_to_trc(point)), point)
    rotation = world_to_trc(np.eye(3))  # rows: TRC axes of the world basis vectors
    assert np.linalg.det(rotation) == pytest.approx(1.0)  # a proper rotation, no mirror
    assert np.array_equal(world_to_trc(point, "world"), point)


def test_trc_text_of_a_point_at_world_z_1(tmp_path):
    path = tmp_path / "one.trc"
    path.write_text(trc_text(world_to_trc(np.array([[[0.0, 0.0, 1.0]]])), ["nose"], fps=50.0))
    parsed = read_trc(path)
    assert parsed.points[0, 0].tolist() == [0.0, 1.0, 0.0]  # Y = 1


def test_trc_round_trip(finished, tmp_path):
    session = finished["session"]
    out = export_trc(finished["store"], session.session_id, tmp_path / "walk.trc", session=session)
    lines = out.read_text().splitlines()
    assert lines[0].split("\t")[:3] == ["PathFileType", "4", "(X/Y/Z)"]
    assert lines[1].split("\t") == ["DataRate", "CameraRate", "NumFrames", "NumMarkers", "Units", "OrigDataRate",
                                    "OrigDataStartFrame", "OrigNumFrames"]
    assert lines[2].split("\t") == ["30", "30", str(NUM_FRAMES), "17", "m", "30", "0", str(NUM_FRAMES)]
    assert lines[3].startswith("Frame#\tTime\tnose\t\t\tleft_eye")
    assert lines[4].split("\t")[2:5] == ["X1", "Y1", "Z1"]
    assert len(lines) == 5 + NUM_FRAMES

    parsed = read_trc(out)
    data = read_finished_round(finished["store"], session.session_id)
    assert parsed.marker_names == list(data.joint_names)
    assert parsed.frames.tolist() == list(range(NUM_FRAMES))
    assert np.allclose(parsed.times, np.arange(NUM_FRAMES) / 30.0, atol=1e-6)
    assert parsed.data_rate == 30.0
    assert parsed.units == "m"
    expected = np.where(data.selected[..., None], world_to_trc(data.mean), np.nan)
    assert np.array_equal(np.isnan(parsed.points), np.isnan(expected))
    assert np.nanmax(np.abs(parsed.points - expected)) < 1e-6
    assert np.nanmax(np.abs(trc_to_world(parsed.points) - np.where(data.selected[..., None], data.mean, np.nan))) < 1e-6
    # unselected joints are empty fields, as Pose2Sim writes NaN
    f, j = np.argwhere(~data.selected)[0]
    fields = lines[5 + f].split("\t")
    assert fields[2 + 3 * j: 5 + 3 * j] == ["", "", ""]


def test_trc_options(finished, tmp_path):
    store, sid = finished["store"], finished["session"].session_id
    keep = read_trc(export_trc(store, sid, tmp_path / "keep.trc", fps=60, unselected="keep", marker_names="pose2sim"))
    assert not np.isnan(keep.points).any()
    assert keep.data_rate == 60.0
    assert keep.marker_names[:2] == ["Nose", "LEye"]
    assert "RAnkle" in keep.marker_names
    text = export_trc(store, sid, tmp_path / "nan.trc", fps=60, unselected="nan").read_text()
    assert "\tNaN" in text
    assert pose2sim_marker_name("left_big_toe") == "LBigToe"
    with pytest.raises(ExportError, match="no frame rate"):
        export_trc(store, sid, tmp_path / "nofps.trc")
    assert not (tmp_path / "nofps.trc").exists()


# --------------------------------------------------------------------------- dispatch, CLI, refusals

def test_export_round_dispatch_and_npz(finished, tmp_path):
    out = export_round("npz", finished["store"], "walk", tmp_path / "walk.npz")
    with np.load(out) as data:
        assert data["joints3d"].shape == (NUM_FRAMES, 1, 17, 3)
    with pytest.raises(ExportError, match="needs the session directory"):
        export_round("coco", finished["store"], "walk", tmp_path / "coco")
    with pytest.raises(ExportError, match="unknown export format"):
        export_round("fbx", finished["store"], "walk", tmp_path / "x")


def test_npz_carries_the_stored_selection_weights(finished, tmp_path):
    """End to end: the selection stage stored each joint's weight, the weights of its rule on the
    stored covariances, and the npz carries them beside the paper's cut."""
    group = zarr.open_group(f"{finished['store']}/walk.zarr/round-0", mode="r")
    stored = group["selection_weight"][:]
    assert stored.dtype == np.float32 and stored.shape == group["selected"].shape == (NUM_FRAMES, 1, 17)
    config = PipelineConfig().selection
    expected = selection_weights_per_person(config.rule, config.fraction, config.soft_band,
                                            group["cov"][:].astype(np.float64), group["present"][:])
    np.testing.assert_allclose(stored, expected, atol=1e-7)
    selected = group["selected"][:]
    assert (stored[selected] >= 0.5).all() and (stored[~selected] <= 0.5).all()
    with np.load(export_round("npz", finished["store"], "walk", tmp_path / "walk.npz")) as data:
        assert data["selection_weight"].dtype == np.float32
        np.testing.assert_array_equal(data["selection_weight"], stored)
        np.testing.assert_array_equal(data["selected"], selected)


def test_a_round_from_before_the_weights_is_refused_then_recomputed_by_a_rerun(finished, tmp_path):
    """A store written by selection stage version 2 (no selection_weight): every export refuses it
    in one line; `harvest run` recomputes the selection stage alone and the export works."""
    store = tmp_path / "store"
    shutil.copytree(finished["store"], store)
    round_path = store / "walk.zarr" / "round-0"
    shutil.rmtree(round_path / "selection_weight")
    group = zarr.open_group(str(round_path), mode="r+")
    records = dict(group.attrs["stages"])
    records["selection"] = {**records["selection"], "version": 2}
    group.attrs["stages"] = records
    with pytest.raises(StoreError, match="harvested before the selection weighed its joints") as err:
        export_round("npz", str(store), "walk", tmp_path / "old.npz")
    assert "\n" not in str(err.value) and not (tmp_path / "old.npz").exists()
    ctx = stages.HarvestContext(finished["session"], str(store), PipelineConfig(chunk_frames=NUM_FRAMES))
    ctx.begin_all()
    pending = {stage: bool(ctx.begin(stage, ctx.num_chunks(stage))[1]) for stage in stages.STAGES}
    assert pending == {stage: stage == "selection" for stage in stages.STAGES}
    stages.selection_stage(ctx)
    with np.load(export_round("npz", str(store), "walk", tmp_path / "new.npz")) as data:
        np.testing.assert_array_equal(data["selection_weight"],
                                      zarr.open_group(f"{finished['store']}/walk.zarr/round-0")["selection_weight"][:])


@pytest.mark.parametrize("fmt", ["npz", "coco", "trc", "training-set", "bvh"])
def test_unfinished_round_is_refused_with_nothing_written(finished, tmp_path, fmt):
    out = tmp_path / "out"
    with pytest.raises(StoreError, match="stage ps has not finished") as err:
        export_round(fmt, finished["unfinished"], finished["session"], out)
    assert "\n" not in str(err.value)
    assert list(tmp_path.iterdir()) == []


def test_cli_exports_coco_and_trc(finished, tmp_path, capfd):
    code, out, err = run_cli(capfd, "export", finished["path"], "--store", finished["store"], "--format", "coco",
                             "--out", tmp_path / "coco")
    assert code == 0, err
    assert sorted(p.name for p in (tmp_path / "coco").glob("*.json")) == ["cam01.json", "cam02.json", "cam03.json",
                                                                          "cam04.json", "harvest_export.json"]
    code, out, err = run_cli(capfd, "export", finished["path"], "--store", finished["store"], "--format", "trc",
                             "--out", tmp_path / "walk.trc")
    assert code == 0, err
    assert read_trc(tmp_path / "walk.trc").points.shape == (NUM_FRAMES, 17, 3)
    code, out, err = run_cli(capfd, "export", finished["path"], "--store", finished["unfinished"], "--format", "coco",
                             "--out", tmp_path / "nothing")
    assert code == 2
    assert [line for line in err.splitlines() if line.startswith("harvest: error:")] == [err.strip()]
    assert "stage ps has not finished" in err
    assert not (tmp_path / "nothing").exists()


def test_cli_coco_export_into_a_folder_of_the_user_s_is_one_line_and_deletes_nothing(finished, tmp_path, capfd):
    home = tmp_path / "home"
    (home / "documents").mkdir(parents=True)
    (home / ".bashrc").write_text("alias ll='ls -l'")
    (home / "documents" / "thesis.tex").write_text("chapter 1")
    code, out, err = run_cli(capfd, "export", finished["path"], "--store", finished["store"], "--format", "coco",
                             "--out", home)
    assert code == 2
    assert err.strip() == f"harvest: error: {home} exists and is not a Harvest COCO export (or holds files it did " \
                          "not write): choose a new folder"
    assert sorted(str(p.relative_to(home)) for p in home.rglob("*")) == [".bashrc", "documents", "documents/thesis.tex"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["home"]

"""Exports of a multi-person keypoint session (3 people, one entering late and leaving early):
COCO annotations per visible person with its track_id, a TRC file per person with empty rows
where it is absent, and the refusals of what needs video; a one-subject round keeps `out`."""

import json

import numpy as np
import pytest
from pycocotools.coco import COCO

from harvest_tasks.products.exports import (
    ExportError,
    coco_dataset,
    export_coco,
    export_round,
    export_training_set,
    export_trc,
    export_trc_persons,
    read_trc,
    world_to_trc,
)
from harvest_tasks.session.loading import load_session
from harvest_tasks.stages import HarvestContext, run_all_stages
from harvest_tasks.synthetic.scenes import make_synthetic_session
from storage_schemas.configs import PipelineConfig
from tests.harvest_tasks.products.exports.conftest import ROOM_FRAMES, ROOM_PEOPLE, ROOM_PERSON_IDS

NUM_FRAMES, NUM_PEOPLE, PERSON_IDS = ROOM_FRAMES, ROOM_PEOPLE, ROOM_PERSON_IDS  # the room (conftest.py)


@pytest.fixture(scope="module")
def subject(tmp_path_factory):
    root = tmp_path_factory.mktemp("subject")
    synthetic = make_synthetic_session(root / "walk", num_frames=4, seed=0)
    session = load_session(synthetic.path)
    store = str(root / "store")
    run_all_stages(HarvestContext(session, store, PipelineConfig(chunk_frames=4)))
    return {"session": session, "store": store}


def visible_in_view(camera, mean: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(J, 2) pixels of one frame's mean (J, 3) in `camera` and (J,) those in front of it and inside
    its image, point by point through the camera model."""
    width, height = camera.size
    pixels, depth = camera.project_with_depth(np.nan_to_num(mean))
    pixels, depth = np.asarray(pixels), np.asarray(depth)
    inside = np.isfinite(mean).all(-1) & (depth > 0) & (pixels[:, 0] >= -0.5) & (pixels[:, 0] <= width - 0.5) \
        & (pixels[:, 1] >= -0.5) & (pixels[:, 1] <= height - 0.5)
    return pixels, inside


@pytest.mark.slow
def test_coco_has_one_annotation_per_visible_person_with_its_track_id(room, tmp_path):
    session, persons = room["session"], room["persons"]
    paths = export_coco(room["store"], session, tmp_path / "coco")
    table_ids = [int(i) for i in persons[0].group["persons"][:, 0]]
    assert [data.person_id for data in persons] == table_ids == PERSON_IDS
    by_id = {data.person_id: data for data in persons}
    for camera_name in session.camera_names:
        camera = session.rig[camera_name]
        dataset = json.loads(paths[camera_name].read_text())
        # keypoint session: every frame listed from the calibration, no pixels needed
        assert [image["id"] for image in dataset["images"]] == [f + 1 for f in range(NUM_FRAMES)]
        assert all((image["width"], image["height"]) == tuple(camera.size) for image in dataset["images"])
        expected = {(f, data.person_id) for data in persons for f in range(NUM_FRAMES)
                    if data.present[f] and visible_in_view(camera, data.mean[f])[1].any()}
        found = [(ann["image_id"] - 1, ann["track_id"]) for ann in dataset["annotations"]]
        assert len(found) == len(set(found)) == len(expected) > NUM_FRAMES
        assert set(found) == expected
        assert len({ann["id"] for ann in dataset["annotations"]}) == len(found)
        assert {track for _, track in found} == set(table_ids)
        for ann in dataset["annotations"]:
            f, data = ann["image_id"] - 1, by_id[ann["track_id"]]
            keypoints = np.array(ann["keypoints"], dtype=np.float64).reshape(-1, 3)
            pixels, inside = visible_in_view(camera, data.mean[f])
            labelled = keypoints[:, 2] == 2
            assert np.array_equal(labelled, inside & (np.round(data.selection_weight[f], 6) > 0))
            assert np.allclose(np.array(ann["keypoint_weights"])[labelled], data.selection_weight[f][labelled], atol=1e-6)
            assert np.allclose(keypoints[labelled, :2], pixels[labelled], atol=0.006)
            assert (keypoints[~labelled] == 0).all()
        assert len(COCO(str(paths[camera_name])).getAnnIds(catIds=[1])) == len(expected)


@pytest.mark.slow
def test_coco_absent_person_has_no_annotation(room, tmp_path):
    session, late = room["session"], room["persons"][-1]
    paths = export_coco(room["store"], session, tmp_path / "coco")
    absent = {f + 1 for f in np.flatnonzero(~late.present)}
    for path in paths.values():
        annotations = json.loads(path.read_text())["annotations"]
        assert not [a for a in annotations if a["track_id"] == late.person_id and a["image_id"] in absent]


@pytest.mark.slow
def test_coco_crops_of_several_people_are_one_image_each(room):
    session, persons = room["session"], room["persons"]
    camera = session.camera_names[0]
    full = coco_dataset(persons, session.rig, camera)
    crops = coco_dataset(persons, session.rig, camera, crops=True)
    images = {image["id"]: image for image in crops["images"]}
    assert len(images) == len(crops["images"]) == len(crops["annotations"]) == len(full["annotations"])
    for a_full, a_crop in zip(full["annotations"], crops["annotations"]):
        image = images[a_crop["image_id"]]
        assert a_crop["image_id"] == a_crop["id"] == a_full["id"]
        assert image["file_name"] == f"{camera}/{image['frame']:06d}_P{a_crop['track_id']}.jpg"
        k_full = np.array(a_full["keypoints"], float).reshape(-1, 3)
        k_crop = np.array(a_crop["keypoints"], float).reshape(-1, 3)
        labelled = k_full[:, 2] == 2
        assert np.allclose(k_crop[labelled, :2] + image["crop_offset"], k_full[labelled, :2], atol=0.011)


def test_coco_images_and_training_set_need_videos(room, tmp_path):
    session = room["session"]
    for images in ("crops", "full"):
        with pytest.raises(ExportError, match="has no video") as err:
            export_coco(room["store"], session, tmp_path / "coco", images=images)
        assert "\n" not in str(err.value)
    with pytest.raises(ExportError, match=f"session {session.session_id} has no video: a training set needs images"):
        export_training_set(room["store"], session, tmp_path / "train.zarr")
    assert list(tmp_path.iterdir()) == []


def test_trc_one_file_per_person_empty_where_absent(room, tmp_path):
    session, persons = room["session"], room["persons"]
    paths = export_trc_persons(room["store"], session.session_id, tmp_path / "room.trc", session=session)
    assert paths == [tmp_path / f"room_P{data.person_id}.trc" for data in persons]
    assert sorted(tmp_path.iterdir()) == sorted(paths)
    for path, data in zip(paths, persons):
        parsed = read_trc(path)
        assert path.read_text().splitlines()[0].endswith(f"\t{path.name}")
        assert parsed.frames.tolist() == list(range(NUM_FRAMES))
        assert parsed.marker_names == list(data.joint_names)
        assert np.isnan(parsed.points[~data.present]).all()
        expected = np.where((data.selected & data.present[:, None])[..., None], world_to_trc(data.mean), np.nan)
        assert np.array_equal(np.isnan(parsed.points), np.isnan(expected))
        assert np.nanmax(np.abs(parsed.points - expected)) < 1e-6
        assert np.isfinite(parsed.points[data.present]).any()
    absent_row = 5 + int(np.flatnonzero(~persons[-1].present)[0])
    assert set(paths[-1].read_text().splitlines()[absent_row].split("\t")[2:]) == {""}


def test_trc_of_several_people_through_export_round_and_export_trc(room, tmp_path):
    session = room["session"]
    written = export_round("trc", room["store"], session, tmp_path / "a" / "room.trc")
    assert [p.name for p in written] == [f"room_P{data.person_id}.trc" for data in room["persons"]]
    with pytest.raises(ExportError, match=f"has {NUM_PEOPLE} people: export_trc_persons"):
        export_trc(room["store"], session.session_id, tmp_path / "b" / "room.trc", session=session)
    assert not (tmp_path / "b").exists()


@pytest.mark.slow
def test_one_subject_keeps_out_and_track_id_zero(subject, tmp_path):
    session, store = subject["session"], subject["store"]
    (path,) = export_trc_persons(store, session.session_id, tmp_path / "walk.trc", session=session)
    assert path == tmp_path / "walk.trc"
    assert export_round("trc", store, session, tmp_path / "again.trc") == tmp_path / "again.trc"
    assert path.read_text() == (tmp_path / "again.trc").read_text().replace("again.trc", "walk.trc")
    dataset = json.loads(export_coco(store, session, tmp_path / "coco")[session.camera_names[0]].read_text())
    assert dataset["annotations"]
    assert all(a["track_id"] == 0 and a["id"] == a["image_id"] for a in dataset["annotations"])

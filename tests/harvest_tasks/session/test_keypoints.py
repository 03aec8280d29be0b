"""OpenPose / Pose2Sim keypoint JSON: layouts, readers, their errors, and heatmaps drawn from keypoints."""

from __future__ import annotations

import json
import random

import numpy as np
import pytest

from storage_schemas.errors import HarvestError
from harvest_tasks.fusion.peaks import heatmap_peaks
from harvest_tasks.geometry.crops import Roi, heatmap_affine
from harvest_tasks.session.keypoints import (
    KEYPOINT_LAYOUTS,
    detect_layout,
    read_keypoint_folder,
    read_keypoint_frame,
    read_pose_folders,
    render_keypoint_heatmaps,
    resolve_layout,
    to_coco17,
)
from storage_schemas.skeleton import load_skeleton

# Where each coco17 joint (nose, left_eye, right_eye, left_ear, right_ear, left_shoulder, right_shoulder,
# left_elbow, right_elbow, left_wrist, right_wrist, left_hip, right_hip, left_knee, right_knee,
# left_ankle, right_ankle) sits in each layout, from the layouts' published joint tables.
PUBLISHED_COCO17_INDEX = {
    # OpenPose BODY_25: 0 Nose 1 Neck 2 RShoulder 3 RElbow 4 RWrist 5 LShoulder 6 LElbow 7 LWrist 8 MidHip
    # 9 RHip 10 RKnee 11 RAnkle 12 LHip 13 LKnee 14 LAnkle 15 REye 16 LEye 17 REar 18 LEar
    "body_25": [0, 16, 15, 18, 17, 5, 2, 6, 3, 7, 4, 12, 9, 13, 10, 14, 11],
    "body_25b": list(range(17)),
    "coco17": list(range(17)),
    "halpe26": list(range(17)),
}


def people_values(rng: np.random.Generator, num_people: int, layout: str) -> np.ndarray:
    """(P, K, 3) keypoints with arbitrary float pixels and confidences."""
    num_joints = len(KEYPOINT_LAYOUTS[layout])
    xy = rng.uniform(0, 1920, (num_people, num_joints, 2))
    confidence = rng.uniform(0, 1, (num_people, num_joints, 1))
    return np.concatenate([xy, confidence], axis=-1)


def write_frame(path, people: np.ndarray) -> None:
    """Writes people (P, K, 3) the way OpenPose does (extra fields included)."""
    document = {"version": 1.3, "people": [
        {"person_id": [-1], "pose_keypoints_2d": person.reshape(-1).tolist(), "face_keypoints_2d": []}
        for person in people
    ]}
    path.write_text(json.dumps(document))


def write_document(path, document) -> None:
    path.write_text(json.dumps(document))


@pytest.mark.parametrize("layout", list(KEYPOINT_LAYOUTS))
def test_frame_round_trip_is_exact(tmp_path, layout):
    people = people_values(np.random.default_rng(1), 3, layout)
    path = tmp_path / "cam01_000000_keypoints.json"
    write_frame(path, people)
    read = read_keypoint_frame(path, layout)
    assert read.shape == people.shape
    assert np.array_equal(read, people)


def test_frame_with_nobody_reads_as_zero_people(tmp_path):
    path = tmp_path / "f_000000.json"
    write_document(path, {"people": []})
    assert read_keypoint_frame(path, "body_25").shape == (0, 25, 3)
    assert read_keypoint_frame(path, None).shape == (0, 0, 3)


@pytest.mark.parametrize("layout", list(KEYPOINT_LAYOUTS))
def test_layout_maps_onto_the_coco17_skeleton(layout):
    coco17 = load_skeleton("coco17").joint_names
    index = to_coco17(layout)
    assert index.tolist() == PUBLISHED_COCO17_INDEX[layout]
    assert tuple(KEYPOINT_LAYOUTS[layout][i] for i in index) == coco17


def test_layout_joint_counts_and_names_are_unique():
    assert {name: len(joints) for name, joints in KEYPOINT_LAYOUTS.items()} == {
        "body_25": 25, "body_25b": 25, "coco17": 17, "halpe26": 26}
    for joints in KEYPOINT_LAYOUTS.values():
        assert len(set(joints)) == len(joints)


def test_layouts_extra_joints_sit_where_published():
    assert KEYPOINT_LAYOUTS["body_25"].index("mid_hip") == 8
    assert KEYPOINT_LAYOUTS["body_25"].index("right_heel") == 24
    assert KEYPOINT_LAYOUTS["body_25b"].index("head_top") == 18
    assert KEYPOINT_LAYOUTS["body_25b"].index("left_big_toe") == 19
    assert KEYPOINT_LAYOUTS["halpe26"].index("neck") == 18
    assert KEYPOINT_LAYOUTS["halpe26"].index("mid_hip") == 19
    assert KEYPOINT_LAYOUTS["halpe26"].index("right_small_toe") == 23


def test_keypoints_map_to_coco17_order(tmp_path):
    people = people_values(np.random.default_rng(2), 2, "body_25")
    path = tmp_path / "f_000003_keypoints.json"
    write_frame(path, people)
    coco = read_keypoint_frame(path, "body_25")[:, to_coco17("body_25")]
    assert np.array_equal(coco[:, 1], people[:, 16])  # left_eye is BODY_25's LEye, 16
    assert np.array_equal(coco[:, 11], people[:, 12])  # left_hip is LHip, 12


@pytest.mark.parametrize("spelling,layout", [
    ("BODY_25", "body_25"), ("BODY_25B", "body_25b"), ("COCO_17", "coco17"), ("HALPE_26", "halpe26"),
    ("Body_with_feet", "halpe26"), ("Body", "coco17"), ("coco-17", "coco17"),
])
def test_layout_names_as_pose2sim_spells_them(spelling, layout):
    assert resolve_layout(spelling) == layout


def test_unknown_layout_is_an_error():
    with pytest.raises(HarvestError, match="unknown keypoint layout 'BLAZEPOSE'"):
        resolve_layout("BLAZEPOSE")


def test_detect_layout_from_the_number_of_values():
    assert detect_layout(51, "f.json") == "coco17"
    assert detect_layout(78, "f.json") == "halpe26"
    with pytest.raises(HarvestError, match=r"f.json: 75 values per person fit the layouts body_25 and body_25b; "
                                           r"give the layout"):
        detect_layout(75, "f.json")
    with pytest.raises(HarvestError, match=r"f.json: 60 values per person match no keypoint layout"):
        detect_layout(60, "f.json")


def test_detected_layout_reads_a_halpe_frame(tmp_path):
    people = people_values(np.random.default_rng(3), 2, "halpe26")
    path = tmp_path / "f_000000.json"
    write_frame(path, people)
    assert np.array_equal(read_keypoint_frame(path, None), people)
    write_frame(path, people_values(np.random.default_rng(3), 1, "body_25"))
    with pytest.raises(HarvestError, match="give the layout"):
        read_keypoint_frame(path, None)


def one_line_error(path, layout, pattern: str) -> None:
    with pytest.raises(HarvestError, match=pattern) as err:
        read_keypoint_frame(path, layout)
    message = str(err.value)
    assert "\n" not in message and str(path) in message


@pytest.mark.parametrize("content,pattern", [
    ('{"people": [', "not valid JSON"),
    ("", "not valid JSON"),
    ('{"version": 1.3}', "no 'people' list"),
    ('{"people": {"pose_keypoints_2d": []}}', "no 'people' list"),
    ("[1, 2, 3]", "no 'people' list"),
    ('{"people": [{"face_keypoints_2d": []}]}', "person 0 has no 'pose_keypoints_2d' list"),
    ('{"people": ["x"]}', "person 0 has no 'pose_keypoints_2d' list"),
])
def test_malformed_json_is_a_one_line_error_naming_the_file(tmp_path, content, pattern):
    path = tmp_path / "cam01_000000_keypoints.json"
    path.write_text(content)
    one_line_error(path, "coco17", pattern)


def test_invalid_utf8_is_not_valid_json(tmp_path):
    path = tmp_path / "cam01_000000.json"
    path.write_bytes(b'{"people": [\xff]}')
    one_line_error(path, "coco17", "not valid JSON")


def test_wrong_number_of_values_is_an_error(tmp_path):
    path = tmp_path / "cam01_000000.json"
    people = people_values(np.random.default_rng(4), 2, "coco17")
    write_frame(path, people)
    one_line_error(path, "halpe26", r"person 0 has 51 values, layout halpe26 needs 78 \(26 joints x 3\)")
    flat = [p.reshape(-1).tolist() for p in people]
    write_document(path, {"people": [{"pose_keypoints_2d": flat[0]}, {"pose_keypoints_2d": flat[1][:-1]}]})
    one_line_error(path, "coco17", "person 1 has 50 values, layout coco17 needs 51")
    one_line_error(path, None, "person 1 has 50 values")


@pytest.mark.parametrize("bad", ["12.5", None, True, [1.0], {"x": 1}])
def test_non_numeric_values_are_an_error(tmp_path, bad):
    path = tmp_path / "cam01_000000.json"
    flat = people_values(np.random.default_rng(5), 1, "coco17").reshape(-1).tolist()
    flat[7] = bad
    write_document(path, {"people": [{"pose_keypoints_2d": flat}]})
    one_line_error(path, "coco17", "person 0 value 7 is not a number")


def write_camera(folder, frames: dict[int, np.ndarray], name: str = "{camera}_{number:012d}_keypoints.json") -> None:
    folder.mkdir(parents=True, exist_ok=True)
    numbers = list(frames)
    random.Random(0).shuffle(numbers)  # the readers must not rely on the file system's order
    for number in numbers:
        write_frame(folder / name.format(camera=folder.name, number=number), frames[number])


def test_folder_round_trip_pads_people_with_nan(tmp_path):
    rng = np.random.default_rng(6)
    counts = [2, 0, 3, 1, 0, 2, 2, 1, 3, 0, 1, 2]  # > 10 frames: 10 must sort after 9
    frames = {number: people_values(rng, count, "body_25b") for number, count in enumerate(counts, start=5)}
    write_camera(tmp_path / "cam01", frames)
    track = read_keypoint_folder(tmp_path / "cam01", "BODY_25B")
    assert track.layout == "body_25b" and track.joint_names == KEYPOINT_LAYOUTS["body_25b"]
    assert track.keypoints.shape == (len(counts), 3, 25, 3)
    assert track.frame_numbers.tolist() == list(range(5, 5 + len(counts)))
    assert track.people.tolist() == counts
    for f, (number, people) in enumerate(frames.items()):
        assert np.array_equal(track.keypoints[f, : len(people)], people)
        assert np.isnan(track.keypoints[f, len(people):]).all()


def test_folder_detects_its_layout_past_empty_frames(tmp_path):
    rng = np.random.default_rng(7)
    frames = {0: people_values(rng, 0, "coco17"), 1: people_values(rng, 1, "coco17")}
    write_camera(tmp_path / "cam01", frames, name="{camera}_{number:06d}.json")
    track = read_keypoint_folder(tmp_path / "cam01", None)
    assert track.layout == "coco17" and track.people.tolist() == [0, 1]


def test_folder_with_nobody_and_no_layout_is_an_error(tmp_path):
    write_camera(tmp_path / "cam01", {0: np.zeros((0, 17, 3)), 1: np.zeros((0, 17, 3))})
    with pytest.raises(HarvestError, match="no person in any frame"):
        read_keypoint_folder(tmp_path / "cam01", None)
    assert read_keypoint_folder(tmp_path / "cam01", "coco17").keypoints.shape == (2, 0, 17, 3)


def test_missing_frame_names_the_folder_and_the_first_missing_number(tmp_path):
    rng = np.random.default_rng(8)
    frames = {number: people_values(rng, 1, "coco17") for number in (0, 1, 2, 4, 5, 7)}
    write_camera(tmp_path / "cam02", frames)
    with pytest.raises(HarvestError, match=r"cam02: frame 3 is missing \(frames 0..7\)") as err:
        read_keypoint_folder(tmp_path / "cam02", "coco17")
    assert str(tmp_path / "cam02") in str(err.value)


def test_frame_file_names_must_carry_unique_numbers(tmp_path):
    folder = tmp_path / "cam01"
    write_camera(folder, {0: people_values(np.random.default_rng(9), 1, "coco17")})
    write_frame(folder / "cam01_0_keypoints.json", np.zeros((0, 17, 3)))
    with pytest.raises(HarvestError, match="frame 0 is also"):
        read_keypoint_folder(folder, "coco17")
    (folder / "cam01_0_keypoints.json").unlink()
    write_frame(folder / "notes.json", np.zeros((0, 17, 3)))
    with pytest.raises(HarvestError, match="notes.json: no frame number in the file name"):
        read_keypoint_folder(folder, "coco17")


def test_empty_or_absent_folder_is_an_error(tmp_path):
    (tmp_path / "cam01").mkdir()
    (tmp_path / "cam01" / "readme.txt").write_text("not a frame")
    with pytest.raises(HarvestError, match="cam01: no keypoint JSON files"):
        read_keypoint_folder(tmp_path / "cam01", "coco17")
    with pytest.raises(HarvestError, match="cam09: keypoint folder does not exist"):
        read_keypoint_folder(tmp_path / "cam09", "coco17")


def test_a_bad_frame_in_a_folder_names_that_file(tmp_path):
    folder = tmp_path / "cam01"
    write_camera(folder, {n: people_values(np.random.default_rng(n), 1, "coco17") for n in range(3)},
                 name="{camera}_{number:06d}.json")
    (folder / "cam01_000001.json").write_text('{"people": [{"pose_keypoints_2d": [1, 2')
    with pytest.raises(HarvestError, match="cam01_000001.json: not valid JSON"):
        read_keypoint_folder(folder, "coco17")


def test_pose_folders_read_every_camera_in_either_naming(tmp_path):
    rng = np.random.default_rng(10)
    pose = tmp_path / "pose"
    # Pose2Sim's own naming (cam01_json/cam01_000000.json) beside OpenPose's; the first camera sees nobody.
    write_camera(pose / "cam01_json", {n: np.zeros((0, 26, 3)) for n in range(4)}, name="cam01_{number:06d}.json")
    cam02 = {n: people_values(rng, n % 3, "halpe26") for n in range(4)}
    write_camera(pose / "cam02", cam02)
    tracks = read_pose_folders(pose, ["cam01", "cam02"], None)
    assert list(tracks) == ["cam01", "cam02"]
    assert tracks["cam01"].layout == tracks["cam02"].layout == "halpe26"
    assert tracks["cam01"].keypoints.shape == (4, 0, 26, 3)
    assert tracks["cam02"].people.tolist() == [0, 1, 2, 0]
    assert np.array_equal(tracks["cam02"].keypoints[2, :2], cam02[2])


def test_pose_folders_refuse_cameras_with_other_frames(tmp_path):
    rng = np.random.default_rng(11)
    pose = tmp_path / "pose"
    write_camera(pose / "cam01", {n: people_values(rng, 1, "coco17") for n in range(5)})
    write_camera(pose / "cam02", {n: people_values(rng, 1, "coco17") for n in range(4)})
    with pytest.raises(HarvestError, match=r"cam02: frames 0..3, camera cam01 has 0..4"):
        read_pose_folders(pose, ["cam01", "cam02"], "coco17")
    with pytest.raises(HarvestError, match="no cameras to read keypoints for"):
        read_pose_folders(pose, [], "coco17")
    with pytest.raises(HarvestError, match="no keypoint folder for camera cam03"):
        read_pose_folders(pose, ["cam01", "cam03"], "coco17")
    write_camera(pose / "cam01_json", {0: people_values(rng, 1, "coco17")})
    with pytest.raises(HarvestError, match="camera cam01 has two keypoint folders"):
        read_pose_folders(pose, ["cam01"], "coco17")


def rotated_roi() -> np.ndarray:
    """A (2, 3) image -> 64 x 64 heatmap affine of a turned crop of side 640 around (900, 500)."""
    return heatmap_affine(Roi(900.0, 500.0, 640.0, 0.4), 64, 0.5)


def test_rendered_peaks_round_trip_to_the_keypoints():
    rng = np.random.default_rng(12)
    roi = rotated_roi()
    keypoints = np.concatenate([rng.uniform([750, 350], [1050, 650], (1, 25, 2)),
                                rng.uniform(0.4, 1.0, (1, 25, 1))], axis=-1)
    maps = render_keypoint_heatmaps(keypoints, roi, 64, sigma=2.0)
    assert maps.shape == (25, 64, 64) and maps.dtype == np.float32
    pixels, scores = heatmap_peaks(maps, roi)
    image_pixels_per_heatmap_pixel = 640 / 64
    assert np.abs(pixels - keypoints[0, :, :2]).max() < 0.1 * image_pixels_per_heatmap_pixel
    assert np.allclose(scores, keypoints[0, :, 2], atol=0.05 * keypoints[0, :, 2].max())


def test_one_map_holds_every_persons_peak():
    roi = heatmap_affine(Roi(64.0, 48.0, 128.0), 64, 0.5)  # 2 image pixels per heatmap pixel
    image_from_heatmap = np.array([[2.0, 0.0, 0.5], [0.0, 2.0, -15.5]])  # its inverse, for the centres
    centres = np.array([[10.0, 20.0], [40.0, 30.0], [12.0, 20.0]])  # the third overlaps the first
    pixels = centres @ image_from_heatmap[:, :2].T + image_from_heatmap[:, 2]
    people = np.zeros((3, 1, 3))
    people[:, 0, :2], people[:, 0, 2] = pixels, (0.9, 0.5, 0.6)
    maps = render_keypoint_heatmaps(people, roi, (48, 64), sigma=1.5)
    assert maps.shape == (1, 48, 64)
    # maps[j, v, u]: rows are v; a maximum over people, not a sum, so overlapping peaks keep their height
    assert maps[0, 20, 10] == pytest.approx(0.9, abs=1e-6)
    assert maps[0, 30, 40] == pytest.approx(0.5, abs=1e-6)
    assert maps[0, 20, 12] == pytest.approx(0.6, abs=1e-6)
    assert maps.max() == pytest.approx(0.9, abs=1e-6)


def test_absent_keypoints_draw_nothing():
    people = np.full((3, 2, 3), np.nan)  # a NaN-padded row draws nothing
    people[0] = [[100.0, 100.0, 0.0], [120.0, 90.0, 0.8]]  # confidence 0: OpenPose's "not found"
    people[1] = [[np.nan, np.nan, 0.7], [np.nan, 1.0, 0.9]]
    maps = render_keypoint_heatmaps(people, heatmap_affine(Roi(100.0, 100.0, 200.0), 32, 0.5), 32, sigma=2.0)
    assert np.isfinite(maps).all()
    assert maps[0].max() == 0.0
    assert maps[1].max() == pytest.approx(0.8, abs=0.05)

"""Readers of the Shelf benchmark (4D Association's distribution): hand-written files with known
contents, every bad-input error, and the real data when it is present."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from bench.shelf_data import (
    BODY25_NUM_JOINTS,
    BODY25_PAF_PAIRS,
    read_openpose_candidates,
    read_shelf,
    read_shelf_calibration,
    read_shelf_groundtruth,
)
from storage_schemas.errors import HarvestError
from harvest_tasks.geometry.camera import look_at_rotation
from harvest_tasks.session.calibration.errors import CalibrationError

SIZE = (1032, 776)


def format_detections(frames: list[list[np.ndarray]], pafs: list[dict] | None = None, skeleton_type: int = 4) -> str:
    """A detection file from per frame 25 (n, 3) arrays of normalised x, y, score (the reader's inverse)."""
    lines = [f"{skeleton_type}\t{len(frames)}"]
    for f, joints in enumerate(frames):
        for candidates in joints:
            lines.append(str(len(candidates)))
            lines.extend(" ".join(repr(float(v)) for v in row) for row in np.asarray(candidates).reshape(-1, 3).T)
        for a, b in BODY25_PAF_PAIRS:
            matrix = (pafs[f].get((a, b)) if pafs else None)
            if matrix is None:
                matrix = np.full((len(joints[a]), len(joints[b])), 0.5)
            lines.extend(" ".join(repr(float(v)) for v in row) for row in matrix)
    return "\n".join(lines) + "\n"


def one_candidate_frames(num_frames: int) -> list[list[np.ndarray]]:
    rng = np.random.default_rng(3)
    return [[rng.uniform(0.1, 0.9, (1, 3)) for _ in range(BODY25_NUM_JOINTS)] for _ in range(num_frames)]


def test_candidates_round_trip_in_pixels(tmp_path):
    rng = np.random.default_rng(0)
    frames = []
    for _ in range(3):
        frames.append([rng.uniform(0, 1, (int(rng.integers(0, 4)), 3)) for _ in range(BODY25_NUM_JOINTS)])
    pafs = [{pair: rng.uniform(0, 1, (len(joints[pair[0]]), len(joints[pair[1]]))) for pair in BODY25_PAF_PAIRS}
            for joints in frames]
    path = tmp_path / "0.txt"
    path.write_text(format_detections(frames, pafs))
    candidates = read_openpose_candidates(path, SIZE)
    assert len(candidates) == 3 and candidates.image_size == SIZE
    for f in range(3):
        for joint in range(BODY25_NUM_JOINTS):
            expected = frames[f][joint] * np.array([SIZE[0] - 1, SIZE[1] - 1, 1.0])
            assert candidates[f].joints[joint].shape == (len(frames[f][joint]), 3)
            np.testing.assert_allclose(candidates[f].joints[joint], expected)
        assert list(candidates[f].pafs) == list(BODY25_PAF_PAIRS)
        for pair in BODY25_PAF_PAIRS:
            np.testing.assert_array_equal(candidates[f].pafs[pair], pafs[f][pair])


def test_a_joint_without_candidates_gives_empty_arrays(tmp_path):
    frames = one_candidate_frames(1)
    frames[0][8] = np.empty((0, 3))  # mid-hip: the (1, 8) and (8, 9) matrices are empty
    path = tmp_path / "0.txt"
    path.write_text(format_detections(frames))
    frame = read_openpose_candidates(path, SIZE)[0]
    assert frame.joints[8].shape == (0, 3)
    assert frame.pafs[(1, 8)].shape == (1, 0) and frame.pafs[(8, 9)].shape == (0, 1)
    assert frame.pafs[(1, 2)].shape == (1, 1)


@pytest.mark.parametrize("mutate, message", [
    (lambda text: text.replace("4\t1", "2\t1", 1), "skeleton type 2"),
    (lambda text: text.replace("4\t1", "4\t2", 1), "ends early, in frame 1, joint 0"),
    (lambda text: text + "0.5\n", "1 numbers after the last frame"),
    (lambda text: text.rsplit("\n", 2)[0] + "\n", "ends early, in frame 0, part affinities 11-24"),
    (lambda text: text.replace("\n1\n", "\n1.5\n", 1), "frame 0, joint 0: expected a count"),
    (lambda text: text.replace("\n1\n", "\nabc\n", 1), "is not a number: 'abc'"),
    (lambda text: text.replace("\n1\n", "\nnan\n", 1), "is not finite"),
])
def test_bad_detection_files_are_one_line_errors_naming_the_file(tmp_path, mutate, message):
    path = tmp_path / "3.txt"
    path.write_text(mutate(format_detections(one_candidate_frames(1))))
    with pytest.raises(HarvestError, match=message) as err:
        read_openpose_candidates(path, SIZE)
    assert str(err.value).startswith(str(path)) and "\n" not in str(err.value)


def format_groundtruth(frames: list[dict[int, np.ndarray]], num_joints: int = 15) -> str:
    lines = [f"{num_joints} {len(frames)}"]
    for people in frames:
        lines.append(str(len(people)))
        for person, joints in people.items():
            lines.append(str(person))
            rows = np.vstack([np.asarray(joints).T, np.ones(len(joints))])
            lines.extend(" ".join(repr(float(v)) for v in row) for row in rows)
    return "\n".join(lines) + "\n"


def test_groundtruth_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    frames = [{}, {2: rng.normal(size=(15, 3))}, {0: rng.normal(size=(15, 3)), 3: rng.normal(size=(15, 3))}]
    path = tmp_path / "gt.txt"
    path.write_text(format_groundtruth(frames))
    read = read_shelf_groundtruth(path)
    assert [list(people) for people in read] == [[], [2], [0, 3]]
    for expected, people in zip(frames, read):
        for person, joints in expected.items():
            np.testing.assert_array_equal(people[person], joints)


@pytest.mark.parametrize("text, message", [
    ("14 1\n0\n", "14 joints per person, expected 15"),
    ("15 2\n0\n", "ends early, in frame 1, the person count"),
    ("15 1\n1\n0\n" + "0 " * 59, "ends early, in frame 0, person 0"),
    ("15 1\n2\n0\n" + "0 " * 60 + "\n0\n" + "0 " * 60, "frame 0: person 0 appears twice"),
    ("15 1\n1\n0.5\n" + "0 " * 60, "frame 0, a person id: expected a count"),
])
def test_bad_groundtruth_files_are_one_line_errors(tmp_path, text, message):
    path = tmp_path / "gt.txt"
    path.write_text(text)
    with pytest.raises(HarvestError, match=message) as err:
        read_shelf_groundtruth(path)
    assert str(err.value).startswith(str(path))


def write_calibration(path: Path, rotation: np.ndarray, translation: np.ndarray, matrix: np.ndarray, **changes) -> None:
    entry = {"K": matrix.ravel().tolist(), "RT": np.hstack([rotation, translation[:, None]]).ravel().tolist(),
             "imgSize": list(SIZE)}
    entry.update(changes)
    path.write_text(json.dumps({"0": entry, "1": entry}))


def test_calibration_projects_as_k_times_r_x_plus_t(tmp_path):
    rotation = look_at_rotation(np.array([3.0, -2.0, 1.5]), np.zeros(3))
    translation = -rotation @ np.array([3.0, -2.0, 1.5])
    matrix = np.array([[1060.0, 0.0, 511.7], [0.0, 1071.9, 350.1], [0.0, 0.0, 1.0]])
    path = tmp_path / "calibration.json"
    write_calibration(path, rotation, translation, matrix)
    cameras = read_shelf_calibration(path)
    assert cameras.names == ["0", "1"]
    camera = cameras["0"]
    assert camera.size == SIZE and not camera.distortions.any()
    points = np.array([[0.2, -0.1, 0.9], [-0.4, 0.3, 1.7]])
    homogeneous = (matrix @ (rotation @ points.T + translation[:, None])).T
    np.testing.assert_allclose(camera.project(points), homogeneous[:, :2] / homogeneous[:, 2:], atol=1e-9)


@pytest.mark.parametrize("changes, message", [
    ({"RT": [1.0] * 12}, "field 'RT': its left 3x3 block is not a rotation matrix"),
    ({"RT": [1.0] * 11}, "field 'RT': expected 12 numbers"),
    ({"K": [1.0, 0, 0, 0, 1.0, 0, 0, 0]}, "field 'K': expected 9 numbers"),
    ({"imgSize": [1032.5, 776]}, "field 'size': expected two positive whole numbers"),
])
def test_bad_calibrations_name_the_camera_and_field(tmp_path, changes, message):
    path = tmp_path / "calibration.json"
    write_calibration(path, np.eye(3), np.zeros(3), np.diag([1000.0, 1000.0, 1.0]), **changes)
    with pytest.raises(CalibrationError, match=message) as err:
        read_shelf_calibration(path)
    assert str(err.value).startswith(f"{path}: camera '0'")


def test_calibration_that_is_not_json_or_lacks_a_key(tmp_path):
    path = tmp_path / "calibration.json"
    path.write_text("{")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        read_shelf_calibration(path)
    path.write_text(json.dumps({"0": {"K": [1] * 9, "imgSize": [10, 10]}}))
    with pytest.raises(CalibrationError, match="camera '0': field 'RT': missing"):
        read_shelf_calibration(path)


def test_real_shelf_counts_match_its_readme(shelf_dir):
    data = read_shelf(shelf_dir)
    assert data.cameras.names == ["0", "1", "2", "3", "4"]
    assert all(camera.size == SIZE for camera in data.cameras)
    assert all(len(candidates) == 301 for candidates in data.candidates.values())
    assert len(data.groundtruth) == 301
    assert Counter(person for people in data.groundtruth for person in people) == {0: 279, 1: 37, 2: 161, 3: 33}
    assert Counter(len(people) for people in data.groundtruth) == {0: 22, 1: 92, 2: 143, 3: 44}
    counts = [len(j) for c in data.candidates.values() for frame in c.frames for j in frame.joints]
    assert 2.2 < np.mean(counts) < 2.5
    # Homogeneous row of ones dropped, metres: a person is 1.5-2 m tall.
    heights = [people[p][13, 2] - people[p][[0, 5], 2].min() for people in data.groundtruth for p in people]
    assert 1.4 < np.median(heights) < 2.0


def test_real_shelf_truth_projects_onto_its_candidates(shelf_dir):
    """Calibration conventions and the pixel scale together: a true shoulder or knee projects within
    a few pixels of an OpenPose candidate of the same joint, in every view."""
    data = read_shelf(shelf_dir)
    truth_to_body25 = {8: 2, 9: 5, 1: 10, 4: 13}  # Shelf joint -> BODY_25 joint
    distances = []
    for camera in data.cameras:
        for frame in range(0, 301, 30):
            for joints in data.groundtruth[frame].values():
                pixels, depth = camera.project_with_depth(joints)
                for shelf_joint, body25_joint in truth_to_body25.items():
                    candidates = data.candidates[camera.name][frame].joints[body25_joint]
                    if len(candidates) and depth[shelf_joint] > 0:
                        distances.append(np.linalg.norm(candidates[:, :2] - pixels[shelf_joint], axis=1).min())
    assert len(distances) > 200
    assert np.median(distances) < 20.0

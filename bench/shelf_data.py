"""Readers of the Shelf benchmark as the 4D Association code distributes it: the calibration, the
per-view OpenPose BODY_25 candidates with their part-affinity scores, and the 3D ground truth.

* `calibration.json`: per camera id, `K` (3x3 row-major), `RT` (3x4 row-major, world to camera,
  metres) and `imgSize` [width, height]; no lens distortion.
* `detection/<camera>.txt`: `4 <frames>`, then per frame, for each BODY_25 joint, a count n and
  n x, n y, n scores (x, y normalised to [0, 1]: pixel = x * (width - 1)); then one n_a x n_b
  score matrix (row-major) per pair of `BODY25_PAF_PAIRS`, in that order.
* `gt.txt`: `15 <frames>`, then per frame a person count and per person its id and 4 x 15
  numbers (15 x, 15 y, 15 z in metres, 15 ones), joints in Shelf order (`SHELF_JOINT_NAMES`).

The text files are split into one float array once and walked by their counts, so a 1 MB
detection file parses in tens of milliseconds.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from storage_schemas.errors import HarvestError
from harvest_tasks.geometry.camera import CameraGroup
from harvest_tasks.geometry.rotation import matrix_to_rodrigues
from harvest_tasks.session.calibration._fields import camera_from_fields, numbers, read_json_document, where
from harvest_tasks.session.calibration.errors import CalibrationError
from harvest_tasks.session.keypoints import KEYPOINT_LAYOUTS

# 4D Association's skeleton type of OpenPose BODY_25, the first token of a detection file.
BODY25_SKELETON_TYPE = 4
BODY25_NUM_JOINTS = len(KEYPOINT_LAYOUTS["body_25"])
# OpenPose's BODY_25 part-affinity pairs (its POSE_BODY_25_PAIRS_RENDER order), which is also the
# order of the score matrices in a detection file.
BODY25_PAF_PAIRS: tuple[tuple[int, int], ...] = (
    (1, 8), (9, 10), (10, 11), (8, 9), (8, 12), (12, 13), (13, 14), (1, 2), (2, 3), (3, 4), (2, 17),
    (1, 5), (5, 6), (6, 7), (5, 18), (1, 0), (0, 15), (0, 16), (15, 17), (16, 18), (14, 19), (19, 20),
    (14, 21), (11, 22), (22, 23), (11, 24),
)
SHELF_JOINT_NAMES: tuple[str, ...] = (
    "right_ankle", "right_knee", "right_hip", "left_hip", "left_knee", "left_ankle",
    "right_wrist", "right_elbow", "right_shoulder", "left_shoulder", "left_elbow", "left_wrist",
    "head_bottom", "head_top", "mid_hip",
)
# Calibrations written as text keep 8 digits: their rotations are orthonormal to about 1e-6.
_ROTATION_TOLERANCE = 1e-5


@dataclass(frozen=True)
class OpenPoseFrame:
    """One view's bottom-up detections in one frame, not yet grouped into people.

    joints: one (n_j, 3) array per BODY_25 joint: pixel x, y and the detector's score.
    pafs: (a, b) of `BODY25_PAF_PAIRS` -> (n_a, n_b) part-affinity score of each candidate pair.
    """

    joints: tuple[np.ndarray, ...]
    pafs: Mapping[tuple[int, int], np.ndarray]


@dataclass(frozen=True)
class OpenPoseCandidates:
    """One camera's OpenPose candidates over frames; `image_size` is (width, height) in pixels."""

    frames: tuple[OpenPoseFrame, ...]
    image_size: tuple[int, int]

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, frame: int) -> OpenPoseFrame:
        return self.frames[frame]


@dataclass(frozen=True)
class ShelfData:
    """The whole distribution: cameras "0".."4", each camera's candidates, the ground truth."""

    cameras: CameraGroup
    candidates: Mapping[str, OpenPoseCandidates]
    groundtruth: list[dict[int, np.ndarray]]


def read_shelf_calibration(path: str | Path) -> CameraGroup:
    """The cameras of a Shelf `calibration.json`, named by their ids, world to camera in metres."""
    path = Path(path)
    document = read_json_document(path)
    if not isinstance(document, dict) or not document:
        raise CalibrationError(f"{path}: expected an object of cameras keyed by id")
    cameras = []
    for name, entry in document.items():
        if not isinstance(entry, dict):
            raise CalibrationError(f"{where(path, name)}: expected an object, got {entry!r}")
        for key in ("K", "RT", "imgSize"):
            if key not in entry:
                raise CalibrationError(f"{where(path, name, key)}: missing")
        extrinsics = numbers(entry["RT"], (12,), path, name, "RT").reshape(3, 4)
        rotation_matrix = extrinsics[:, :3]
        if not (np.allclose(rotation_matrix @ rotation_matrix.T, np.eye(3), atol=_ROTATION_TOLERANCE)
                and np.linalg.det(rotation_matrix) > 0):
            raise CalibrationError(f"{where(path, name, 'RT')}: its left 3x3 block is not a rotation matrix")
        fields = {
            "size": entry["imgSize"],
            "matrix": numbers(entry["K"], (9,), path, name, "K").reshape(3, 3),
            "distortions": np.zeros(5),
            "rotation": matrix_to_rodrigues(torch.as_tensor(rotation_matrix)).numpy(),
            "translation": extrinsics[:, 3],
        }
        cameras.append(camera_from_fields(path, name, fields))
    try:
        return CameraGroup(cameras)
    except ValueError as err:
        raise CalibrationError(f"{path}: {err}") from None


def _read_tokens(path: Path) -> np.ndarray:
    """Every whitespace-separated token of a text file as float64, or a HarvestError naming it."""
    try:
        words = path.read_text(encoding="ascii").split()
    except (OSError, UnicodeDecodeError) as err:
        raise HarvestError(f"{path}: cannot read: {err}") from None
    try:
        tokens = np.array(words, dtype=np.float64)
    except ValueError:
        bad = next(n for n, word in enumerate(words) if not _is_number(word))
        raise HarvestError(f"{path}: token {bad + 1} is not a number: {words[bad][:40]!r}") from None
    if not np.isfinite(tokens).all():
        bad = int(np.flatnonzero(~np.isfinite(tokens))[0])
        raise HarvestError(f"{path}: token {bad + 1} is not finite: {words[bad][:40]!r}")
    return tokens


def _is_number(word: str) -> bool:
    try:
        float(word)
    except ValueError:
        return False
    return True


class _TokenReader:
    """Walks a file's tokens by their counts; every shortfall or bad count names the file."""

    def __init__(self, path: Path, tokens: np.ndarray) -> None:
        self.path, self.tokens, self.position = path, tokens, 0

    def count(self, what: str) -> int:
        value = self.take(1, what)[0]
        if value < 0 or value != int(value):
            raise HarvestError(f"{self.path}: {what}: expected a count (a whole number >= 0), got {value:g}")
        return int(value)

    def take(self, size: int, what: str) -> np.ndarray:
        end = self.position + size
        if end > len(self.tokens):
            raise HarvestError(f"{self.path}: ends early, in {what} ({len(self.tokens)} numbers in all)")
        block = self.tokens[self.position:end]
        self.position = end
        return block

    def finish(self) -> None:
        if self.position != len(self.tokens):
            raise HarvestError(f"{self.path}: {len(self.tokens) - self.position} numbers after the last frame "
                               "(a wrong count?)")


def read_openpose_candidates(path: str | Path, image_size: tuple[int, int]) -> OpenPoseCandidates:
    """One camera's detection file -> its candidates in pixels of an image of `image_size`
    (width, height), which the file does not hold: take it from the calibration."""
    path = Path(path)
    width, height = (int(v) for v in image_size)
    reader = _TokenReader(path, _read_tokens(path))
    skeleton_type = reader.count("the skeleton type")
    if skeleton_type != BODY25_SKELETON_TYPE:
        raise HarvestError(f"{path}: skeleton type {skeleton_type}, expected {BODY25_SKELETON_TYPE} (OpenPose BODY_25)")
    num_frames = reader.count("the frame count")
    scale = np.array([width - 1, height - 1, 1.0])
    frames = []
    for frame in range(num_frames):
        joints = []
        for joint in range(BODY25_NUM_JOINTS):
            where_ = f"frame {frame}, joint {joint}"
            count = reader.count(where_)
            # x row, y row, score row -> one (n, 3) row per candidate.
            joints.append(reader.take(3 * count, where_).reshape(3, count).T * scale)
        pafs = {}
        for a, b in BODY25_PAF_PAIRS:
            rows, cols = len(joints[a]), len(joints[b])
            pafs[(a, b)] = reader.take(rows * cols, f"frame {frame}, part affinities {a}-{b}").reshape(rows, cols)
        frames.append(OpenPoseFrame(joints=tuple(joints), pafs=pafs))
    reader.finish()
    return OpenPoseCandidates(frames=tuple(frames), image_size=(width, height))


def read_shelf_groundtruth(path: str | Path) -> list[dict[int, np.ndarray]]:
    """`gt.txt` -> per frame, person id -> (15, 3) joints in metres, Shelf order (`SHELF_JOINT_NAMES`)."""
    path = Path(path)
    reader = _TokenReader(path, _read_tokens(path))
    num_joints = reader.count("the joint count")
    if num_joints != len(SHELF_JOINT_NAMES):
        raise HarvestError(f"{path}: {num_joints} joints per person, expected {len(SHELF_JOINT_NAMES)}")
    num_frames = reader.count("the frame count")
    frames = []
    for frame in range(num_frames):
        people: dict[int, np.ndarray] = {}
        for _ in range(reader.count(f"frame {frame}, the person count")):
            person = reader.count(f"frame {frame}, a person id")
            if person in people:
                raise HarvestError(f"{path}: frame {frame}: person {person} appears twice")
            # Rows x, y, z and a row of ones (homogeneous coordinates), 15 joints each.
            rows = reader.take(4 * num_joints, f"frame {frame}, person {person}").reshape(4, num_joints)
            people[person] = rows[:3].T.copy()
        frames.append(people)
    reader.finish()
    return frames


def read_shelf(directory: str | Path) -> ShelfData:
    """The distribution in `directory`: `calibration.json`, `detection/<camera>.txt`, `gt.txt`."""
    directory = Path(directory)
    cameras = read_shelf_calibration(directory / "calibration.json")
    candidates = {camera.name: read_openpose_candidates(directory / "detection" / f"{camera.name}.txt", camera.size)
                  for camera in cameras}
    groundtruth = read_shelf_groundtruth(directory / "gt.txt")
    lengths = {name: len(c) for name, c in candidates.items()}
    if any(length != len(groundtruth) for length in lengths.values()):
        raise HarvestError(f"{directory}: the detection files hold {lengths} frames, gt.txt {len(groundtruth)}")
    return ShelfData(cameras=cameras, candidates=candidates, groundtruth=groundtruth)

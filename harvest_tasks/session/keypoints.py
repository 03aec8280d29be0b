"""2D keypoints a user brings: OpenPose / Pose2Sim JSON per frame, per camera, and heatmaps drawn from them.

One JSON file per frame and camera, as OpenPose writes it (`<video>_000000000012_keypoints.json`) and
Pose2Sim does (`pose/<camera>_json/<camera>_000012.json`): ``{"people": [{"pose_keypoints_2d": [x0, y0,
c0, x1, y1, c1, ...]}, ...]}``, x and y in image pixels (pixel centres at integers, as the store's ROIs)
and c a confidence, 0 where the joint was not found (OpenPose writes 0, 0, 0 then). People are grouped
per view, not across views: person 2 of one camera need not be person 2 of another.

The layouts are the four body models Pose2Sim reads: OpenPose BODY_25 and BODY_25B, COCO-17 (RTMPose's
`Body`, MMPose) and HALPE_26 (RTMPose's `Body_with_feet`, AlphaPose). Their joints are named in our
skeletons' vocabulary (`left_shoulder`, ...), so that a layout maps onto a skeleton by name like a
session's own heatmaps do; every coco17 joint exists in every layout.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from storage_schemas.errors import HarvestError
from harvest_tasks.fusion.peaks import apply_affine
from storage_schemas.skeleton import load_skeleton

__all__ = [
    "KEYPOINT_LAYOUTS", "KeypointTrack", "layout_index", "to_coco17", "resolve_layout", "detect_layout",
    "read_keypoint_frame", "read_keypoint_folder", "camera_pose_folder", "read_pose_folders", "write_pose_folders",
    "render_keypoint_heatmaps",
]

_COCO17 = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
)
_FEET_LEFT_RIGHT = ("left_big_toe", "left_small_toe", "left_heel", "right_big_toe", "right_small_toe", "right_heel")

# Joint orders as the models write them: BODY_25 and BODY_25B from OpenPose's poseParameters.cpp,
# HALPE_26 from AlphaPose (the ids of Pose2Sim's skeletons.py agree with all four).
KEYPOINT_LAYOUTS: dict[str, tuple[str, ...]] = {
    "body_25": (
        "nose", "neck", "right_shoulder", "right_elbow", "right_wrist", "left_shoulder", "left_elbow",
        "left_wrist", "mid_hip", "right_hip", "right_knee", "right_ankle", "left_hip", "left_knee",
        "left_ankle", "right_eye", "left_eye", "right_ear", "left_ear", *_FEET_LEFT_RIGHT,
    ),
    # OpenPose names joints 17 and 18 UpperNeck and HeadTop (Pose2Sim: Neck and Head).
    "body_25b": (*_COCO17, "upper_neck", "head_top", *_FEET_LEFT_RIGHT),
    "coco17": _COCO17,
    # HALPE's Head is the top of the head and its Hip the mid-hip.
    "halpe26": (
        *_COCO17, "head_top", "neck", "mid_hip",
        "left_big_toe", "right_big_toe", "left_small_toe", "right_small_toe", "left_heel", "right_heel",
    ),
}

# Pose2Sim's skeleton names (BODY_25B, COCO_17, HALPE_26) and its RTMPose `pose_model` values.
_LAYOUT_ALIASES = {
    **{name.replace("_", ""): name for name in KEYPOINT_LAYOUTS},
    "bodywithfeet": "halpe26", "lowerbody": "halpe26", "body": "coco17",
}

_FRAME_NUMBER = re.compile(r"(\d+)(?:_keypoints)?$")


@dataclass(frozen=True)
class KeypointTrack:
    """One camera's keypoints over consecutive frames.

    keypoints (F, P, K, 3): x, y, confidence per frame, person and joint; P is the most people in one
    frame, the rows past `people[f]` are NaN. people (F,): people per frame. frame_numbers (F,): the
    numbers in the file names. layout: a KEYPOINT_LAYOUTS key. folder: where the files were read.
    """

    keypoints: np.ndarray
    people: np.ndarray
    frame_numbers: np.ndarray
    layout: str
    folder: str

    @property
    def joint_names(self) -> tuple[str, ...]:
        return KEYPOINT_LAYOUTS[self.layout]


def resolve_layout(layout: str) -> str:
    """The KEYPOINT_LAYOUTS key of a layout name, spelt as here or as Pose2Sim does ('BODY_25B')."""
    key = _LAYOUT_ALIASES.get(layout.lower().replace("_", "").replace("-", ""))
    if key is None:
        raise HarvestError(f"unknown keypoint layout {layout!r}; choose from {', '.join(KEYPOINT_LAYOUTS)}")
    return key


def layout_index(layout: str, joint_names: tuple[str, ...] | list[str]) -> np.ndarray:
    """(J,) indices into a layout's joints of each of `joint_names`: keypoints[..., index, :] are in
    the order of `joint_names`."""
    names = KEYPOINT_LAYOUTS[resolve_layout(layout)]
    missing = [n for n in joint_names if n not in names]
    if missing:
        raise HarvestError(f"keypoint layout {layout!r} has no joint {', '.join(missing)}")
    return np.array([names.index(n) for n in joint_names], dtype=np.int64)


def to_coco17(layout: str) -> np.ndarray:
    """(17,) indices into a layout's joints in the order of the coco17 skeleton's joints."""
    return layout_index(layout, load_skeleton("coco17").joint_names)


def detect_layout(num_values: int, source: str) -> str:
    """The layout of a person with `num_values` numbers (3 per joint); `source` names the file in errors.
    75 numbers are BODY_25 or BODY_25B alike, which only the user can tell apart."""
    matches = [name for name, joints in KEYPOINT_LAYOUTS.items() if 3 * len(joints) == num_values]
    if len(matches) > 1:
        raise HarvestError(
            f"{source}: {num_values} values per person fit the layouts {' and '.join(matches)}; give the layout")
    if not matches:
        known = ", ".join(f"{name} {3 * len(joints)}" for name, joints in KEYPOINT_LAYOUTS.items())
        raise HarvestError(f"{source}: {num_values} values per person match no keypoint layout ({known})")
    return matches[0]


def _is_number(value: object) -> bool:
    # JSON true/false load as bool, a subclass of int; NaN (Python's json writes it) is a number.
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _read_people(path: Path) -> list[np.ndarray]:
    """Each person's flat pose_keypoints_2d values (float64) of one JSON file, checked to be numbers."""
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise HarvestError(f"{path}: not valid JSON ({err})") from None
    people = document.get("people") if isinstance(document, dict) else None
    if not isinstance(people, list):
        raise HarvestError(f"{path}: no 'people' list (OpenPose keypoint JSON has one)")
    values = []
    for p, person in enumerate(people):
        flat = person.get("pose_keypoints_2d") if isinstance(person, dict) else None
        if not isinstance(flat, list):
            raise HarvestError(f"{path}: person {p} has no 'pose_keypoints_2d' list")
        bad = next((i for i, v in enumerate(flat) if not _is_number(v)), None)
        if bad is not None:
            raise HarvestError(f"{path}: person {p} value {bad} is not a number ({json.dumps(flat[bad])[:40]})")
        values.append(np.array(flat, dtype=np.float64))
    return values


def _people_array(people: list[np.ndarray], layout: str, path: Path) -> np.ndarray:
    """(P, K, 3) of one frame's people, each checked to have the layout's number of values."""
    num_joints = len(KEYPOINT_LAYOUTS[layout])
    for p, flat in enumerate(people):
        if len(flat) != 3 * num_joints:
            raise HarvestError(
                f"{path}: person {p} has {len(flat)} values, layout {layout} needs {3 * num_joints} "
                f"({num_joints} joints x 3)")
    return np.stack(people).reshape(-1, num_joints, 3) if people else np.zeros((0, num_joints, 3))


def read_keypoint_frame(path: str | Path, layout: str | None) -> np.ndarray:
    """(P, K, 3) pixel x, y and confidence of every person in one frame's JSON (P may be 0).

    layout: a KEYPOINT_LAYOUTS name, or None to tell it from the number of values (a frame with no
    person then has K = 0)."""
    path = Path(path)
    people = _read_people(path)
    if layout is None and not people:
        return np.zeros((0, 0, 3))
    layout = resolve_layout(layout) if layout is not None else detect_layout(len(people[0]), str(path))
    return _people_array(people, layout, path)


def _frame_files(folder: Path) -> tuple[np.ndarray, list[Path]]:
    """The folder's JSON files sorted by frame number, checked to be consecutive and unique."""
    if not folder.is_dir():
        raise HarvestError(f"{folder}: keypoint folder does not exist")
    numbered: dict[int, Path] = {}
    for path in folder.glob("*.json"):
        match = _FRAME_NUMBER.search(path.stem)
        if match is None:
            raise HarvestError(f"{path}: no frame number in the file name (expected <name>_000012_keypoints.json)")
        number = int(match.group(1))
        if number in numbered:
            raise HarvestError(f"{path}: frame {number} is also {numbered[number].name}")
        numbered[number] = path
    if not numbered:
        raise HarvestError(f"{folder}: no keypoint JSON files")
    numbers = np.array(sorted(numbered))
    gaps = np.flatnonzero(np.diff(numbers) != 1)
    if len(gaps):
        raise HarvestError(f"{folder}: frame {numbers[gaps[0]] + 1} is missing (frames {numbers[0]}..{numbers[-1]})")
    return numbers, [numbered[n] for n in numbers]


def _folder_layout(layout: str | None, folders: list[tuple[list[Path], list[list[np.ndarray]]]], where: Path) -> str:
    """The given layout, or the one told from the first person in the folders' (paths, frames)."""
    if layout is not None:
        return resolve_layout(layout)
    for paths, frames in folders:
        for people, path in zip(frames, paths):
            if people:
                return detect_layout(len(people[0]), str(path))
    raise HarvestError(f"{where}: no person in any frame, so the keypoint layout cannot be told; give it")


def _read_folder_people(folder: Path) -> tuple[np.ndarray, list[Path], list[list[np.ndarray]]]:
    numbers, paths = _frame_files(folder)
    return numbers, paths, [_read_people(path) for path in paths]


def _track(folder: Path, numbers: np.ndarray, paths: list[Path], frames: list[list[np.ndarray]],
           layout: str) -> KeypointTrack:
    arrays = [_people_array(people, layout, path) for people, path in zip(frames, paths)]
    counts = np.array([len(a) for a in arrays], dtype=np.int64)
    keypoints = np.full((len(arrays), int(counts.max()), len(KEYPOINT_LAYOUTS[layout]), 3), np.nan)
    for f, people in enumerate(arrays):
        keypoints[f, : len(people)] = people
    return KeypointTrack(keypoints, counts, numbers, layout, str(folder))


def read_keypoint_folder(folder: str | Path, layout: str | None) -> KeypointTrack:
    """One camera's keypoints from a folder of per-frame JSON files.

    Frames are ordered by the last number in each file name and must be consecutive: a missing
    frame is an error naming the folder and the first missing number. layout: a KEYPOINT_LAYOUTS
    name, or None to tell it from the number of values of the first person found."""
    folder = Path(folder)
    numbers, paths, frames = _read_folder_people(folder)
    return _track(folder, numbers, paths, frames, _folder_layout(layout, [(paths, frames)], folder))


def camera_pose_folder(pose_dir: str | Path, camera: str) -> Path:
    """A camera's keypoint folder: `pose_dir/<camera>` or, as Pose2Sim names it, `pose_dir/<camera>_json`."""
    pose_dir = Path(pose_dir)
    found = [folder for folder in (pose_dir / camera, pose_dir / f"{camera}_json") if folder.is_dir()]
    if len(found) > 1:
        raise HarvestError(f"{pose_dir}: camera {camera} has two keypoint folders, {found[0].name} and {found[1].name}")
    if not found:
        raise HarvestError(f"{pose_dir}: no keypoint folder for camera {camera} ({camera}/ or {camera}_json/)")
    return found[0]


def read_pose_folders(pose_dir: str | Path, camera_names: list[str] | tuple[str, ...],
                      layout: str | None) -> dict[str, KeypointTrack]:
    """Every camera's KeypointTrack from `pose_dir/<camera>[_json]/`, all over the same frame numbers and
    in one layout (None: told from the first person of any camera)."""
    if not camera_names:
        raise HarvestError(f"{pose_dir}: no cameras to read keypoints for")
    folders = {camera: camera_pose_folder(pose_dir, camera) for camera in camera_names}
    read = {camera: _read_folder_people(folder) for camera, folder in folders.items()}
    reference = camera_names[0]
    for camera, (numbers, _, _) in read.items():
        expected = read[reference][0]
        if not np.array_equal(numbers, expected):
            raise HarvestError(
                f"{folders[camera]}: frames {numbers[0]}..{numbers[-1]}, camera {reference} has "
                f"{expected[0]}..{expected[-1]}")
    resolved = _folder_layout(layout, [(paths, frames) for _, paths, frames in read.values()], Path(pose_dir))
    return {camera: _track(folders[camera], *read[camera], resolved) for camera in camera_names}


def write_pose_folders(pose_dir: str | Path, people: list[list[np.ndarray]], camera_names: list[str] | tuple[str, ...],
                       first_frame: int = 0) -> Path:
    """Write `pose_dir/<camera>/<camera>_<frame:06d>.json` as Pose2Sim names them: people[f][c] the
    (P, K, 3) people of frame first_frame + f in camera c. An unknown joint (NaN) is written as
    OpenPose writes one, 0, 0, 0; strict JSON has no NaN."""
    pose_dir = Path(pose_dir)
    for c, camera in enumerate(camera_names):
        folder = pose_dir / camera
        folder.mkdir(parents=True, exist_ok=True)
        for f, frame_people in enumerate(people):
            document = {"version": 1.3, "people": [
                {"person_id": [-1], "pose_keypoints_2d": [
                    round(float(v), 3) for v in np.where(np.isfinite(person).all(-1, keepdims=True), person, 0.0).reshape(-1)]}
                for person in frame_people[c]
            ]}
            (folder / f"{camera}_{first_frame + f:06d}.json").write_text(json.dumps(document))
    return pose_dir


def render_keypoint_heatmaps(people: np.ndarray, roi: np.ndarray, size: int | tuple[int, int],
                             sigma: float) -> np.ndarray:
    """(K, H, W) float32 heatmaps of every person's keypoints, as a bottom-up model gives them.

    people (P, K, 3) image pixels x, y and confidence; roi (2, 3) the store's image -> heatmap affine;
    size H = W or (H, W); sigma in heatmap pixels. Each keypoint is a Gaussian of its confidence as
    amplitude, centred on its heatmap position (pixel centres at integers); a map holds the maximum
    over people, so every person's peak stays a peak. NaN rows and a confidence of 0 draw nothing.
    """
    height, width = (int(size), int(size)) if np.ndim(size) == 0 else size
    people = np.asarray(people, dtype=np.float64)
    centres = apply_affine(np.asarray(roi, dtype=np.float64), people[..., :2])  # (P, K, 2) heatmap u, v
    confidence = people[..., 2]
    drawn = np.isfinite(centres).all(-1) & np.isfinite(confidence) & (confidence > 0)
    amplitude = np.where(drawn, confidence, 0.0)
    centres = np.where(drawn[..., None], centres, 0.0)
    # An isotropic Gaussian is separable: the product of a row profile and a column profile.
    columns = np.exp(-((np.arange(width) - centres[..., 0, None]) ** 2) / (2 * sigma**2))  # (P, K, W)
    rows = np.exp(-((np.arange(height) - centres[..., 1, None]) ** 2) / (2 * sigma**2))  # (P, K, H)
    maps = np.zeros((people.shape[1], height, width), np.float32)
    for person in range(len(people)):
        blobs = amplitude[person, :, None, None] * rows[person, :, :, None] * columns[person, :, None, :]
        np.maximum(maps, blobs.astype(np.float32), out=maps)
    return maps

"""Synthetic sessions of several people with known 3D ground truth, in the 2D input forms a user brings.

People walk round circles in a ~4 x 4 m area (world frame: Z up, metres), each at a body scale of
their own (so each has their own limb lengths). Persons 0 and 1 walk round two circles that nearly
touch at the origin, in opposite directions, and pass there with their pelvises `min_separation`
apart; with three or more people the last one enters late and leaves early. A ring of cameras
sees them and the 2D input is written as a detector would give it:

* ``keypoints``: Pose2Sim / OpenPose JSON per camera and frame, people in a random order per view
  (not associated across views), with pixel noise, dropped joints (0, 0, 0 as OpenPose writes them),
  people missing from some views, an occasional false person; only people inside the image.
* ``heatmaps``: full-frame bottom-up heatmaps (one map holds every person's peaks), drawn from the
  same per-view people, with ROIs mapping the whole image onto the heatmap; `ViewNoise` can add a
  real detector's faults: duplicate and spurious peaks, low scores on true joints (two people's
  joints closer than a peak's width merge into one peak of themselves).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from harvest_tasks.geometry.camera import CameraGroup, random_rig
from harvest_tasks.geometry.crops import Roi, heatmap_affine
from harvest_tasks.session.calibration import save_calibration_toml
from harvest_tasks.session.keypoints import (
    KEYPOINT_LAYOUTS,
    render_keypoint_heatmaps,
    resolve_layout,
    write_pose_folders,
)
from harvest_tasks.synthetic.scenes import body_frame_pose, write_heatmap_store
from storage_schemas.skeleton import Skeleton, load_skeleton

__all__ = [
    "MultiPersonSession", "ViewNoise", "pelvis", "default_presence", "multiperson_walks", "layout_joints",
    "view_people", "full_frame_roi", "make_multiperson_session",
]

# Persons 0 and 1: circles of this radius (metres) and walking speed (m/s) that nearly touch at the origin.
PAIR_RADIUS, PAIR_SPEED = 0.8, 1.0
# Everyone else: (centre x, centre y, radius, speed), placed clear of the pair's circles and of each other
# (at least 0.5 m between any two paths).
OTHER_PATHS = (
    (1.6, 0.0, 0.4, 0.8), (-1.6, 0.0, 0.4, 0.8),
    (1.6, 1.6, 0.3, 0.6), (-1.6, -1.6, 0.3, 0.6), (1.6, -1.6, 0.3, 0.6), (-1.6, 1.6, 0.3, 0.6),
)
MAX_PEOPLE = 2 + len(OTHER_PATHS)
GAIT_FREQUENCY = 0.9  # strides per second, as scenes.walking_sequence
UP = np.array([0.0, 0.0, 1.0])
FORMS = ("keypoints", "heatmaps")


@dataclass(frozen=True)
class ViewNoise:
    """How each camera's 2D people differ from the projected truth, per (frame, camera)."""

    pixel_noise: float = 1.5  # image pixels, standard deviation of every kept keypoint
    drop: float = 0.05  # per joint: not found (confidence 0, x = y = 0)
    occlusion: float = 0.08  # per person: missing from the view although inside it
    false_person: float = 0.05  # per view: one extra, partial, low-confidence person
    min_inside: float = 0.5  # share of a person's joints inside the image for it to be written
    confidence: tuple[float, float] = (0.6, 1.0)  # range of a found joint's confidence
    # Faults of a real detector (they default to none, the scenes of the first tests):
    low_score: float = 0.0  # per found joint: confidence drawn from low_confidence instead
    low_confidence: tuple[float, float] = (0.15, 0.35)
    duplicate: float = 0.0  # per found joint, heatmaps form: a second, weaker peak a few pixels off
    duplicate_offset: float = 8.0  # image px, standard deviation of a duplicate's offset
    spurious: float = 0.0  # per view and joint, heatmaps form: mean count of peaks where nobody is


@dataclass(frozen=True)
class MultiPersonSession:
    """A written session: truth (F, P, J, 3) world joints of the skeleton, NaN where a person is absent;
    person_ids (P,); visible (F, C, P), whether the person was written in that camera's view."""

    path: Path
    truth: np.ndarray
    person_ids: np.ndarray
    rig: CameraGroup
    visible: np.ndarray
    form: str


def pelvis(joints: np.ndarray, skeleton: Skeleton) -> np.ndarray:
    """(..., 3) mean of the skeleton's root joints (the pelvis) of joints (..., J, 3)."""
    return joints[..., [skeleton.index(name) for name in skeleton.root_joints], :].mean(axis=-2)


def default_presence(num_frames: int, num_people: int) -> list[tuple[int, int]]:
    """(start, stop) frames of each person: everyone throughout, except that with three or more
    people the last one enters a quarter in and leaves a quarter before the end."""
    presence = [(0, num_frames)] * num_people
    if num_people >= 3:
        presence[-1] = (num_frames // 4, num_frames - num_frames // 4)
    return presence


def _body(phase: float, scale: float, skeleton: Skeleton) -> np.ndarray:
    """(J, 3) body-frame joints of a person of `scale` (scaled about the ground under the pelvis)."""
    return scale * body_frame_pose(phase, skeleton)


def _circle_walk(times: np.ndarray, centre: np.ndarray, radius: float, speed: float, start_angle: float,
                 direction: float, gait_phase: float, scale: float, skeleton: Skeleton) -> np.ndarray:
    """(F, J, 3) world joints walking round a circle, at `start_angle` when times = 0; direction +1 is
    counter-clockwise seen from above."""
    poses = np.empty((len(times), skeleton.num_joints, 3))
    for f, t in enumerate(times):
        angle = start_angle + direction * speed * t / radius
        position = np.array([centre[0] + radius * np.cos(angle), centre[1] + radius * np.sin(angle), 0.0])
        forward = direction * np.array([-np.sin(angle), np.cos(angle), 0.0])
        rotation = np.stack([forward, np.cross(UP, forward), UP], axis=1)  # body x forward, y left, z up
        body = _body(gait_phase + 2 * np.pi * GAIT_FREQUENCY * t, scale, skeleton)
        poses[f] = position + body @ rotation.T
    return poses


def _check_presence(presence: Sequence[tuple[int, int]], num_frames: int, num_people: int,
                    pass_frame: int) -> None:
    if len(presence) != num_people:
        raise ValueError(f"present: {len(presence)} ranges for {num_people} people")
    for person, (start, stop) in enumerate(presence):
        if not 0 <= start < stop <= num_frames:
            raise ValueError(f"present: person {person} range {start}..{stop} is not inside 0..{num_frames}")
    if num_people >= 2 and not all(start <= pass_frame < stop for start, stop in presence[:2]):
        raise ValueError(f"present: persons 0 and 1 must both be present at the pass frame {pass_frame}")


def multiperson_walks(num_frames: int, num_people: int, fps: float = 30.0, skeleton: Skeleton | None = None,
                      seed: int = 0, min_separation: float = 0.5, pass_frame: int | None = None,
                      present: Sequence[tuple[int, int]] | None = None) -> np.ndarray:
    """(F, P, J, 3) world joints of `num_people` walking, NaN where a person is absent.

    Persons 0 and 1 pass each other in opposite directions at `pass_frame` (default F // 2), their
    pelvises (`pelvis`) then exactly `min_separation` apart (their closest approach). `present` gives
    each person's (start, stop) frames (default `default_presence`). Body scales (0.92 to 1.08),
    gait phases and the other people's start angles and directions are drawn from `seed`.
    """
    if not 1 <= num_people <= MAX_PEOPLE:
        raise ValueError(f"num_people must be 1 to {MAX_PEOPLE}, got {num_people}")
    if not 0.0 < min_separation <= 1.0:
        raise ValueError(f"min_separation must be in (0, 1] metres, got {min_separation}")
    skeleton = skeleton or load_skeleton("coco17")
    pass_frame = num_frames // 2 if pass_frame is None else pass_frame
    if not 0 <= pass_frame < num_frames:
        raise ValueError(f"pass_frame {pass_frame} is not a frame of 0..{num_frames - 1}")
    presence = default_presence(num_frames, num_people) if present is None else list(present)
    _check_presence(presence, num_frames, num_people, pass_frame)
    rng = np.random.default_rng(seed)
    scales = rng.uniform(0.92, 1.08, num_people)
    gait_phases = rng.uniform(0, 2 * np.pi, num_people)
    gait_phases[1:2] = gait_phases[0]  # the pair in step, so their pelvis heights differ only by their scales
    times = (np.arange(num_frames) - pass_frame) / fps  # 0 at the pass
    walks = np.empty((num_frames, num_people, skeleton.num_joints, 3))
    if num_people >= 2:
        heights = [pelvis(_body(gait_phases[0], scales[p], skeleton), skeleton)[2] for p in (0, 1)]
        height_gap = abs(heights[0] - heights[1])
        if height_gap >= min_separation:
            raise ValueError(f"min_separation {min_separation} is below the pair's pelvis height gap {height_gap:.3f}")
        lateral = np.sqrt(min_separation**2 - height_gap**2)
        offset = PAIR_RADIUS + lateral / 2
        # Person 0 at the bottom of the upper circle heading +x, person 1 at the top of the lower one heading -x.
        for person, centre_y, start_angle in ((0, offset, -np.pi / 2), (1, -offset, np.pi / 2)):
            walks[:, person] = _circle_walk(times, np.array([0.0, centre_y]), PAIR_RADIUS, PAIR_SPEED, start_angle,
                                            1.0, gait_phases[person], scales[person], skeleton)
    else:
        walks[:, 0] = _circle_walk(times, np.zeros(2), PAIR_RADIUS, PAIR_SPEED, 0.0, 1.0, gait_phases[0],
                                   scales[0], skeleton)
    for person in range(2, num_people):
        centre_x, centre_y, radius, speed = OTHER_PATHS[person - 2]
        walks[:, person] = _circle_walk(times, np.array([centre_x, centre_y]), radius, speed,
                                        rng.uniform(0, 2 * np.pi), rng.choice([-1.0, 1.0]), gait_phases[person],
                                        scales[person], skeleton)
    for person, (start, stop) in enumerate(presence):
        walks[:start, person] = np.nan
        walks[stop:, person] = np.nan
    return walks


def _horizontal_unit(vectors: np.ndarray) -> np.ndarray:
    flat = vectors * np.array([1.0, 1.0, 0.0])
    return flat / np.linalg.norm(flat, axis=-1, keepdims=True)


def _foot(side: str, forward_metres: float, inward_metres: float, down_metres: float) -> Callable:
    """A foot point at fixed offsets from its ankle in the walking direction (told from the hips)."""
    sign = 1.0 if side == "left" else -1.0

    def point(joint: Callable[[str], np.ndarray]) -> np.ndarray:
        left = _horizontal_unit(joint("left_hip") - joint("right_hip"))
        forward = np.cross(left, UP)
        return (joint(f"{side}_ankle") + forward_metres * forward - sign * inward_metres * left
                - down_metres * UP)

    return point


# Layout joints that COCO-17 skeletons lack, made from the joints they have.
_DERIVED_JOINTS: dict[str, Callable[[Callable[[str], np.ndarray]], np.ndarray]] = {
    "neck": lambda joint: (joint("left_shoulder") + joint("right_shoulder")) / 2,
    "mid_hip": lambda joint: (joint("left_hip") + joint("right_hip")) / 2,
    "upper_neck": lambda joint: (joint("left_shoulder") + joint("right_shoulder") + joint("left_ear")
                                 + joint("right_ear")) / 4,
    "head_top": lambda joint: (joint("left_ear") + joint("right_ear")) / 2 + 0.12 * UP,
    **{f"{side}_heel": _foot(side, -0.05, 0.0, 0.06) for side in ("left", "right")},
    **{f"{side}_big_toe": _foot(side, 0.15, 0.02, 0.07) for side in ("left", "right")},
    **{f"{side}_small_toe": _foot(side, 0.13, -0.04, 0.07) for side in ("left", "right")},
}


def layout_joints(joints: np.ndarray, skeleton: Skeleton, names: Sequence[str]) -> np.ndarray:
    """(..., K, 3) world joints in the order of `names` (a keypoint layout's joints) from the skeleton's
    joints (..., J, 3); the neck, mid-hip, head top and feet a COCO-17 skeleton lacks are made from its
    shoulders, hips, ears and ankles."""
    def joint(name: str) -> np.ndarray:
        return joints[..., skeleton.index(name), :]

    return np.stack([joint(name) if name in skeleton.joint_names else _DERIVED_JOINTS[name](joint)
                     for name in names], axis=-2)


def _inside_image(pixels: np.ndarray, camera_points: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(...) whether each point is in front of the camera, within its field of view and in the image.
    The field-of-view bound keeps points far off-axis, where the distortion polynomial folds back,
    out of the image."""
    width, height = size
    depth = camera_points[..., 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        off_axis = np.linalg.norm(camera_points[..., :2], axis=-1) / depth
        return ((depth > 0.1) & (off_axis < 1.5) & (pixels[..., 0] >= 0) & (pixels[..., 0] <= width - 1)
                & (pixels[..., 1] >= 0) & (pixels[..., 1] <= height - 1))


def _false_person(rig: CameraGroup, camera: int, skeleton: Skeleton, names: Sequence[str],
                  rng: np.random.Generator) -> np.ndarray | None:
    """(K, 3) a partial, low-confidence person that is nobody: a body at a random place in the area,
    seen by this camera only, or None where it falls outside the image."""
    heading = rng.uniform(0, 2 * np.pi)
    forward = np.array([np.cos(heading), np.sin(heading), 0.0])
    rotation = np.stack([forward, np.cross(UP, forward), UP], axis=1)
    position = np.array([*rng.uniform(-2.0, 2.0, 2), 0.0])
    body = position + _body(rng.uniform(0, 2 * np.pi), rng.uniform(0.9, 1.1), skeleton) @ rotation.T
    world = layout_joints(body, skeleton, names)
    camera_model = rig[camera]
    pixels = camera_model.project(world)
    inside = _inside_image(pixels, camera_model.to_camera(world), camera_model.size)
    found = inside & (rng.random(len(names)) < 0.5)
    if found.sum() < 3:
        return None
    person = np.zeros((len(names), 3))
    person[found, :2] = pixels[found]
    person[found, 2] = rng.uniform(0.1, 0.5, int(found.sum()))
    return person


def view_people(truth: np.ndarray, skeleton: Skeleton, rig: CameraGroup, names: Sequence[str],
                noise: ViewNoise, rng: np.random.Generator) -> tuple[list[list[np.ndarray]], np.ndarray]:
    """Every camera's 2D people per frame, as a detector gives them, from the world joints truth (F, P, J, 3).

    Returns people[f][c] (P', K, 3) pixel x, y and confidence in the order of `names`, rows shuffled
    and a false person possibly among them, and visible (F, C, P) whether each true person is one of
    the rows (inside the image and not occluded).
    """
    num_frames, num_people = truth.shape[:2]
    world = layout_joints(truth, skeleton, names)  # (F, P, K, 3)
    pixels = rig.project(world)  # (C, F, P, K, 2)
    inside = np.stack([_inside_image(pixels[c], camera.to_camera(world), camera.size)
                       for c, camera in enumerate(rig)])  # (C, F, P, K)
    present = np.isfinite(truth).all(axis=(-1, -2))  # (F, P)
    low, high = noise.confidence
    people: list[list[np.ndarray]] = []
    visible = np.zeros((num_frames, len(rig), num_people), dtype=bool)
    for f in range(num_frames):
        frame_people = []
        for c in range(len(rig)):
            rows = []
            for p in range(num_people):
                in_view = present[f, p] and inside[c, f, p].mean() >= noise.min_inside
                if not in_view or rng.random() < noise.occlusion:
                    continue
                found = inside[c, f, p] & (rng.random(len(names)) >= noise.drop)
                person = np.zeros((len(names), 3))
                person[found, :2] = pixels[c, f, p, found] + rng.normal(0, noise.pixel_noise, (int(found.sum()), 2))
                person[found, 2] = rng.uniform(low, high, int(found.sum()))
                if noise.low_score > 0:  # drawn only then: the scenes without it keep their random stream
                    weak = found & (rng.random(len(names)) < noise.low_score)
                    person[weak, 2] = rng.uniform(*noise.low_confidence, int(weak.sum()))
                rows.append(person)
                visible[f, c, p] = True
            if rng.random() < noise.false_person:
                false_person = _false_person(rig, c, skeleton, names, rng)
                if false_person is not None:
                    rows.append(false_person)
            order = rng.permutation(len(rows))
            frame_people.append(np.stack([rows[i] for i in order]) if rows else np.zeros((0, len(names), 3)))
        people.append(frame_people)
    return people, visible


def full_frame_roi(size: tuple[int, int], heatmap_size: int) -> np.ndarray:
    """(2, 3) image -> heatmap affine of the whole image, letterboxed into a square heatmap (cell-centred)."""
    width, height = size
    return heatmap_affine(Roi(width / 2.0, height / 2.0, float(max(width, height))), heatmap_size, 0.5)


def _detector_faults(view: np.ndarray, size: tuple[int, int], noise: ViewNoise, rng: np.random.Generator) -> np.ndarray:
    """One view's 2D people (P, K, 3) with the peaks a real bottom-up detector adds, as extra rows
    (a map holds the maximum over rows, so rows need not be people): a duplicate of a found joint
    a few pixels off at half its score, and spurious peaks where nobody is."""
    rows = [view]
    found = view[..., 2] > 0
    duplicated = found & (rng.random(found.shape) < noise.duplicate) if noise.duplicate > 0 else np.zeros_like(found)
    if duplicated.any():
        copy = np.zeros_like(view)
        copy[duplicated, :2] = view[duplicated, :2] + rng.normal(0, noise.duplicate_offset, (int(duplicated.sum()), 2))
        copy[duplicated, 2] = 0.5 * view[duplicated, 2]
        rows.append(copy)
    counts = rng.poisson(noise.spurious, view.shape[1]) if noise.spurious > 0 else np.zeros(view.shape[1], int)
    for k in range(int(counts.max(initial=0))):
        spurious = np.zeros((1, view.shape[1], 3))
        joints = counts > k
        spurious[0, joints, 0] = rng.uniform(0, size[0] - 1, int(joints.sum()))
        spurious[0, joints, 1] = rng.uniform(0, size[1] - 1, int(joints.sum()))
        spurious[0, joints, 2] = rng.uniform(0.2, 0.6, int(joints.sum()))
        rows.append(spurious)
    return np.concatenate(rows)


def _bottom_up_heatmaps(people: list[list[np.ndarray]], rig: CameraGroup, heatmap_size: int, sigma: float,
                        noise: ViewNoise, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """heatmaps (F, C, K, H, H) float16 and rois (F, C, 2, 3) of full-frame maps holding every
    person, with the detector's duplicate and spurious peaks of `noise`; two people's same joints
    closer than a peak's width merge into one peak, as in a real detector's maps."""
    rois = np.stack([full_frame_roi(camera.size, heatmap_size) for camera in rig])  # (C, 2, 3)
    num_joints = people[0][0].shape[1]
    heatmaps = np.empty((len(people), len(rig), num_joints, heatmap_size, heatmap_size), np.float16)
    for f, frame_people in enumerate(people):
        for c, view in enumerate(frame_people):
            view = np.where(view[..., 2:3] > 0, view, np.nan) if len(view) else view
            faulty = _detector_faults(np.nan_to_num(view, nan=0.0), rig[c].size, noise, rng)
            heatmaps[f, c] = render_keypoint_heatmaps(np.where(faulty[..., 2:3] > 0, faulty, np.nan), rois[c],
                                                      heatmap_size, sigma)
    return heatmaps, np.broadcast_to(rois, (len(people), *rois.shape)).copy()


def make_multiperson_session(
    path: str | Path,
    num_frames: int = 12,
    num_people: int = 3,
    form: str = "keypoints",
    seed: int = 0,
    cameras: int = 5,
    layout: str = "coco17",
    fps: float = 30.0,
    image_size: tuple[int, int] = (640, 480),
    focal: float = 400.0,
    rig_radius: float = 5.0,
    heatmap_size: int = 96,
    heatmap_sigma: float = 1.5,
    noise: ViewNoise = ViewNoise(),
    min_separation: float = 0.5,
    pass_frame: int | None = None,
    present: Sequence[tuple[int, int]] | None = None,
) -> MultiPersonSession:
    """Write a session directory of `num_people` walking (`multiperson_walks`): calibration.toml (a ring
    of `cameras` looking at the area), session.toml, groundtruth.npz (joints3d (F, P, J, 3), NaN where
    absent, person_ids (P,), joint_names (J,)) and the 2D input in `form`:

    * "keypoints": pose/<camera>/<camera>_<frame:06d>.json in keypoint `layout` (a KEYPOINT_LAYOUTS name);
    * "heatmaps": heatmaps.zarr of full-frame bottom-up heatmaps of the coco17 joints, `heatmap_size`
      square, ROIs mapping the whole image (letterboxed) onto them.
    """
    if form not in FORMS:
        raise ValueError(f"form must be one of {', '.join(FORMS)}, got {form!r}")
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    skeleton = load_skeleton("coco17")
    truth = multiperson_walks(num_frames, num_people, fps, skeleton, seed, min_separation, pass_frame, present)
    rig = random_rig(cameras, radius=rig_radius, height=1.6, size=image_size, focal=focal, seed=seed,
                     target=(0.0, 0.0, 0.9))
    rng = np.random.default_rng([seed, 1])  # a stream apart from the walks' own (drawn from `seed`)
    names = KEYPOINT_LAYOUTS[resolve_layout(layout)] if form == "keypoints" else skeleton.joint_names
    people, visible = view_people(truth, skeleton, rig, names, noise, rng)
    save_calibration_toml(rig, path / "calibration.toml")
    if form == "keypoints":
        write_pose_folders(path / "pose", people, rig.names)
    else:
        heatmaps, rois = _bottom_up_heatmaps(people, rig, heatmap_size, heatmap_sigma, noise, rng)
        write_heatmap_store(path / "heatmaps.zarr", heatmaps, rois, list(skeleton.joint_names), rig.names)
    person_ids = np.arange(num_people, dtype=np.int64)
    np.savez(path / "groundtruth.npz", joints3d=truth.astype(np.float32), person_ids=person_ids,
             joint_names=np.array(skeleton.joint_names))
    heatmaps_line = 'heatmaps = "heatmaps.zarr"\n' if form == "heatmaps" else 'keypoints = "pose"\n'
    (path / "session.toml").write_text(
        f'session_id = "{path.name}"\nfps = {fps}\ncalibration = "calibration.toml"\n{heatmaps_line}'
        'groundtruth = "groundtruth.npz"\nskeleton = "coco17"\n'
    )
    return MultiPersonSession(path=path, truth=truth, person_ids=person_ids, rig=rig, visible=visible, form=form)

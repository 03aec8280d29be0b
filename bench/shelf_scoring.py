"""Scoring on the Shelf benchmark: PCP per actor and their average, as the published tables do, and
MPJPE of the matched predictions.

Ten parts per actor: the upper and lower arms and legs, the head (Shelf joints 12-13) and the
torso (mid-point of the hips to joint 12). A part is correct when the mean of its two end-point
errors is at most `alpha` (0.5) times its true length. PCP of an actor is the share of correct
parts over every part of every frame the actor is scored in (VoxelPose's evaluation code).

Two protocols decide which prediction an actor is held against in a frame:

* `nearest` (VoxelPose's code, the published tables): each actor takes the prediction with the
  smallest mean joint error, whether or not another actor took it too; frames without any
  prediction are skipped.
* `one_to_one`: predictions and the frame's true people (the unscored ones too, so that a
  prediction of a bystander is not given to an actor) are matched one to one by the Hungarian
  algorithm on the mean joint error; an actor left without a prediction scores every part wrong.

Poses are (14, 3) in Shelf joint order (`SHELF_JOINT_NAMES` of `bench.shelf_data`, its
15th joint, the mid-hip, is not scored), in metres; a prediction's NaN joints make their parts
wrong and are left out of its matching cost.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

NUM_SHELF_JOINTS = 14
SCORED_ACTORS: tuple[int, ...] = (0, 1, 2)
PROTOCOLS = ("nearest", "one_to_one")
# The nine limbs of VoxelPose's evaluation by Shelf joint indices; the torso, from the hips'
# mid-point, is the tenth part.
SHELF_LIMBS: tuple[tuple[int, int], ...] = (
    (0, 1), (1, 2), (3, 4), (4, 5), (6, 7), (7, 8), (9, 10), (10, 11), (12, 13),
)
SHELF_PART_NAMES: tuple[str, ...] = (
    "right_lower_leg", "right_upper_leg", "left_upper_leg", "left_lower_leg",
    "right_lower_arm", "right_upper_arm", "left_upper_arm", "left_lower_arm", "head", "torso",
)
# The 12 limb joints of Shelf (right ankle ... left wrist) by their coco17 index.
COCO17_TO_SHELF_LIMB_JOINTS = np.array([16, 14, 12, 11, 13, 15, 10, 8, 6, 5, 7, 9])
_NOSE, _LEFT_EAR, _RIGHT_EAR, _LEFT_SHOULDER, _RIGHT_SHOULDER = 0, 3, 4, 5, 6
# VoxelPose's head joints lean 3/4 on the nose and 1/4 on the ears.
_NOSE_WEIGHT = 0.75
# Shelf's z is up: the top of the head is found by stretching shoulders-to-nose vertically.
_HEAD_TOP_STRETCH = np.array([0.75, 0.75, 1.5])


def coco17_to_shelf(joints: np.ndarray) -> np.ndarray:
    """(..., 17, 3) coco17 poses -> (..., 14, 3) Shelf poses, as VoxelPose's evaluation maps them.

    The 12 limb joints are copied. With s the shoulders' mid-point, n the nose and e the ears'
    mid-point, the bottom of the head is 3/4 (s + n) / 2 + 1/4 (s + e) / 2, and the top of the head
    3/4 (s + (n - s) * (0.75, 0.75, 1.5)) + 1/4 (e + (e - (s + e) / 2)).
    """
    joints = np.asarray(joints, np.float64)
    if joints.shape[-2:] != (17, 3):
        raise ValueError(f"coco17 poses must be (..., 17, 3), got {joints.shape}")
    shoulders = (joints[..., _LEFT_SHOULDER, :] + joints[..., _RIGHT_SHOULDER, :]) / 2
    ears = (joints[..., _LEFT_EAR, :] + joints[..., _RIGHT_EAR, :]) / 2
    nose = joints[..., _NOSE, :]
    ears_bottom = (shoulders + ears) / 2
    ears_top = ears + (ears - ears_bottom)
    nose_bottom = (shoulders + nose) / 2
    nose_top = shoulders + (nose - shoulders) * _HEAD_TOP_STRETCH
    head_bottom = _NOSE_WEIGHT * nose_bottom + (1 - _NOSE_WEIGHT) * ears_bottom
    head_top = _NOSE_WEIGHT * nose_top + (1 - _NOSE_WEIGHT) * ears_top
    limbs = joints[..., COCO17_TO_SHELF_LIMB_JOINTS, :]
    return np.concatenate([limbs, head_bottom[..., None, :], head_top[..., None, :]], axis=-2)


def _part_ends(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 14, 3) -> the two ends (..., 10, 3) of each part: the nine limbs, then the torso."""
    hips = (poses[..., 2, :] + poses[..., 3, :]) / 2
    starts = np.concatenate([poses[..., [a for a, _ in SHELF_LIMBS], :], hips[..., None, :]], axis=-2)
    ends = np.concatenate([poses[..., [b for _, b in SHELF_LIMBS], :], poses[..., 12:13, :]], axis=-2)
    return starts, ends


def correct_parts(prediction: np.ndarray, truth: np.ndarray, alpha: float = 0.5) -> np.ndarray:
    """(..., 10) bool: each part of (..., 14, 3) `prediction` correct against `truth` (module doc)."""
    pred_start, pred_end = _part_ends(np.asarray(prediction, np.float64))
    true_start, true_end = _part_ends(np.asarray(truth, np.float64))
    error = (np.linalg.norm(pred_start - true_start, axis=-1) + np.linalg.norm(pred_end - true_end, axis=-1)) / 2
    length = np.linalg.norm(true_start - true_end, axis=-1)
    with np.errstate(invalid="ignore"):
        return error <= alpha * length


def mean_joint_errors(predictions: np.ndarray, truths: np.ndarray) -> np.ndarray:
    """(T, P) mean joint distance of (P, 14, 3) predictions to (T, 14, 3) truths, over the joints
    a prediction has (inf for a prediction with none)."""
    distances = np.linalg.norm(truths[:, None] - predictions[None], axis=-1)
    counts = np.isfinite(distances).sum(-1)
    totals = np.where(np.isfinite(distances), distances, 0.0).sum(-1)
    return np.where(counts > 0, totals / np.maximum(counts, 1), np.inf)


def match_actors(predictions: np.ndarray, truths: np.ndarray, protocol: str) -> np.ndarray:
    """(T,) the prediction index each true person is held against, -1 for none.

    predictions (P, 14, 3), truths (T, 14, 3); see the module doc for the protocols.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; expected one of {PROTOCOLS}")
    matched = np.full(len(truths), -1, dtype=np.int64)
    if len(predictions) == 0 or len(truths) == 0:
        return matched
    costs = mean_joint_errors(predictions, truths)
    if protocol == "nearest":
        return np.argmin(costs, axis=1)
    # The Hungarian solver needs finite costs; a prediction with no joint is matched last.
    finite = np.where(np.isfinite(costs), costs, np.finfo(np.float64).max / (costs.size + 1))
    rows, cols = linear_sum_assignment(finite)
    matched[rows] = cols
    return matched


@dataclass(frozen=True)
class ShelfScore:
    """One protocol's figures. PCP in percent; MPJPE in millimetres over matched actor-frames."""

    protocol: str
    actor_pcp: dict[int, float]
    average_pcp: float
    part_pcp: dict[str, float]
    mpjpe_mm: float
    actor_frames: dict[int, int]  # frames each actor was scored in


def _frame_poses(predictions: np.ndarray, frame: int) -> np.ndarray:
    poses = np.asarray(predictions, np.float64)
    if poses.size == 0:
        return np.empty((0, NUM_SHELF_JOINTS, 3))
    if poses.ndim != 3 or poses.shape[1:] != (NUM_SHELF_JOINTS, 3):
        raise ValueError(f"frame {frame}: predictions must be (P, 14, 3) in Shelf order, got {poses.shape}")
    return poses


def score_shelf(predictions: Sequence[np.ndarray], groundtruth: Sequence[dict[int, np.ndarray]],
                protocol: str = "nearest", actors: Sequence[int] = SCORED_ACTORS,
                alpha: float = 0.5) -> ShelfScore:
    """PCP per actor, their average, PCP per part and MPJPE under one protocol (module doc).

    predictions: per frame a (P, 14, 3) array in Shelf order, metres (P may be 0);
    groundtruth: per frame, person id -> (14 or 15, 3), as `read_shelf_groundtruth` gives it.
    """
    if len(predictions) != len(groundtruth):
        raise ValueError(f"{len(predictions)} frames of predictions for {len(groundtruth)} of ground truth")
    actors = tuple(actors)
    correct = {actor: np.zeros(len(SHELF_PART_NAMES)) for actor in actors}
    frames = dict.fromkeys(actors, 0)
    errors = []
    for frame, (poses, people) in enumerate(zip(predictions, groundtruth)):
        poses = _frame_poses(poses, frame)
        if protocol == "nearest" and len(poses) == 0:
            continue
        ids = list(people)
        truths = np.array([people[i][:NUM_SHELF_JOINTS] for i in ids]).reshape(-1, NUM_SHELF_JOINTS, 3)
        matched = match_actors(poses, truths, protocol)
        for row, person in enumerate(ids):
            if person not in correct:
                continue
            frames[person] += 1
            if matched[row] < 0:
                continue
            prediction = poses[matched[row]]
            correct[person] += correct_parts(prediction, truths[row], alpha)
            errors.append(np.linalg.norm(prediction - truths[row], axis=-1))
    scored = [actor for actor in actors if frames[actor] > 0]
    actor_pcp = {actor: 100.0 * float(correct[actor].mean() / frames[actor]) for actor in scored}
    total_frames = sum(frames.values())
    part_totals = sum(correct.values()) if total_frames else np.zeros(len(SHELF_PART_NAMES))
    part_pcp = {name: 100.0 * float(part_totals[n] / total_frames) if total_frames else float("nan")
                for n, name in enumerate(SHELF_PART_NAMES)}
    joint_errors = np.concatenate(errors) if errors else np.empty(0)
    mpjpe_mm = 1000.0 * float(np.nanmean(joint_errors)) if np.isfinite(joint_errors).any() else float("nan")
    return ShelfScore(
        protocol=protocol,
        actor_pcp=actor_pcp,
        average_pcp=float(np.mean(list(actor_pcp.values()))) if actor_pcp else float("nan"),
        part_pcp=part_pcp,
        mpjpe_mm=mpjpe_mm,
        actor_frames=frames,
    )


def score_shelf_protocols(predictions: Sequence[np.ndarray], groundtruth: Sequence[dict[int, np.ndarray]],
                          actors: Sequence[int] = SCORED_ACTORS, alpha: float = 0.5) -> dict[str, ShelfScore]:
    """`score_shelf` under every protocol, keyed by its name."""
    return {protocol: score_shelf(predictions, groundtruth, protocol, actors, alpha) for protocol in PROTOCOLS}

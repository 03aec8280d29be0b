"""Synthetic scenes for the identity model: each frame's 3D people as the association gives them
(noisy joints, some unknown, people in no particular order), with the true person of each, so
that who is who can be scored. World frame: Z up, metres; poses of the walking body of
`scenes.body_frame_pose`, scaled per person (so each has limb lengths of their own).

    truth = np.stack([straight_walk(60, (-1.5, 0, 0), (1.2, 0, 0)), ...], axis=1)   # (F, P, J, 3)
    frames, who = scene_detections(truth, seed=0)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from harvest_tasks.synthetic.scenes import body_frame_pose
from storage_schemas.skeleton import Skeleton, load_skeleton

GAIT_FREQUENCY = 0.9  # strides per second, as the other synthetic walks
UP = np.array([0.0, 0.0, 1.0])


def straight_walk(num_frames: int, start: Sequence[float], velocity: Sequence[float], fps: float = 30.0,
                  scale: float = 1.0, phase: float = 0.0, skeleton: Skeleton | None = None) -> np.ndarray:
    """(F, J, 3) a body of `scale` walking in a straight line from `start` at `velocity` (metres
    per second, on the ground); with no velocity it walks on the spot facing +x."""
    skeleton = skeleton or load_skeleton("coco17")
    velocity = np.asarray(velocity, dtype=np.float64)
    heading = np.arctan2(velocity[1], velocity[0]) if np.linalg.norm(velocity[:2]) > 0 else 0.0
    forward = np.array([np.cos(heading), np.sin(heading), 0.0])
    rotation = np.stack([forward, np.cross(UP, forward), UP], axis=1)  # body x forward, y left, z up
    times = np.arange(num_frames) / fps
    return np.stack([scale * body_frame_pose(phase + 2 * np.pi * GAIT_FREQUENCY * t, skeleton) @ rotation.T
                     + np.asarray(start, dtype=np.float64) + t * velocity for t in times])


def absent(walk: np.ndarray, frames: slice) -> np.ndarray:
    """A copy of walk (F, J, 3) with the person gone (NaN) in `frames`."""
    walk = walk.copy()
    walk[frames] = np.nan
    return walk


def scene_detections(truth: np.ndarray, seed: int = 0, noise: float = 0.01,
                     drop: float = 0.05) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Each frame's detections of the people of truth (F, P, J, 3), NaN where a person is absent:
    every joint off by `noise` (metres, standard deviation per axis), a share `drop` of them
    unknown, the people in a random order. -> per frame the poses (P_f, J, 3) and the true person
    of each (P_f,)."""
    rng = np.random.default_rng(seed)
    frames, who = [], []
    for f in range(len(truth)):
        present = np.flatnonzero(np.isfinite(truth[f]).all(-1).any(-1))
        order = rng.permutation(present)
        poses = truth[f, order] + rng.normal(0.0, noise, truth[f, order].shape)
        poses[rng.random(poses.shape[:2]) < drop] = np.nan
        frames.append(poses)
        who.append(order.astype(np.int64))
    return frames, who


def with_double(frames: list[np.ndarray], who: list[np.ndarray], person: int, during: range, seed: int = 0,
                offset: float = 0.03) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The detections with `person` seen twice in the frames `during`, as a wrong cross-view
    association makes them: a second pose of theirs, every joint `offset` off (metres, standard
    deviation per axis), some joints unknown. The double's true person is `person` too."""
    rng = np.random.default_rng(seed)
    frames, who = list(frames), list(who)
    for f in during:
        rows = np.flatnonzero(who[f] == person)
        if not len(rows):
            continue
        double = frames[f][rows[0]] + rng.normal(0.0, offset, frames[f][rows[0]].shape)
        double[rng.random(len(double)) < 0.2] = np.nan
        frames[f] = np.concatenate([frames[f], double[None]])
        who[f] = np.append(who[f], person)
    return frames, who


def with_ghost(frames: list[np.ndarray], who: list[np.ndarray], pose: np.ndarray, during: range,
               seed: int = 0) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The detections with a false person `pose` (J, 3), nobody (true person -1), standing still
    in the frames `during` (a wrong association that lasts a moment)."""
    rng = np.random.default_rng(seed)
    frames, who = list(frames), list(who)
    for f in during:
        frames[f] = np.concatenate([frames[f], (pose + rng.normal(0.0, 0.01, pose.shape))[None]])
        who[f] = np.append(who[f], -1)
    return frames, who

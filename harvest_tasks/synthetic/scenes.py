"""Synthetic sessions with known 3D ground truth: a parametric walking body seen by a random rig,
with heatmaps that fail the way real detectors do (jitter, outliers, left/right swaps, misses,
second peaks). World frame: Z up, metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

from harvest_tasks.fusion.peaks import apply_affine
from storage_schemas.skeleton import Skeleton, load_skeleton

# Subject proportions (metres) in the body frame: x forward, y left, z up.
THIGH, SHIN, UPPER_ARM, FOREARM = 0.45, 0.42, 0.30, 0.26
HIP_HALF_WIDTH, HIP_HEIGHT = 0.125, 0.95
# Rigid offsets in the body frame: the torso and head do not deform, so their limb lengths are constant.
SHOULDER_FROM_HIP = np.array([0.03, 0.055, 0.52])
NOSE_FROM_LEFT_SHOULDER = np.array([0.10, -0.18, 0.22])
EYE_FROM_NOSE = np.array([-0.02, 0.035, 0.03])
EAR_FROM_EYE = np.array([-0.07, 0.045, -0.01])


@dataclass(frozen=True)
class DetectorFailures:
    """Per (frame, camera, joint) probabilities of the ways a 2D detector goes wrong."""

    jitter_px: float = 0.6  # heatmap pixels, always present
    outlier: float = 0.06  # the peak lands somewhere random
    swap: float = 0.06  # per (frame, camera, left/right pair): the two joints trade places
    miss: float = 0.06  # almost no response
    second_peak: float = 0.12  # an extra, weaker peak elsewhere
    noise_floor: float = 0.01
    sigma_px: float = 1.5


def _limb(direction_forward: float, direction_up: float, length: float) -> np.ndarray:
    return length * np.array([direction_forward, 0.0, direction_up])


def body_frame_pose(phase: float, skeleton: Skeleton) -> np.ndarray:
    """(J, 3) joints of the walking body at gait `phase` (radians), body frame, pelvis under origin."""
    joints: dict[str, np.ndarray] = {}
    for side, sign, offset in (("left", 1.0, 0.0), ("right", -1.0, np.pi)):
        hip = np.array([0.0, sign * HIP_HALF_WIDTH, HIP_HEIGHT + 0.02 * np.cos(2 * phase)])
        thigh_angle = 0.4 * np.sin(phase + offset)
        knee_flex = 0.35 * (1 + np.sin(phase + offset + np.pi / 2))
        knee = hip + _limb(np.sin(thigh_angle), -np.cos(thigh_angle), THIGH)
        ankle = knee + _limb(np.sin(thigh_angle - knee_flex), -np.cos(thigh_angle - knee_flex), SHIN)
        shoulder = hip + SHOULDER_FROM_HIP * np.array([1.0, sign, 1.0])
        arm_angle = -0.35 * np.sin(phase + offset)
        elbow_flex = 0.3 + 0.2 * np.sin(phase + offset)
        elbow = shoulder + _limb(np.sin(arm_angle), -np.cos(arm_angle), UPPER_ARM)
        wrist = elbow + _limb(np.sin(arm_angle + elbow_flex), -np.cos(arm_angle + elbow_flex), FOREARM)
        joints.update({f"{side}_hip": hip, f"{side}_knee": knee, f"{side}_ankle": ankle,
                       f"{side}_shoulder": shoulder, f"{side}_elbow": elbow, f"{side}_wrist": wrist})
    nose = joints["left_shoulder"] + NOSE_FROM_LEFT_SHOULDER
    joints["nose"] = nose
    for side, sign in (("left", 1.0), ("right", -1.0)):
        eye = nose + EYE_FROM_NOSE * np.array([1.0, sign, 1.0])
        joints[f"{side}_eye"] = eye
        joints[f"{side}_ear"] = eye + EAR_FROM_EYE * np.array([1.0, sign, 1.0])
    return np.stack([joints[name] for name in skeleton.joint_names])


def walking_sequence(num_frames: int, fps: float, skeleton: Skeleton, radius: float = 1.0,
                     speed: float = 1.0, seed: int = 0) -> np.ndarray:
    """(F, J, 3) world joints of a subject walking round a circle of `radius` about the origin."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(0, 2 * np.pi)
    times = np.arange(num_frames) / fps
    poses = np.empty((num_frames, skeleton.num_joints, 3))
    for f, t in enumerate(times):
        angle = start + speed * t / radius
        position = radius * np.array([np.cos(angle), np.sin(angle), 0.0])
        forward = np.array([-np.sin(angle), np.cos(angle), 0.0])
        left = np.array([-forward[1], forward[0], 0.0])
        body = body_frame_pose(phase=2 * np.pi * 0.9 * t, skeleton=skeleton)
        rotation = np.stack([forward, left, np.array([0.0, 0.0, 1.0])], axis=1)
        poses[f] = position + body @ rotation.T
    return poses


def person_roi(pixels: np.ndarray, heatmap_size: int, margin: float = 0.25) -> np.ndarray:
    """2x3 affine mapping image pixels to a square heatmap crop around `pixels` (J, 2)."""
    lo, hi = np.nanmin(pixels, axis=0), np.nanmax(pixels, axis=0)
    centre = (lo + hi) / 2
    side = max(float(np.max(hi - lo)) * (1 + 2 * margin), 1.0)
    scale = heatmap_size / side
    # u = (x - left edge) * scale - 0.5 puts pixel centres at integers on both sides.
    offset = -(centre - side / 2) * scale - 0.5
    return np.array([[scale, 0.0, offset[0]], [0.0, scale, offset[1]]])


def render_heatmaps(
    heatmap_coords: np.ndarray, size: int, skeleton: Skeleton, failures: DetectorFailures,
    rng: np.random.Generator,
) -> np.ndarray:
    """(J, size, size) detector-like heatmaps for true joint positions `heatmap_coords` (J, 2)."""
    num_joints = len(heatmap_coords)
    centres = heatmap_coords + rng.normal(0, failures.jitter_px, heatmap_coords.shape)
    for left, right in skeleton.symmetric_pairs:
        if rng.random() < failures.swap:
            i, j = skeleton.index(left), skeleton.index(right)
            centres[[i, j]] = centres[[j, i]]
    amplitude = rng.uniform(0.7, 0.95, num_joints)
    outliers = rng.random(num_joints) < failures.outlier
    centres[outliers] = rng.uniform(0, size - 1, (int(outliers.sum()), 2))
    amplitude[rng.random(num_joints) < failures.miss] = 0.05
    grid_v, grid_u = np.mgrid[0:size, 0:size]

    def blob(centre: np.ndarray) -> np.ndarray:
        d2 = (grid_u - centre[0]) ** 2 + (grid_v - centre[1]) ** 2
        return np.exp(-d2 / (2 * failures.sigma_px**2))

    maps = rng.uniform(0, failures.noise_floor, (num_joints, size, size))
    for j in range(num_joints):
        maps[j] = np.maximum(maps[j], amplitude[j] * blob(centres[j]))
        if rng.random() < failures.second_peak:
            maps[j] = np.maximum(maps[j], rng.uniform(0.3, 0.6) * blob(rng.uniform(0, size - 1, 2)))
    return maps


@dataclass(frozen=True)
class SyntheticSession:
    path: Path
    joints3d: np.ndarray  # (F, J, 3)
    camera_names: list[str]


def make_synthetic_session(
    path: str | Path,
    num_frames: int = 24,
    num_cameras: int = 4,
    heatmap_size: int = 64,
    fps: float = 30.0,
    failures: DetectorFailures = DetectorFailures(),
    seed: int = 0,
) -> SyntheticSession:
    """Write a session directory: calibration.toml, heatmaps.zarr, groundtruth.npz, session.toml."""
    from harvest_tasks.geometry.camera import random_rig
    from harvest_tasks.session.calibration import save_calibration_toml

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    skeleton = load_skeleton("coco17")
    rng = np.random.default_rng(seed)
    rig = random_rig(num_cameras, radius=4.5, height=1.6, seed=seed, target=(0.0, 0.0, 0.9))
    joints3d = walking_sequence(num_frames, fps, skeleton, seed=seed)
    heatmaps = np.empty((num_frames, num_cameras, skeleton.num_joints, heatmap_size, heatmap_size), np.float16)
    rois = np.empty((num_frames, num_cameras, 2, 3))
    pixels = rig.project(joints3d)  # (C, F, J, 2)
    for f in range(num_frames):
        for c in range(num_cameras):
            roi = person_roi(pixels[c, f] + rng.normal(0, 5.0, 2), heatmap_size)
            rois[f, c] = roi
            heatmaps[f, c] = render_heatmaps(apply_affine(roi, pixels[c, f]), heatmap_size, skeleton, failures, rng)
    save_calibration_toml(rig, path / "calibration.toml")
    write_heatmap_store(path / "heatmaps.zarr", heatmaps, rois, list(skeleton.joint_names), rig.names)
    np.savez(path / "groundtruth.npz", joints3d=joints3d.astype(np.float32), joint_names=np.array(skeleton.joint_names))
    (path / "session.toml").write_text(
        f'session_id = "{path.name}"\nfps = {fps}\ncalibration = "calibration.toml"\nheatmaps = "heatmaps.zarr"\n'
        'groundtruth = "groundtruth.npz"\nskeleton = "coco17"\n'
    )
    return SyntheticSession(path=path, joints3d=joints3d, camera_names=rig.names)


def write_heatmap_store(path: Path, heatmaps: np.ndarray, rois: np.ndarray, joint_names: list[str],
                        camera_names: list[str]) -> None:
    """A session's own heatmaps.zarr (docs/formats.md, Heatmap convention)."""
    group = zarr.open_group(str(path), mode="w")
    group.create_array("heatmaps", data=heatmaps, chunks=(8, *heatmaps.shape[1:]))
    group.create_array("rois", data=rois)
    group.attrs.update({"joint_names": joint_names, "camera_names": camera_names})

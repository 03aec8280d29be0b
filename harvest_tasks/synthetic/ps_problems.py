"""Synthetic PS problems for tests and benchmarks: a plausible COCO-17 pose and peaked unaries.

Unaries mimic volumetric fusion: a Gaussian blob around each (slightly mis-detected) joint, an
optional weaker second peak elsewhere (a distractor, e.g. the other side's joint) and a noise floor.
"""

from __future__ import annotations

import math

import torch

# Same tree as storage_schemas/skeletons/coco17.toml (root: left_hip).
COCO17_PARENTS = (5, 0, 0, 1, 2, 11, 12, 5, 6, 7, 8, -1, 11, 11, 12, 13, 14)

# A standing person in millimetres, [x, y, z] with z up, origin between the hips.
_COCO17_STANDING_MM = (
    (0.0, -90.0, 1560.0),  # nose
    (-32.0, -70.0, 1590.0),  # left_eye
    (32.0, -70.0, 1590.0),  # right_eye
    (-75.0, -10.0, 1570.0),  # left_ear
    (75.0, -10.0, 1570.0),  # right_ear
    (-190.0, 0.0, 1400.0),  # left_shoulder
    (190.0, 0.0, 1400.0),  # right_shoulder
    (-250.0, 20.0, 1120.0),  # left_elbow
    (250.0, 20.0, 1120.0),  # right_elbow
    (-270.0, -60.0, 880.0),  # left_wrist
    (270.0, -60.0, 880.0),  # right_wrist
    (-100.0, 0.0, 950.0),  # left_hip
    (100.0, 0.0, 950.0),  # right_hip
    (-110.0, -20.0, 520.0),  # left_knee
    (110.0, -20.0, 520.0),  # right_knee
    (-120.0, 30.0, 90.0),  # left_ankle
    (120.0, 30.0, 90.0),  # right_ankle
)


def random_rotation(generator: torch.Generator, max_tilt_rad: float = 0.15) -> torch.Tensor:
    """(3, 3) float64: any heading about z, then a small tilt about x and y."""
    heading, tilt_x, tilt_y = torch.rand(3, generator=generator, dtype=torch.float64).tolist()
    heading, tilt_x, tilt_y = 2 * math.pi * heading, max_tilt_rad * (2 * tilt_x - 1), max_tilt_rad * (2 * tilt_y - 1)

    def about(axis: int, angle: float) -> torch.Tensor:
        c, s = math.cos(angle), math.sin(angle)
        i, j = [a for a in range(3) if a != axis]
        rotation = torch.eye(3, dtype=torch.float64)
        rotation[i, i], rotation[i, j], rotation[j, i], rotation[j, j] = c, -s, s, c
        return rotation

    return about(1, tilt_y) @ about(0, tilt_x) @ about(2, heading)


def coco17_pose_voxels(
    generator: torch.Generator, grid_size: int = 64, voxel_size_mm: float = 35.0, jitter_mm: float = 30.0
) -> torch.Tensor:
    """(17, 3) float64 joint positions in voxel index units: the standing pose, randomly rotated,
    jittered per joint, centred in the grid (continuous positions, not on voxel centres)."""
    pose = torch.tensor(_COCO17_STANDING_MM, dtype=torch.float64)
    pose = pose + jitter_mm * torch.randn(pose.shape, generator=generator, dtype=torch.float64)
    pose = (pose - pose.mean(dim=0)) @ random_rotation(generator).T
    shift = (torch.rand(3, generator=generator, dtype=torch.float64) - 0.5) * 4.0
    return pose / voxel_size_mm + (grid_size - 1) / 2 + shift


def limb_lengths_from_pose(positions: torch.Tensor, parents: tuple[int, ...]) -> torch.Tensor:
    """(J,) float64 distance to the parent (0 for the root), in the positions' units."""
    lengths = torch.zeros(len(parents), dtype=torch.float64)
    for joint, parent in enumerate(parents):
        if parent != -1:
            lengths[joint] = torch.linalg.vector_norm(positions[joint] - positions[parent])
    return lengths


def gaussian_blob(grid_size: int, centre: torch.Tensor, sigma: float) -> torch.Tensor:
    """(G, G, G) float64 exp(-||s - centre||^2 / (2 sigma^2)) at voxel centres, separably."""
    axis = torch.arange(grid_size, dtype=torch.float64)
    gx, gy, gz = (torch.exp(-((axis - c) ** 2) / (2 * sigma**2)) for c in centre.tolist())
    return gx[:, None, None] * gy[None, :, None] * gz[None, None, :]


def peaked_unaries(
    positions: torch.Tensor,
    grid_size: int,
    generator: torch.Generator,
    sigma: float = 1.5,
    detection_noise: float = 0.5,
    second_peak_height: float = 0.2,
    second_peak_distance: float = 8.0,
    noise_floor: float = 1e-4,
) -> torch.Tensor:
    """(J, G, G, G) float64 unaries with max 1 around `positions` (J, 3) in voxel units.

    Each joint: a blob of `sigma` voxels at its position plus N(0, detection_noise) voxels, a blob
    of height `second_peak_height` at a random direction `second_peak_distance` away, and a floor
    uniform in [0.5, 1.5] * noise_floor.
    """
    unaries = []
    for position in positions:
        centre = position + detection_noise * torch.randn(3, generator=generator, dtype=torch.float64)
        unary = gaussian_blob(grid_size, centre, sigma)
        if second_peak_height > 0:
            direction = torch.randn(3, generator=generator, dtype=torch.float64)
            direction = direction / torch.linalg.vector_norm(direction)
            unary = unary + second_peak_height * gaussian_blob(grid_size, centre + second_peak_distance * direction, sigma)
        if noise_floor > 0:
            unary = unary + noise_floor * (0.5 + torch.rand(unary.shape, generator=generator, dtype=torch.float64))
        unaries.append(unary / unary.max())
    return torch.stack(unaries)

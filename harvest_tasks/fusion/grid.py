"""The voxel cube: a cube (centre xyz, side) cut into G^3 voxels, index order [x, y, z]."""

from __future__ import annotations

import torch


def voxel_size(cube: torch.Tensor, grid_size: int) -> torch.Tensor:
    """cube (..., 4) -> (...) edge of one voxel in world units."""
    return cube[..., 3] / grid_size


def grid_origin(cube: torch.Tensor, grid_size: int) -> torch.Tensor:
    """cube (..., 4) -> (..., 3) world position of the centre of voxel [0, 0, 0]."""
    return cube[..., :3] - cube[..., 3:4] / 2 + voxel_size(cube, grid_size)[..., None] / 2


def voxel_centres(cube: torch.Tensor, grid_size: int) -> torch.Tensor:
    """cube (..., 4) -> (..., G, G, G, 3) world positions of every voxel centre."""
    steps = torch.arange(grid_size, dtype=cube.dtype, device=cube.device)
    index = torch.stack(torch.meshgrid(steps, steps, steps, indexing="ij"), dim=-1)
    size = voxel_size(cube, grid_size)[..., None, None, None, None]
    return grid_origin(cube, grid_size)[..., None, None, None, :] + index * size

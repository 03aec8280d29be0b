"""Unaries of the pictorial-structures model: every voxel centre projected into every view
(through the lens distortion and the ROI affine), heatmaps sampled bilinearly, views combined as a
sum of floored logs (docs/method.md, Unaries).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from harvest_tasks.fusion.grid import voxel_centres
from harvest_tasks.fusion.temporal_prior import TemporalPrior
from harvest_tasks.geometry.camera import CameraGroup, CameraTensors
from harvest_tasks.geometry.distortion import distort_normalized, normalized_to_pixels


@dataclass(frozen=True)
class FusionCamera:
    """A camera's parameters as tensors on the compute device, plus the edge of its valid field."""

    params: CameraTensors
    max_normalized_radius: float  # beyond it the distortion polynomial folds back: not in view


def fusion_cameras(group: CameraGroup, device: torch.device, dtype: torch.dtype = torch.float32) -> list[FusionCamera]:
    """FusionCameras for every camera of a group, in its order."""
    out = []
    for camera in group.cameras:
        width, height = camera.size
        corners = np.array([[0.0, 0.0], [width, 0.0], [0.0, height], [width, height]])
        normalized = (corners - camera.matrix[:2, 2]) / np.diag(camera.matrix)[:2]
        out.append(FusionCamera(camera.as_tensors(device, dtype), 1.5 * float(np.linalg.norm(normalized, axis=1).max())))
    return out


def heatmap_coordinates(points: torch.Tensor, roi: torch.Tensor, camera: FusionCamera) -> tuple[torch.Tensor, torch.Tensor]:
    """World points (..., N, 3) -> heatmap (u, v) (..., N, 2) and a visibility mask (..., N),
    through the ROI affine roi (..., 2, 3) of the same leading (batch) shape, or (2, 3).

    Not visible: behind the camera, or so far off-axis that the distortion polynomial no longer
    describes the lens (it folds back and would put the point inside the image).
    """
    params = camera.params
    # Coordinate-major, (..., 3, N): R x + t is one matrix product rather than N products of 3x3
    # by 3x1, and the lens model's elementwise maths runs on contiguous rows of x and y (a fine
    # pass projects some 60 000 voxels a view: 13.6 ms a view point-major, measured).
    in_camera = params.rotation_matrix @ points.transpose(-1, -2) + params.translation[:, None]
    depth = in_camera[..., 2, :]
    ideal = in_camera[..., :2, :] / depth.clamp(min=1e-9).unsqueeze(-2)
    pixels = normalized_to_pixels(distort_normalized(ideal, params.distortions, dim=-2), params.matrix, dim=-2)
    x, y = ideal.unbind(-2)
    visible = (depth > 0) & (x * x + y * y < camera.max_normalized_radius ** 2)
    return (roi[..., :2] @ pixels + roi[..., 2:3]).transpose(-1, -2), visible


def _sample(maps: torch.Tensor, uv: torch.Tensor, mode: str) -> torch.Tensor:
    """maps (J, H, W) at heatmap coordinates uv (N, 2) -> (J, N), or a batch: maps (B, J, H, W)
    at uv (B, N, 2) -> (B, J, N); zero outside the map."""
    height, width = maps.shape[-2:]
    # align_corners=True puts pixel centres at integers, the heatmap convention.
    grid = torch.stack([2 * uv[..., 0] / (width - 1) - 1, 2 * uv[..., 1] / (height - 1) - 1], dim=-1)
    if maps.dim() == 3:
        return F.grid_sample(maps[None], grid[None, None], mode=mode, padding_mode="zeros", align_corners=True)[0, :, 0]
    return F.grid_sample(maps, grid[:, None], mode=mode, padding_mode="zeros", align_corners=True)[:, :, 0]


def view_log_likelihood(
    heatmaps: torch.Tensor, roi: torch.Tensor, camera: FusionCamera, points: torch.Tensor, log_floor: float
) -> torch.Tensor:
    """One view's floored log heatmap value at world points.

    heatmaps (J, H, W) non-negative, roi (2, 3) image->heatmap affine, points (N, 3) world.
    Returns (J, N); or a batch of frames: (B, J, H, W), (B, 2, 3), (B, N, 3) -> (B, J, N). Points
    the view cannot see, or outside its crop, get the floor: the view says nothing about them and
    must not veto them.
    """
    uv, visible = heatmap_coordinates(points, roi, camera)
    log_value = torch.log(_sample(heatmaps, uv, "bilinear").clamp(min=1e-30)).clamp(min=log_floor)
    return torch.where(visible.unsqueeze(-2), log_value, torch.full_like(log_value, log_floor))


def owned_view_log_likelihood(
    heatmaps: torch.Tensor, roi: torch.Tensor, camera: FusionCamera, points: torch.Tensor, owner: torch.Tensor,
    log_floor: float,
) -> torch.Tensor:
    """view_log_likelihood of each point for its own joint only: points (N, 3), owner (N,) -> (N,).

    The heatmaps are stacked as a volume with the joint as depth and sampled trilinearly at
    integer depth, which is exactly bilinear in the owner's channel, in one call for all joints.
    """
    num_joints, height, width = heatmaps.shape
    uv, visible = heatmap_coordinates(points, roi, camera)
    depth = 2 * owner.to(uv.dtype) / max(num_joints - 1, 1) - 1
    grid = torch.stack([2 * uv[:, 0] / (width - 1) - 1, 2 * uv[:, 1] / (height - 1) - 1, depth], dim=-1)
    sampled = F.grid_sample(heatmaps[None, None], grid[None, None, None], mode="bilinear", padding_mode="zeros",
                            align_corners=True)[0, 0, 0, 0]
    log_value = torch.log(sampled.clamp(min=1e-30)).clamp(min=log_floor)
    return torch.where(visible, log_value, torch.full_like(log_value, log_floor))


def _check(heatmaps: torch.Tensor) -> None:
    if not torch.isfinite(heatmaps).all():
        raise ValueError("heatmaps contain NaN or infinite values")


def _views_with_evidence(heatmaps: torch.Tensor) -> list[int]:
    """The views of heatmaps (C, J, H, W), or a batch (B, C, J, H, W), with a positive value in some
    map (of some frame). A blank view (a person not seen there) is the floor at every voxel, a
    constant added without sampling it."""
    per_view = heatmaps.amax(dim=(-1, -2, -3))
    if per_view.dim() > 1:
        per_view = per_view.amax(dim=0)
    return [int(v) for v in torch.nonzero(per_view > 0).flatten()]


def log_unaries(
    heatmaps: torch.Tensor, rois: torch.Tensor, cameras: list[FusionCamera], cube: torch.Tensor, grid_size: int,
    log_floor: float, prior: TemporalPrior | None = None,
) -> torch.Tensor:
    """Data log-likelihood of every joint at every voxel: sum over views of floored log heatmaps,
    plus the log temporal prior where one is given.

    heatmaps (C, J, H, W), rois (C, 2, 3), cube (4,) centre + side. Returns (J, G, G, G). A batch
    of frames in one call: (B, C, J, H, W), (B, C, 2, 3), (B, 4) (and a prior of (B, J, 3)
    predictions) -> (B, J, G, G, G).
    """
    _check(heatmaps)
    points = voxel_centres(cube, grid_size).flatten(-4, -2)  # (N, 3) or (B, N, 3)
    seen = _views_with_evidence(heatmaps)
    total = torch.full((*heatmaps.shape[:-4], heatmaps.shape[-3], points.shape[-2]),
                       (len(cameras) - len(seen)) * log_floor, dtype=heatmaps.dtype, device=heatmaps.device)
    for view in seen:
        total += view_log_likelihood(heatmaps.select(-4, view), rois.select(-3, view), cameras[view], points, log_floor)
    if prior is not None:
        total += prior.per_joint(points)
    return total.unflatten(-1, (grid_size, grid_size, grid_size))


def _grid_points(cube: torch.Tensor, grid_size: int, indices: torch.Tensor) -> torch.Tensor:
    """World centres (N, 3) of voxels at integer grid indices (N, 3)."""
    size = cube[3] / grid_size
    return cube[:3] - cube[3] / 2 + size * (indices.to(cube.dtype) + 0.5)


def coarse_log_unaries(
    heatmaps: torch.Tensor, rois: torch.Tensor, cameras: list[FusionCamera], cube: torch.Tensor, grid_size: int,
    log_floor: float, stride: int, prior: TemporalPrior | None = None,
) -> torch.Tensor:
    """Log unaries at one voxel per cell of stride^3 voxels (the cell's voxel nearest its centre).

    Returns (J, G/stride, G/stride, G/stride). A guide to where the fine grid matters, so it samples
    log-heatmaps (cheaper than the logs of samples); the difference is far below a cell's effect.
    """
    _check(heatmaps)
    num_views, num_joints = heatmaps.shape[:2]
    device = heatmaps.device
    cells = grid_size // stride
    axis = torch.arange(cells, device=device)
    cell_index = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), dim=-1).reshape(-1, 3)
    points = _grid_points(cube, grid_size, cell_index * stride + stride // 2)
    log_maps = torch.log(heatmaps.clamp(min=1e-30)).clamp(min=log_floor) - log_floor
    values = torch.full((num_joints, len(points)), num_views * log_floor, dtype=heatmaps.dtype, device=device)
    for v in _views_with_evidence(heatmaps):
        uv, visible = heatmap_coordinates(points, rois[v], cameras[v])
        # A point behind the camera projects to NaN: masked by where, not by a product (NaN * 0 is NaN).
        values += torch.where(visible[None], _sample(log_maps[v], uv, "bilinear"), 0)
    if prior is not None:
        values += prior.per_joint(points)
    return values.reshape(num_joints, cells, cells, cells)


def unaries_in_cells(
    heatmaps: torch.Tensor, rois: torch.Tensor, cameras: list[FusionCamera], cube: torch.Tensor, grid_size: int,
    log_floor: float, cells: torch.Tensor, prior: TemporalPrior | None = None,
) -> torch.Tensor:
    """`unaries_from_log(log_unaries(...))` evaluated only in the cells marked in `cells`
    (J, G/s, G/s, G/s) bool, one cell being s^3 voxels. Returns (J, G, G, G), 0 elsewhere; each
    joint's maximum over its evaluated voxels is 1."""
    _check(heatmaps)
    num_joints = heatmaps.shape[1]
    stride = grid_size // cells.shape[-1]
    device = heatmaps.device
    kept = torch.nonzero(cells)  # (M, 4): joint, cell x, y, z
    offsets = torch.stack(torch.meshgrid(*[torch.arange(stride, device=device)] * 3, indexing="ij"), dim=-1).reshape(-1, 3)
    indices = (kept[:, None, 1:] * stride + offsets[None]).reshape(-1, 3)
    owner = kept[:, 0].repeat_interleave(len(offsets))
    points = _grid_points(cube, grid_size, indices)
    seen = _views_with_evidence(heatmaps)
    values = torch.full((len(points),), (len(cameras) - len(seen)) * log_floor, dtype=heatmaps.dtype, device=device)
    for v in seen:
        values += owned_view_log_likelihood(heatmaps[v], rois[v], cameras[v], points, owner, log_floor)
    if prior is not None:
        values += prior.owned(points, owner)
    peak = torch.full((num_joints,), -torch.inf, dtype=values.dtype, device=device).scatter_reduce(
        0, owner, values, reduce="amax")
    unaries = torch.zeros((num_joints, grid_size, grid_size, grid_size), dtype=heatmaps.dtype, device=device)
    unaries[owner, indices[:, 0], indices[:, 1], indices[:, 2]] = torch.exp(values - peak[owner])
    return unaries


def unaries_from_log(log_unary: torch.Tensor) -> torch.Tensor:
    """(..., J, G, G, G) log-likelihoods -> likelihoods scaled so each joint's maximum is 1 (0 at -inf)."""
    peak = log_unary.flatten(-3).amax(dim=-1)
    return torch.exp(log_unary - peak[..., None, None, None])

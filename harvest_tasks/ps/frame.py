"""One frame from heatmaps to joint marginals: unaries on the frame's cube, exact PS, moments.

Pure maths over tensors; the PS stage and the limb-length estimation both call it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from harvest_tasks.fusion.grid import grid_origin, voxel_size
from harvest_tasks.fusion.unaries import (
    FusionCamera,
    coarse_log_unaries,
    log_unaries,
    unaries_from_log,
    unaries_in_cells,
)
from harvest_tasks.fusion.temporal_prior import TemporalPrior
from harvest_tasks.ps import (
    Window,
    ZeroPosteriorError,
    tree_marginal_windows,
    tree_marginals,
    window_moments,
    windows_to_dense,
)
from storage_schemas.configs import FusionConfig, PSConfig


@dataclass
class FrameMarginals:
    mean: np.ndarray  # (J, 3) world
    covariance: np.ndarray  # (J, 3, 3) world units squared
    window: np.ndarray  # (J, W, W, W) marginal probabilities in a window of the grid
    window_origin: np.ndarray  # (J, 3) grid index of the window's first voxel
    window_mass: np.ndarray  # (J,) share of each marginal's mass inside its window

    @property
    def empty(self) -> np.ndarray:
        """(J,) bool: joints without a pose (no evidence, or no possible pose in the frame)."""
        return ~np.isfinite(self.mean).all(axis=-1)

    @classmethod
    def empty_frame(cls, num_joints: int, window: int) -> "FrameMarginals":
        """Every joint empty: NaN mean and covariance, a zero window (mass 0) at the grid origin."""
        return cls(mean=np.full((num_joints, 3), np.nan), covariance=np.full((num_joints, 3, 3), np.nan),
                   window=np.zeros((num_joints, window, window, window), np.float32),
                   window_origin=np.zeros((num_joints, 3), int), window_mass=np.zeros(num_joints, np.float32))

    def without(self, joints: np.ndarray) -> "FrameMarginals":
        """A copy with the joints of the (J,) bool mask `joints` empty."""
        out = FrameMarginals(self.mean.copy(), self.covariance.copy(), self.window.copy(), self.window_origin.copy(),
                             self.window_mass.copy())
        out.mean[joints], out.covariance[joints] = np.nan, np.nan
        out.window[joints], out.window_origin[joints], out.window_mass[joints] = 0, 0, 0
        return out


def joint_evidence(heatmaps: torch.Tensor) -> np.ndarray:
    """heatmaps (..., C, J, H, W) -> (..., J) bool: some view has a positive value for the joint. A
    view whose heatmap is all zero (nobody in view, a missing input chunk) says nothing about it."""
    return (heatmaps.flatten(-2).amax(dim=-1) > 0).any(dim=-2).cpu().numpy()


def fixed_windows(marginals: list[Window], centre_index: np.ndarray, grid_size: int, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Marginal windows of any size -> fixed W^3 windows around (J, 3) voxel indices, clipped to the grid."""
    window = min(window, grid_size)
    origin = np.clip(np.round(centre_index).astype(int) - window // 2, 0, grid_size - window)
    out = np.zeros((len(marginals), window, window, window), np.float32)
    for joint, (marginal, target) in enumerate(zip(marginals, origin)):
        source = np.asarray(marginal.origin)
        values = marginal.values.detach().cpu().numpy()
        lo = np.maximum(source, target)
        hi = np.minimum(source + values.shape, target + window)
        if (hi <= lo).any():
            continue
        src = tuple(slice(a, b) for a, b in zip(lo - source, hi - source))
        dst = tuple(slice(a, b) for a, b in zip(lo - target, hi - target))
        out[(joint, *dst)] = values[src]
    return out, origin


def dilate_cells(cells: torch.Tensor) -> torch.Tensor:
    """(J, X, Y, Z) bool -> the cells within one step (the 3^3 neighbourhood) of a marked one, per
    joint: a 3^3 max-pool, as three one-axis passes of logical ors (CPU max_pool3d took 9-25 ms a
    frame on a 32^3 coarse grid, this under 1 ms)."""
    out = cells.clone()
    for axis in (1, 2, 3):
        before = out.clone()
        n = before.shape[axis]
        out.narrow(axis, 1, n - 1).logical_or_(before.narrow(axis, 0, n - 1))
        out.narrow(axis, 0, n - 1).logical_or_(before.narrow(axis, 1, n - 1))
    return out


def coarse_pass_marginals(coarse: torch.Tensor, parents: tuple[int, ...], limb_lengths_voxels: torch.Tensor,
                          eps: float, fusion: FusionConfig) -> torch.Tensor:
    """(J, g, g, g) marginals of the coarse grid's PS, zero outside each joint's window.

    The windowed messages carry every value above `fusion.coarse_unary_threshold` and are exact to
    `fusion.coarse_message_tolerance` of their maximum (harvest_tasks/ps/sparse.py): far below the
    share of the peak at which the coarse marginal keeps a cell, so that what the coarse pass is
    there to find (a weak mode the limbs support) is not pruned by its own messages. Both 0: every
    message over the whole grid.
    """
    if fusion.coarse_message_tolerance == 0 and fusion.coarse_unary_threshold == 0:
        return tree_marginals(coarse, parents, limb_lengths_voxels, eps, method="fft")
    windows = tree_marginal_windows(coarse, parents, limb_lengths_voxels, eps,
                                    unary_threshold=fusion.coarse_unary_threshold,
                                    message_tolerance=fusion.coarse_message_tolerance)
    return windows_to_dense(windows, tuple(coarse.shape[1:]))


def frame_unaries(heatmaps: torch.Tensor, rois: torch.Tensor, cameras: list[FusionCamera], cube: torch.Tensor,
                  parents: tuple[int, ...], limb_lengths_voxels: torch.Tensor, fusion: FusionConfig,
                  ps: PSConfig, prior: TemporalPrior | None = None) -> torch.Tensor:
    """(J, G, G, G) unaries, each scaled to maximum 1; zero where they cannot matter. With a
    temporal prior, each joint's unary includes it, in the coarse pass as in the fine one.

    With pruning on, the PS model is first solved on a grid `stride` times coarser; the fine
    unaries are evaluated only in the cells (and their neighbours) where a joint's coarse
    marginal reaches `prune_threshold` of its maximum. Pruning on the coarse posterior rather
    than on the unaries keeps a weak unary mode that the limbs support (a left/right swap in two
    views), which a unary cut would drop.
    """
    grid_size = fusion.grid_size
    if fusion.prune_threshold <= 0 or grid_size % fusion.coarse_stride:
        return unaries_from_log(log_unaries(heatmaps, rois, cameras, cube, grid_size, fusion.log_floor, prior))
    cells = fine_cells(heatmaps, rois, cameras, cube, parents, limb_lengths_voxels, fusion, ps, prior)
    return unaries_in_cells(heatmaps, rois, cameras, cube, grid_size, fusion.log_floor, cells, prior)


def fine_cells(heatmaps: torch.Tensor, rois: torch.Tensor, cameras: list[FusionCamera], cube: torch.Tensor,
               parents: tuple[int, ...], limb_lengths_voxels: torch.Tensor, fusion: FusionConfig, ps: PSConfig,
               prior: TemporalPrior | None = None) -> torch.Tensor:
    """(J, g, g, g) bool, g = G / stride: the coarse cells whose fine voxels frame_unaries evaluates,
    those within one cell of where the joint's coarse marginal reaches `prune_threshold` of its peak."""
    grid_size, stride = fusion.grid_size, fusion.coarse_stride
    coarse = unaries_from_log(coarse_log_unaries(heatmaps, rois, cameras, cube, grid_size, fusion.log_floor, stride,
                                                 prior))
    # A coarse cell centre is up to half a cell diagonal from the fine voxels it stands for, so the
    # coarse shell is widened by that much: its prior admits every fine configuration.
    coarse_eps = ps.eps_voxels / stride + 0.5 * 3 ** 0.5
    coarse_marginals = coarse_pass_marginals(coarse, parents, limb_lengths_voxels / stride, coarse_eps, fusion)
    peak = coarse_marginals.flatten(1).max(dim=1).values
    return dilate_cells(coarse_marginals >= fusion.prune_threshold * peak[:, None, None, None])


def frame_marginals(unaries: torch.Tensor, parents: tuple[int, ...], limb_lengths_voxels: torch.Tensor,
                    ps: PSConfig) -> list[Window]:
    """Marginals of every joint as windows (the whole grid for the dense methods)."""
    if ps.method == "sparse":
        return tree_marginal_windows(unaries, parents, limb_lengths_voxels, ps.eps_voxels,
                                     unary_threshold=ps.unary_threshold, message_tolerance=ps.message_tolerance)
    dense = tree_marginals(unaries, parents, limb_lengths_voxels, ps.eps_voxels, method=ps.method)
    return [Window((0, 0, 0), marginal) for marginal in dense]


def harvest_frame(
    heatmaps: torch.Tensor, rois: torch.Tensor, cameras: list[FusionCamera], cube: torch.Tensor,
    parents: tuple[int, ...], limb_lengths: np.ndarray, fusion: FusionConfig, ps: PSConfig,
    prior: TemporalPrior | None = None,
) -> FrameMarginals:
    """heatmaps (C, J, H, W), rois (C, 2, 3), cube (4,), limb_lengths (J,) world units (root
    ignored); prior: the frame's temporal prior (fusion/temporal_prior.py), or none.

    A joint without evidence in any view is returned empty (FrameMarginals.empty); it still
    carries the limb constraints between its neighbours. A frame whose evidence admits no pose
    with these limb lengths (zero posterior) is returned all empty.
    """
    grid_size = fusion.grid_size
    evidence = joint_evidence(heatmaps)
    if not evidence.any():
        return FrameMarginals.empty_frame(len(parents), min(ps.window, grid_size))
    size = float(voxel_size(cube, grid_size))
    lengths_voxels = torch.as_tensor(np.nan_to_num(limb_lengths, nan=0.0) / size, dtype=torch.float64)
    try:
        unaries = frame_unaries(heatmaps, rois, cameras, cube, parents, lengths_voxels, fusion, ps, prior)
        marginals = frame_marginals(unaries, parents, lengths_voxels, ps)
    except ZeroPosteriorError:
        return FrameMarginals.empty_frame(len(parents), min(ps.window, grid_size))
    origin = grid_origin(cube, grid_size).to(torch.float64).cpu()
    mean, covariance = window_moments(marginals, origin, size)
    mean, covariance = mean.numpy(), covariance.numpy()
    windows, window_origin = fixed_windows(marginals, (mean - origin.numpy()) / size, grid_size, ps.window)
    frame = FrameMarginals(mean=mean, covariance=covariance, window=windows, window_origin=window_origin,
                           window_mass=windows.reshape(len(windows), -1).sum(axis=1))
    return frame if evidence.all() else frame.without(~evidence)

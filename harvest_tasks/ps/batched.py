"""Several frames of one person at once: dense unaries and exact dense sum-product as one batch of
tensors on one device (the GPU path; docs/method.md, Frames in batches).

The frame-by-frame path (`frame.harvest_frame`) prunes the grid and crops every message to a box,
which saves work on a CPU but is a long chain of small, frame-specific operations. A GPU is fast
on large regular ones instead: here every voxel of every frame is evaluated (`log_unaries` on a
batch) and every message is a whole-grid FFT correlation of the batch (`dense_belief_propagation`
on a batch), the exact dense inference the fast path is measured against. The frames of a batch
share the tree and the limb lengths; their voxel size must be the same too, since the shells are
measured in voxels (the cubes of one person have one side over a session).

The same code runs on a CPU (where it is slower than the pruned path): `PSConfig.batch_frames`
chooses it, and the tests run it there against frame-by-frame exact dense inference.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from harvest_tasks.fusion.grid import grid_origin, voxel_size
from harvest_tasks.fusion.temporal_prior import TemporalPrior
from harvest_tasks.fusion.unaries import FusionCamera, log_unaries, unaries_from_log
from harvest_tasks.ps.convolution import fft_shell_correlate
from harvest_tasks.ps.frame import FrameMarginals, harvest_frame, joint_evidence
from harvest_tasks.ps.moments import index_moments
from harvest_tasks.ps.sum_product import ZeroPosteriorError, dense_belief_propagation
from storage_schemas.configs import FusionConfig, PSConfig, exact_dense


def dense_windows(marginals: torch.Tensor, centre_index: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """The fixed W^3 window of every marginal around its (B, J, 3) voxel index, clipped to the grid,
    gathered on the marginals' device and copied once: marginals (B, J, G, G, G) -> windows
    (B, J, W, W, W) float32 and their origins (B, J, 3) int."""
    grid_size = marginals.shape[-1]
    window = min(window, grid_size)
    origin = np.clip(np.round(centre_index).astype(int) - window // 2, 0, grid_size - window)
    steps = torch.arange(window, device=marginals.device)
    corner = torch.as_tensor(origin, device=marginals.device)
    x, y, z = (corner[..., axis, None] + steps for axis in range(3))  # each (B, J, W)
    frames = torch.arange(marginals.shape[0], device=marginals.device)[:, None, None, None, None]
    joints = torch.arange(marginals.shape[1], device=marginals.device)[None, :, None, None, None]
    values = marginals[frames, joints, x[..., :, None, None], y[..., None, :, None], z[..., None, None, :]]
    return values.float().cpu().numpy(), origin


def harvest_frames_dense(
    heatmaps: torch.Tensor, rois: torch.Tensor, cameras: list[FusionCamera], cubes: torch.Tensor,
    parents: Sequence[int], limb_lengths: np.ndarray, fusion: FusionConfig, ps: PSConfig,
    prior: TemporalPrior | None = None,
) -> list[FrameMarginals]:
    """heatmaps (B, C, J, H, W), rois (B, C, 2, 3), cubes (B, 4) of one person's frames, all of one
    voxel size; limb_lengths (J,) world units; prior: the frames' temporal prior ((B, J, 3)
    predictions) or none -> one FrameMarginals per frame, as
    `harvest_frame` with `prune_threshold = 0` and `method = "fft"` gives them.

    A joint without evidence in any view is empty in its frame, as frame by frame. A batch in
    which some frame admits no pose is solved frame by frame, so that frame alone is empty.
    """
    grid_size, count = fusion.grid_size, len(heatmaps)
    sizes = voxel_size(cubes, grid_size)
    if not bool((sizes == sizes[0]).all()):
        raise ValueError("frames solved in one batch must share their voxel size (the cube's side)")
    evidence = joint_evidence(heatmaps)  # (B, J)
    size = float(sizes[0])
    lengths_voxels = [float(v) for v in np.nan_to_num(limb_lengths, nan=0.0) / size]
    unaries = unaries_from_log(log_unaries(heatmaps, rois, cameras, cubes, grid_size, fusion.log_floor, prior))
    try:
        marginals = dense_belief_propagation(unaries, parents, lengths_voxels, ps.eps_voxels, fft_shell_correlate)
    except ZeroPosteriorError:
        dense_fusion, dense_ps = exact_dense(fusion, ps)
        return [harvest_frame(heatmaps[b], rois[b], cameras, cubes[b], parents, limb_lengths, dense_fusion, dense_ps,
                              None if prior is None else TemporalPrior(prior.predictions[b], prior.sigma, prior.epsilon))
                for b in range(count)]
    num_joints = marginals.shape[1]
    index_mean, index_covariance = index_moments(marginals.flatten(0, 1))
    index_mean = index_mean.reshape(count, num_joints, 3).numpy()
    origin = grid_origin(cubes, grid_size).to(torch.float64).cpu().numpy()  # (B, 3)
    mean = origin[:, None, :] + index_mean * size
    covariance = index_covariance.reshape(count, num_joints, 3, 3).numpy() * size ** 2
    windows, window_origin = dense_windows(marginals, index_mean, ps.window)
    frames = []
    for b in range(count):
        frame = FrameMarginals(mean=mean[b], covariance=covariance[b], window=windows[b],
                               window_origin=window_origin[b], window_mass=windows[b].reshape(num_joints, -1).sum(1))
        if not evidence[b].any():
            frame = FrameMarginals.empty_frame(num_joints, windows.shape[-1])
        elif not evidence[b].all():
            frame = frame.without(~evidence[b])
        frames.append(frame)
    return frames

"""Stage `ps`: unaries and exact pictorial-structures inference for every frame; marginal
windows, means and covariances to the store."""

from __future__ import annotations

import time

import numpy as np
import torch

from harvest_tasks.fusion.unaries import fusion_cameras
from harvest_tasks.ps.frame import default_device, harvest_frame
from harvest_tasks.stages.context import HarvestContext, StageResult
from harvest_tasks.store.layout import mark_done, require_array


def harvest_frames(ctx: HarvestContext, frames: np.ndarray, limb_lengths: np.ndarray, device: torch.device):
    """Yield (local frame, FrameMarginals) for store-local frame indices, reading inputs once."""
    cameras = fusion_cameras(ctx.session.rig, device)
    selection = (np.asarray(frames),)
    heatmaps = ctx.round["heatmaps"].get_orthogonal_selection(selection)
    rois = ctx.round["rois"].get_orthogonal_selection(selection)
    cubes = ctx.round["cubes"].get_orthogonal_selection(selection)
    parents = ctx.session.skeleton.parents
    for i, f in enumerate(frames):
        yield int(f), harvest_frame(
            torch.as_tensor(heatmaps[i], device=device).float(),
            torch.as_tensor(rois[i], dtype=torch.float32, device=device),
            cameras, torch.as_tensor(cubes[i], dtype=torch.float32, device=device),
            parents, limb_lengths, ctx.config.fusion, ctx.config.ps,
        )


def ps_stage(ctx: HarvestContext, chunks: list[int] | None = None) -> StageResult:
    """Unaries and exact PS for every frame; marginal windows, means and covariances to the store."""
    started = time.perf_counter()
    key, pending = ctx.begin("ps", ctx.plan.num_chunks)
    todo = [c for c in pending if chunks is None or c in chunks]
    num_frames, num_joints = ctx.plan.num_frames, ctx.session.skeleton.num_joints
    window = min(ctx.config.ps.window, ctx.config.fusion.grid_size)
    chunk_frames = ctx.plan.chunk_frames
    arrays = {
        "marginals": require_array(ctx.round, "marginals", (num_frames, num_joints, window, window, window), np.float16, chunk_frames),
        "marginal_origin": require_array(ctx.round, "marginal_origin", (num_frames, num_joints, 3), np.int16, chunk_frames),
        "marginal_mass": require_array(ctx.round, "marginal_mass", (num_frames, num_joints), np.float32, chunk_frames),
        "mean": require_array(ctx.round, "mean", (num_frames, num_joints, 3), np.float32, chunk_frames, fill_value=np.nan),
        "cov": require_array(ctx.round, "cov", (num_frames, num_joints, 3, 3), np.float32, chunk_frames, fill_value=np.nan),
    }
    limb_lengths = np.asarray(ctx.round["limb_lengths"][:])
    device = default_device()
    for n, chunk in enumerate(todo):
        local = ctx.plan.chunk(chunk)
        count = local.stop - local.start
        out = {"marginals": np.empty((count, num_joints, window, window, window), np.float16),
               "marginal_origin": np.empty((count, num_joints, 3), np.int16),
               "marginal_mass": np.empty((count, num_joints), np.float32),
               "mean": np.empty((count, num_joints, 3), np.float32),
               "cov": np.empty((count, num_joints, 3, 3), np.float32)}
        for f, frame in harvest_frames(ctx, np.arange(local.start, local.stop), limb_lengths, device):
            i = f - local.start
            out["marginals"][i], out["marginal_origin"][i] = frame.window, frame.window_origin
            out["marginal_mass"][i], out["mean"][i], out["cov"][i] = frame.window_mass, frame.mean, frame.covariance
        for name, values in out.items():
            arrays[name][local] = values
        mark_done(ctx.round, "ps", ctx.plan.num_chunks, chunk)
        ctx.progress("ps", n + 1, len(todo))
    return ctx.result("ps", key, ctx.plan.num_chunks, len(todo), started)



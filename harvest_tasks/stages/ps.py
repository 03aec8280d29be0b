"""Stage `ps`: unaries and exact pictorial-structures inference for every frame; marginal
windows, means and covariances to the store."""

from __future__ import annotations

import time

import numpy as np
import torch

from harvest_tasks.device import default_device
from harvest_tasks.fusion.unaries import fusion_cameras
from harvest_tasks.ps.frame import harvest_frame
from harvest_tasks.stages.context import HarvestContext, StageResult
from harvest_tasks.store.layout import mark_done, read_array


def harvest_frames(ctx: HarvestContext, frames: np.ndarray, limb_lengths: np.ndarray, device: torch.device):
    """Yield (local frame, FrameMarginals) for store-local frame indices, reading inputs once."""
    cameras = fusion_cameras(ctx.session.rig, device)
    frames = np.asarray(frames)
    heatmaps, rois, cubes = (read_array(ctx.round[name], frames) for name in ("heatmaps", "rois", "cubes"))
    parents = ctx.session.skeleton.parents
    for i, f in enumerate(frames):
        yield int(f), harvest_frame(
            torch.as_tensor(heatmaps[i], device=device).float(),
            torch.as_tensor(rois[i], dtype=torch.float32, device=device),
            cameras, torch.as_tensor(cubes[i], dtype=torch.float32, device=device),
            parents, limb_lengths, ctx.config.fusion, ctx.config.ps,
        )


def ps_stage(ctx: HarvestContext, chunks: list[int] | None = None) -> StageResult:
    """Unaries and exact PS for every frame; marginal windows, means and covariances to the store.

    A frame with no possible pose, or a joint without evidence, is stored empty (NaN mean and
    covariance, zero marginal) and the rest go on; figures: the empty frames and joints found.
    """
    started = time.perf_counter()
    key, pending = ctx.begin("ps", ctx.plan.num_chunks)
    todo = [c for c in pending if chunks is None or c in chunks]
    arrays = ctx.outputs("ps")
    limb_lengths = read_array(ctx.round["limb_lengths"])
    device = default_device()
    empty_frames = empty_joints = 0
    for n, chunk in enumerate(todo):
        local = ctx.plan.chunk(chunk)
        out = {name: np.empty((local.stop - local.start, *array.shape[1:]), array.dtype)
               for name, array in arrays.items()}
        for f, frame in harvest_frames(ctx, np.arange(local.start, local.stop), limb_lengths, device):
            i = f - local.start
            out["marginals"][i], out["marginal_origin"][i] = frame.window, frame.window_origin
            out["marginal_mass"][i], out["mean"][i], out["cov"][i] = frame.window_mass, frame.mean, frame.covariance
            empty_joints += int(frame.empty.sum())
            empty_frames += int(frame.empty.all())
        for name, values in out.items():
            arrays[name][local] = values
        mark_done(ctx.round, "ps", ctx.plan.num_chunks, chunk)
        ctx.progress("ps", n + 1, len(todo))
    return ctx.result("ps", key, ctx.plan.num_chunks, len(todo), started, empty_frames=float(empty_frames),
                      empty_joints=float(empty_joints))



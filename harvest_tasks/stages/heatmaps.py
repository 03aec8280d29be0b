"""Stage `heatmaps`: the round's per-view joint heatmaps and ROIs, from the session's own
heatmaps.zarr (joints mapped by name) or from the 2D model run on the videos."""

from __future__ import annotations

import time

import numpy as np
import zarr

from harvest_tasks.session.loading import SessionError
from harvest_tasks.stages.context import HarvestContext, HeatmapError, StageResult
from harvest_tasks.store.layout import done_markers, mark_done, require_array


def _check_heatmaps(heatmaps: np.ndarray, first_frame: int, ctx: HarvestContext) -> None:
    bad = ~np.isfinite(heatmaps) | (heatmaps < 0)
    if bad.any():
        f, c, j = np.argwhere(bad)[0][:3]
        raise HeatmapError(
            f"heatmaps of frame {first_frame + f}, camera {ctx.session.camera_names[c]}, joint "
            f"{ctx.session.skeleton.joint_names[j]} have NaN, infinite or negative values"
        )


def heatmaps_stage(ctx: HarvestContext, chunks: list[int] | None = None) -> StageResult:
    """Round heatmaps and ROIs in the store: from the session's heatmaps.zarr (joints mapped by
    name) or from the 2D model on the videos, chunk by chunk."""
    started = time.perf_counter()
    key, pending = ctx.begin("heatmaps", ctx.plan.num_chunks)
    todo = sorted(c for c in pending if chunks is None or c in chunks)
    num_cameras, num_joints = len(ctx.session.camera_names), ctx.session.skeleton.num_joints
    source = ctx.session.external_heatmaps
    if source is not None:
        size = source["heatmaps"].shape[-2:]
        write_chunk = _external_heatmap_writer(ctx, source)
    else:
        model = ctx.heatmap_model
        size = (model.heatmap_size, model.heatmap_size)
        write_chunk = _model_heatmap_writer(ctx, model)
        if (ctx.round.attrs.get("heatmap_model"), ctx.round.attrs.get("heatmap_weights_sha256")) != (
                model.model_id, model.weights_sha256):
            ctx.round.attrs.update({"heatmap_model": model.model_id, "heatmap_weights_sha256": model.weights_sha256})
    heatmaps = require_array(ctx.round, "heatmaps", (ctx.plan.num_frames, num_cameras, num_joints, *size), np.float16,
                             ctx.plan.chunk_frames)
    rois = require_array(ctx.round, "rois", (ctx.plan.num_frames, num_cameras, 2, 3), np.float64, ctx.plan.chunk_frames)
    for n, chunk in enumerate(todo):
        local = ctx.plan.chunk(chunk)
        block, block_rois = write_chunk(local, heatmaps, rois)
        _check_heatmaps(block, ctx.plan.start + local.start, ctx)
        block = np.where(block < ctx.config.heatmaps.noise_floor, 0, block).astype(np.float16)
        heatmaps[local] = block
        rois[local] = block_rois
        mark_done(ctx.round, "heatmaps", ctx.plan.num_chunks, chunk)
        ctx.progress("heatmaps", n + 1, len(todo))
    return ctx.result("heatmaps", key, ctx.plan.num_chunks, len(todo), started)


def _external_heatmap_writer(ctx: HarvestContext, source: zarr.Group):
    cameras, joints = ctx.session.external_camera_map, ctx.session.external_joint_map

    def read(local: slice, heatmaps: zarr.Array, rois: zarr.Array) -> tuple[np.ndarray, np.ndarray]:
        frames = slice(ctx.plan.start + local.start, ctx.plan.start + local.stop)
        block = np.asarray(source["heatmaps"][frames])[:, cameras][:, :, joints]
        return block, np.asarray(source["rois"][frames])[:, cameras]

    return read


def _model_heatmap_writer(ctx: HarvestContext, model):
    from harvest_tasks.heatmaps.inference import infer_heatmaps
    from harvest_tasks.heatmaps.tracking import tracker_state_from_heatmaps
    from harvest_tasks.heatmaps.video import open_frames

    session = ctx.session
    missing = [j for j in session.skeleton.joint_names if j not in model.joint_names]
    if missing:
        raise SessionError(f"heatmap model {model.model_id} has no channels for skeleton joints {missing}")
    joints = [list(model.joint_names).index(j) for j in session.skeleton.joint_names]
    sources = [open_frames(session.root / session.manifest.videos[c]) for c in session.camera_names]
    done = done_markers(ctx.round, "heatmaps", ctx.plan.num_chunks)

    def infer(local: slice, heatmaps: zarr.Array, rois: zarr.Array) -> tuple[np.ndarray, np.ndarray]:
        # The tracker continues from the previous chunk's last frame when that chunk is done, so a
        # resumed run follows the same person as an uninterrupted one.
        state = None
        chunk = local.start // ctx.plan.chunk_frames
        if chunk > 0 and done[chunk - 1]:
            last = local.start - 1
            state = tracker_state_from_heatmaps(session.rig, np.asarray(heatmaps[last], np.float32), rois[last],
                                                frame=ctx.plan.start + last, joint_names=session.skeleton.joint_names)
        frames = range(ctx.plan.start + local.start, ctx.plan.start + local.stop)
        block, block_rois, _ = infer_heatmaps(
            sources, session.rig, frames, model, state, ctx.config.heatmaps,
            progress=lambda d, t: ctx.progress(f"heatmaps frames {frames.start}-{frames.stop - 1}", d, t))
        return block[:, :, joints], block_rois

    return infer



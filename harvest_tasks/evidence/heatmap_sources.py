"""Where a round's heatmaps come from, chunk by chunk: the session's own heatmaps.zarr (joints
mapped by name) or the 2D model run on its videos, with one decoder thread through every pending
chunk. Shared by the kinds of evidence that hold heatmaps."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext

import numpy as np
import zarr

from harvest_tasks.evidence.base import RoundContext
from harvest_tasks.session.loading import SessionError
from harvest_tasks.evidence.heatmap_checks import check_heatmap_values, check_rois, read_external_chunk
from harvest_tasks.store.done import done_flags, mark_done
from harvest_tasks.store.reads import read_array

# read_chunk(chunk, heatmaps, rois) -> (heatmaps (F, C, J, H, W), rois (F, C, 2, 3)) of one chunk.
ChunkReader = Callable[[int, zarr.Array, zarr.Array], tuple[np.ndarray, np.ndarray]]


def heatmap_chunk_reader(ctx: RoundContext, todo: list[int]):
    """A context manager giving the round's ChunkReader: the session's heatmaps.zarr (checked before
    the run's first write) or the 2D model on its videos, whichever the session brings."""
    source = ctx.session.external_heatmaps
    if source is not None:
        return nullcontext(_external_heatmap_reader(ctx, source))
    model = ctx.heatmap_model
    record_model(ctx, model)
    return _model_heatmap_reader(ctx, model, todo)


def write_heatmap_chunks(ctx: RoundContext, todo: list[int]) -> None:
    """The round's `heatmaps` and `rois` of the chunks `todo`, each chunk marked done once stored."""
    outputs = ctx.outputs("evidence")
    heatmaps, rois = outputs["heatmaps"], outputs["rois"]
    with heatmap_chunk_reader(ctx, todo) as read_chunk:
        for n, chunk in enumerate(todo):
            local = ctx.plan.chunk(chunk)
            block, block_rois = read_chunk(chunk, heatmaps, rois)
            block = np.where(block < ctx.config.heatmaps.noise_floor, 0, block).astype(np.float16)
            heatmaps[local] = block
            rois[local] = block_rois
            mark_done(ctx.round, "evidence", ctx.plan.num_chunks, chunk)
            ctx.progress("evidence", n + 1, len(todo))


def record_model(ctx: RoundContext, model) -> None:
    """The 2D model that made the round's evidence, in the round's attributes."""
    if (ctx.round.attrs.get("heatmap_model"), ctx.round.attrs.get("heatmap_weights_sha256")) != (
            model.model_id, model.weights_sha256):
        ctx.round.update_attributes({"heatmap_model": model.model_id, "heatmap_weights_sha256": model.weights_sha256})


def model_joints(session, model) -> list[int]:
    """The model's channel of each skeleton joint."""
    missing = [j for j in session.skeleton.joint_names if j not in model.joint_names]
    if missing:
        raise SessionError(f"heatmap model {model.model_id} has no channels for skeleton joints {missing}")
    return [list(model.joint_names).index(j) for j in session.skeleton.joint_names]


def _external_heatmap_reader(ctx: RoundContext, source: zarr.Group) -> ChunkReader:
    cameras, joints = ctx.session.external_camera_map, ctx.session.external_joint_map

    def read(chunk: int, heatmaps: zarr.Array, rois: zarr.Array) -> tuple[np.ndarray, np.ndarray]:
        return read_external_chunk(source, ctx.plan, ctx.plan.chunk(chunk), cameras, joints)

    return read


@contextmanager
def _model_heatmap_reader(ctx: RoundContext, model, todo: list[int]) -> Iterator[ChunkReader]:
    """A reader of the 2D model's heatmaps and ROIs of one chunk of `todo` at a time, in order,
    with one decoder thread through all of them (pending_video_frames), so the model does not wait
    for each chunk's first frames."""
    from harvest_tasks.heatmaps.inference import infer_heatmaps
    from harvest_tasks.heatmaps.heatmap_triangulation import tracker_state_from_heatmaps

    session = ctx.session
    joints = model_joints(session, model)
    done = done_flags(ctx.round, "evidence", ctx.plan.num_chunks)

    def read(chunk: int, heatmaps: zarr.Array, rois: zarr.Array) -> tuple[np.ndarray, np.ndarray]:
        # A chunk after a done one starts the tracker from that chunk's stored last frame, and a
        # chunk after a pending one from nothing (its own bootstrap), whether the chunks before it
        # ran in this call or another: a resumed run follows the same person as an uninterrupted one.
        state = None
        local = ctx.plan.chunk(chunk)
        if chunk > 0 and done[chunk - 1]:
            last = local.start - 1
            state = tracker_state_from_heatmaps(session.rig, read_array(heatmaps, last).astype(np.float32),
                                                read_array(rois, last), frame=ctx.plan.start + last,
                                                joint_names=session.skeleton.joint_names)
        frames = ctx.plan.session_frames(chunk)
        block, block_rois, _ = infer_heatmaps(
            sources, session.rig, frames, model, state, ctx.config.heatmaps, prefetch=prefetch,
            fps=session.manifest.fps,
            progress=lambda d, t: ctx.progress(f"heatmaps frames {frames.start}-{frames.stop - 1}", d, t))
        block = block[:, :, joints]
        check_heatmap_values(block, frames.start, session.camera_names, session.skeleton.joint_names)
        check_rois(block_rois, frames.start, session.camera_names)
        done[chunk] = True  # stored by the caller before it asks for the next chunk
        return block, block_rois

    depth = max(1, ctx.config.heatmaps.batch_size // len(session.camera_names))
    with pending_video_frames(ctx, todo, depth) as (sources, prefetch):
        yield read


@contextmanager
def pending_video_frames(ctx: RoundContext, todo: list[int], depth: int):
    """(sources, prefetch): the session's videos, one per camera, and one decoder thread through
    the frames of every chunk of `todo` in order, `depth` frames ahead of the reader: the next
    chunk's first frames decode while this one's are checked and stored. On exit the thread stops
    and each decoder is parked: a later call continues it without a seek."""
    from harvest_tasks.heatmaps.inference import FramePrefetch
    from harvest_tasks.heatmaps.video.opening import open_frames

    session = ctx.session
    sources = [open_frames(session.root / session.manifest.videos[c]) for c in session.camera_names]
    try:
        with FramePrefetch(sources, session.camera_names, [f for c in todo for f in ctx.plan.session_frames(c)],
                           depth) as prefetch:
            yield sources, prefetch
    finally:
        for source in sources:
            source.close()

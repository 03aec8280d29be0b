"""Stage `heatmaps`: the round's per-view evidence. Joint heatmaps and ROIs from the session's own
heatmaps.zarr (joints mapped by name; full-frame bottom-up ones also grouped into each view's 2D
people, `keypoints2d`) or from the 2D model run on the videos (several people: one crop per 2D
person, `crop_heatmaps`, `crop_rois`, `keypoints2d`); or, for a keypoint session, every view's 2D
people as its JSON gives them (`keypoints2d`)."""

from __future__ import annotations

import time
from contextlib import contextmanager, nullcontext

import numpy as np
import zarr

from harvest_tasks.session.loading import SessionError
from harvest_tasks.stages.context import HarvestContext, StageResult
from harvest_tasks.stages.inputs import (
    check_heatmap_values,
    check_rois,
    read_external_chunk,
)
from harvest_tasks.store.layout import done_flags, mark_done, read_array

# Frames (session frame indices divisible by this) on which the detector also searches tiles of
# each image for people too small for it whole (heatmaps/people.py, tile_detections).
SEARCH_EVERY = 25


def heatmaps_stage(ctx: HarvestContext, chunks: list[int] | None = None) -> StageResult:
    """Round heatmaps and ROIs in the store: from the session's heatmaps.zarr (joints mapped by
    name) or from the 2D model on the videos, chunk by chunk."""
    started = time.perf_counter()
    key, pending = ctx.begin("heatmaps", ctx.plan.num_chunks)
    todo = sorted(c for c in pending if chunks is None or c in chunks)
    if ctx.session.evidence == "keypoints":
        return _keypoints_stage(ctx, key, todo, started)
    if ctx.session.multi_person and ctx.session.evidence == "video":
        return _video_people_stage(ctx, key, todo, started)
    source = ctx.session.external_heatmaps
    if source is not None:
        chunk_reader = nullcontext(_external_heatmap_reader(ctx, source))  # checked before the run's first write
    else:
        model = ctx.heatmap_model
        chunk_reader = _model_heatmap_reader(ctx, model, todo)
        _record_model(ctx, model)
    outputs = ctx.outputs("heatmaps")
    heatmaps, rois = outputs["heatmaps"], outputs["rois"]
    with chunk_reader as read_chunk:
        for n, chunk in enumerate(todo):
            local = ctx.plan.chunk(chunk)
            block, block_rois = read_chunk(chunk, heatmaps, rois)
            if "keypoints2d" in outputs:
                outputs["keypoints2d"][local] = _bottom_up_block(ctx, block, block_rois,
                                                                 outputs["keypoints2d"].shape[2])
            block = np.where(block < ctx.config.heatmaps.noise_floor, 0, block).astype(np.float16)
            heatmaps[local] = block
            rois[local] = block_rois
            mark_done(ctx.round, "heatmaps", ctx.plan.num_chunks, chunk)
            ctx.progress("heatmaps", n + 1, len(todo))
    return ctx.result("heatmaps", key, ctx.plan.num_chunks, len(todo), started)


def _bottom_up_block(ctx: HarvestContext, heatmaps: np.ndarray, rois: np.ndarray, most: int) -> np.ndarray:
    """(F, C, K, J, 3) each view's 2D people of full-frame bottom-up heatmaps (F, C, J, H, W) and
    their rois (F, C, 2, 3), grouped by the rig's geometry (harvest_tasks/multiperson/bottom_up.py);
    at most `most` per view, those with the most joints."""
    from harvest_tasks.multiperson.bottom_up import bottom_up_people, joint_candidates

    cfg = ctx.config.persons.bottom_up
    session = ctx.session
    people2d = np.full((*heatmaps.shape[:2], most, heatmaps.shape[2], 3), np.nan, np.float32)
    for f in range(len(heatmaps)):
        candidates = [joint_candidates(heatmaps[f, c].astype(np.float32), rois[f, c], cfg.min_score, cfg.nms_radius)
                      for c in range(heatmaps.shape[1])]
        for view, people in enumerate(bottom_up_people(candidates, session.rig, session.skeleton, cfg)):
            order = np.argsort(-np.isfinite(people[..., 0]).sum(-1), kind="stable")[:most]
            people2d[f, view, :len(order)] = people[order]
    return people2d


def _keypoints_stage(ctx: HarvestContext, key: str, todo: list[int], started: float) -> StageResult:
    """Each view's 2D people of the chunks `todo`, in the skeleton's joint order (read and checked
    when the session was loaded)."""
    keypoints2d = ctx.outputs("heatmaps")["keypoints2d"]
    for n, chunk in enumerate(todo):
        local = ctx.plan.chunk(chunk)
        keypoints2d[local] = ctx.session.keypoints[ctx.plan.start + local.start:ctx.plan.start + local.stop]
        mark_done(ctx.round, "heatmaps", ctx.plan.num_chunks, chunk)
        ctx.progress("keypoints", n + 1, len(todo))
    return ctx.result("heatmaps", key, ctx.plan.num_chunks, len(todo), started)


def _video_people_stage(ctx: HarvestContext, key: str, todo: list[int], started: float) -> StageResult:
    """Each view's 2D people of the chunks `todo` of a multi-person video: the detector's people and
    the previous frame's people projected from 3D where it missed them, one crop each, its heatmaps,
    ROI and peaks (harvest_tasks/heatmaps/people.py)."""
    from harvest_tasks.heatmaps.people import frame_people
    from harvest_tasks.heatmaps.tracking import load_detector

    session, model = ctx.session, ctx.heatmap_model
    _record_model(ctx, model)
    joints = _model_joints(session, model)
    names = list(session.skeleton.joint_names)
    up_joints = tuple([names.index(j) for j in pair if j in names]
                      for pair in (("left_hip", "right_hip"), ("left_shoulder", "right_shoulder")))
    detector = load_detector(str(model.device))
    outputs = ctx.outputs("heatmaps")
    keypoints2d, crop_heatmaps, crop_rois = outputs["keypoints2d"], outputs["crop_heatmaps"], outputs["crop_rois"]
    most = session.max_view_people
    floor = ctx.config.heatmaps.noise_floor
    done = done_flags(ctx.round, "heatmaps", ctx.plan.num_chunks)
    with _pending_video_frames(ctx, todo, depth=2) as (_, prefetch):
        for n, chunk in enumerate(todo):
            local, frames = ctx.plan.chunk(chunk), ctx.plan.session_frames(chunk)
            block = np.full((len(frames), *keypoints2d.shape[1:]), np.nan, np.float32)
            block_heatmaps = np.zeros((len(frames), *crop_heatmaps.shape[1:]), np.float16)
            block_rois = np.full((len(frames), *crop_rois.shape[1:]), np.nan)
            # The previous frame's people guide this one's crops; a chunk after a done one starts
            # from its stored last frame, so a resumed run crops as an uninterrupted one.
            expected = None
            if chunk > 0 and done[chunk - 1]:
                expected = _expected_people(ctx, read_array(keypoints2d, local.start - 1))
            for i, frame in enumerate(frames):
                found = frame_people(prefetch.get(frame), detector, model, joints, most, expected=expected,
                                     up_joints=up_joints, search=frame % SEARCH_EVERY == 0)
                for view, (people, maps, rois) in enumerate(zip(found.points, found.heatmaps, found.rois)):
                    check_heatmap_values(maps[None], frame, [session.camera_names[view]] * len(maps),
                                         session.skeleton.joint_names)
                    block[i, view, :len(people)] = people
                    block_heatmaps[i, view, :len(people)] = np.where(maps < floor, 0, maps)
                    block_rois[i, view, :len(people)] = rois
                expected = _expected_people(ctx, block[i])
                ctx.progress(f"people frames {frames.start}-{frames.stop - 1}", i + 1, len(frames))
            crop_heatmaps[local], crop_rois[local], keypoints2d[local] = block_heatmaps, block_rois, block
            mark_done(ctx.round, "heatmaps", ctx.plan.num_chunks, chunk)
            done[chunk] = True
            ctx.progress("heatmaps", n + 1, len(todo))
    return ctx.result("heatmaps", key, ctx.plan.num_chunks, len(todo), started)


def _expected_people(ctx: HarvestContext, views: np.ndarray) -> list[np.ndarray]:
    """Per view (P, J, 2), the 3D people of one frame's stored 2D people (C, K, J, 3) projected into it."""
    from harvest_tasks.stages.persons import associate_stored_frame

    found = associate_stored_frame(ctx, views)
    if not found:
        return [np.zeros((0, views.shape[2], 2)) for _ in views]
    joints3d = np.stack([person.joints for person in found])  # (P, J, 3)
    pixels, depth = ctx.session.rig.project_with_depth(np.nan_to_num(joints3d))
    visible = (depth > 0) & np.isfinite(joints3d).all(-1)[None]
    return list(np.where(visible[..., None], pixels, np.nan))


def _record_model(ctx: HarvestContext, model) -> None:
    """The 2D model that made the round's evidence, in the round's attributes."""
    if (ctx.round.attrs.get("heatmap_model"), ctx.round.attrs.get("heatmap_weights_sha256")) != (
            model.model_id, model.weights_sha256):
        ctx.round.update_attributes({"heatmap_model": model.model_id, "heatmap_weights_sha256": model.weights_sha256})


def _model_joints(session, model) -> list[int]:
    """The model's channel of each skeleton joint."""
    missing = [j for j in session.skeleton.joint_names if j not in model.joint_names]
    if missing:
        raise SessionError(f"heatmap model {model.model_id} has no channels for skeleton joints {missing}")
    return [list(model.joint_names).index(j) for j in session.skeleton.joint_names]


def _external_heatmap_reader(ctx: HarvestContext, source: zarr.Group):
    cameras, joints = ctx.session.external_camera_map, ctx.session.external_joint_map

    def read(chunk: int, heatmaps: zarr.Array, rois: zarr.Array) -> tuple[np.ndarray, np.ndarray]:
        return read_external_chunk(source, ctx.plan, ctx.plan.chunk(chunk), cameras, joints)

    return read


@contextmanager
def _model_heatmap_reader(ctx: HarvestContext, model, todo: list[int]):
    """A reader of the 2D model's heatmaps and ROIs of one chunk of `todo` at a time, in order,
    with one decoder thread through all of them (_pending_video_frames): the model no longer waits
    for every chunk's first frames at its start.
    """
    from harvest_tasks.heatmaps.inference import infer_heatmaps
    from harvest_tasks.heatmaps.tracking import tracker_state_from_heatmaps

    session = ctx.session
    joints = _model_joints(session, model)
    done = done_flags(ctx.round, "heatmaps", ctx.plan.num_chunks)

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
            progress=lambda d, t: ctx.progress(f"heatmaps frames {frames.start}-{frames.stop - 1}", d, t))
        block = block[:, :, joints]
        check_heatmap_values(block, frames.start, session.camera_names, session.skeleton.joint_names)
        check_rois(block_rois, frames.start, session.camera_names)
        done[chunk] = True  # stored by the caller before it asks for the next chunk
        return block, block_rois

    depth = max(1, ctx.config.heatmaps.batch_size // len(session.camera_names))
    with _pending_video_frames(ctx, todo, depth) as (sources, prefetch):
        yield read


@contextmanager
def _pending_video_frames(ctx: HarvestContext, todo: list[int], depth: int):
    """(sources, prefetch): the session's videos, one per camera, and one decoder thread through
    the frames of every chunk of `todo` in order, `depth` frames ahead of the reader: the next
    chunk's first frames decode while this one's are checked and stored. On exit the thread stops
    and each decoder is parked: a later call continues it without a seek."""
    from harvest_tasks.heatmaps.inference import FramePrefetch
    from harvest_tasks.heatmaps.video import open_frames

    session = ctx.session
    sources = [open_frames(session.root / session.manifest.videos[c]) for c in session.camera_names]
    try:
        with FramePrefetch(sources, session.camera_names, [f for c in todo for f in ctx.plan.session_frames(c)],
                           depth) as prefetch:
            yield sources, prefetch
    finally:
        for source in sources:
            source.close()

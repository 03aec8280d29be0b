"""The harvest stages as plain functions over the store: each reads its inputs from the session
store, writes its outputs chunk by chunk, marks a chunk done only after its outputs are written,
and returns a small StageResult. A stage whose key (inputs' content hash, config, code version)
is unchanged and whose chunks are all done returns at once. The Prefect layer in flows/ only wires
these together.
"""

from __future__ import annotations

import hashlib
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import torch
import zarr
from pydantic import BaseModel

from harvest_tasks import __version__
from harvest_tasks.fusion.cube import place_cubes, triangulate_peaks
from harvest_tasks.fusion.peaks import heatmap_peaks
from harvest_tasks.fusion.unaries import fusion_cameras
from harvest_tasks.inference import default_device, harvest_frame
from harvest_tasks.limbs import estimate_limb_lengths
from harvest_tasks.selection import covariance_uncertainty, select, select_most_confident
from harvest_tasks.session import Session, SessionError
from harvest_tasks.store import (
    ChunkPlan, done_markers, mark_done, open_session, pending_chunks, require_array, reset_stage, round_group, session_uri,
)
from storage_schemas.configs import PipelineConfig

# Bumped when a stage's maths changes, so stores computed by older code are recomputed.
STAGE_VERSIONS = {"heatmaps": 1, "cubes": 1, "limbs": 1, "ps": 1, "selection": 1}
STAGES = tuple(STAGE_VERSIONS)
CHUNKED_STAGES = ("heatmaps", "ps")

Progress = Callable[[str, int, int], None]


class StageResult(BaseModel):
    stage: str
    uri: str
    key: str
    chunks_total: int
    chunks_computed: int
    seconds: float
    figures: dict[str, float] = {}
    cached: bool = False  # answered from the orchestrator's cache, without running


class HeatmapError(ValueError):
    """Heatmaps that cannot be fused (NaN, negative, wrong shape); names frame, camera and joint."""


def _key(*parts: object) -> str:
    return hashlib.sha256("|".join(map(str, parts)).encode()).hexdigest()[:16]


@dataclass
class HarvestContext:
    """What every stage of one session's round needs; cheap to rebuild in each task process."""

    session: Session
    store_uri: str
    config: PipelineConfig
    round_index: int = 0
    progress: Progress = field(default=lambda stage, done, total: None)
    precomputed_keys: dict[str, str] | None = None  # from a planning step, to skip re-hashing inputs

    def __post_init__(self) -> None:
        frames = self.session.frames
        self.plan = ChunkPlan(frames.start, frames.stop, self.config.chunk_frames)
        self.group = open_session(
            self.store_uri, self.session.session_id,
            joint_names=list(self.session.skeleton.joint_names),
            camera_names=self.session.camera_names,
            skeleton=self.session.skeleton.model_dump(mode="json"),
        )
        stored_cameras = self.group.attrs.get("camera_names")
        if stored_cameras != self.session.camera_names:
            raise SessionError(
                f"store {self.uri} holds cameras {stored_cameras}, the session has {self.session.camera_names}: use a new --store"
            )
        self.round = round_group(self.group, self.round_index)
        round_attrs = {"code_version": __version__, "frame_start": frames.start, "frame_stop": frames.stop}
        if any(self.round.attrs.get(k) != v for k, v in round_attrs.items()):
            self.round.attrs.update(round_attrs)
        if "instance" not in self.group.attrs:
            # Identifies this store's copy of the session: a wiped and rebuilt store gets a new
            # one, so orchestration caches keyed on it cannot claim outputs that are gone.
            self.group.attrs["instance"] = uuid.uuid4().hex

    @property
    def uri(self) -> str:
        return session_uri(self.store_uri, self.session.session_id)

    @cached_property
    def keys(self) -> dict[str, str]:
        """Each stage's cache key chains its upstream key, so a change recomputes what follows it."""
        if self.precomputed_keys is not None:
            return dict(self.precomputed_keys)
        cfg = self.config
        model_hash = self.heatmap_model.weights_sha256 if self.session.external_heatmaps is None else "external"
        keys = {"heatmaps": _key(self.session.input_digest(), cfg.heatmaps.digest(), model_hash, cfg.chunk_frames,
                                 STAGE_VERSIONS["heatmaps"], self.plan.start, self.plan.stop)}
        keys["cubes"] = _key(keys["heatmaps"], cfg.cube.digest(), STAGE_VERSIONS["cubes"])
        keys["limbs"] = _key(keys["cubes"], cfg.fusion.digest(), cfg.ps.digest(), cfg.limbs.digest(), STAGE_VERSIONS["limbs"])
        keys["ps"] = _key(keys["limbs"], cfg.fusion.digest(), cfg.ps.digest(), STAGE_VERSIONS["ps"])
        keys["selection"] = _key(keys["ps"], cfg.selection.digest(), STAGE_VERSIONS["selection"])
        return keys

    @cached_property
    def heatmap_model(self):
        from harvest_tasks.model_registry import load_heatmap_model

        return load_heatmap_model(self.config.heatmaps.model, default_device())

    def num_chunks(self, stage: str) -> int:
        return self.plan.num_chunks if stage in CHUNKED_STAGES else 1

    def begin_all(self) -> None:
        """Record every stage's key before any chunk runs; stages whose key changed start afresh."""
        for stage in STAGES:
            self.begin(stage, self.num_chunks(stage))

    def begin(self, stage: str, num_chunks: int) -> tuple[str, list[int]]:
        key = self.keys[stage]
        reset_stage(self.round, stage, {"key": key, "version": STAGE_VERSIONS[stage]}, num_chunks)
        return key, pending_chunks(self.round, stage, num_chunks)

    def result(self, stage: str, key: str, total: int, computed: int, started: float, **figures: float) -> StageResult:
        return StageResult(stage=stage, uri=self.uri, key=key, chunks_total=total, chunks_computed=computed,
                           seconds=round(time.perf_counter() - started, 3), figures=figures)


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
    from harvest_tasks.heatmap_inference import infer_heatmaps
    from harvest_tasks.tracking import tracker_state_from_heatmaps
    from harvest_tasks.video import open_frames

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


def cubes_stage(ctx: HarvestContext) -> StageResult:
    """Peaks, robust triangulation and one cube per frame (session-wide: the cube is smoothed in time)."""
    started = time.perf_counter()
    key, pending = ctx.begin("cubes", 1)
    if not pending:
        return ctx.result("cubes", key, 1, 0, started)
    cfg = ctx.config.cube
    heatmaps, rois = ctx.round["heatmaps"], ctx.round["rois"]
    num_frames, num_cameras, num_joints = heatmaps.shape[:3]
    pixels = np.empty((num_frames, num_cameras, num_joints, 2))
    scores = np.empty((num_frames, num_cameras, num_joints))
    for chunk in range(ctx.plan.num_chunks):
        local = ctx.plan.chunk(chunk)
        pixels[local], scores[local] = heatmap_peaks(heatmaps[local], rois[local])
    roi_scale = np.sqrt(np.abs(np.linalg.det(np.asarray(rois[:])[..., :2])))  # heatmap px per image px
    threshold_px = cfg.ransac_threshold_px / np.median(roi_scale, axis=1)
    points, inlier_count = triangulate_peaks(ctx.session.rig, pixels, scores, cfg.peak_threshold, threshold_px)
    cubes = place_cubes(points, inlier_count, cfg)
    chunk_frames = ctx.plan.chunk_frames
    require_array(ctx.round, "peaks", pixels.shape[:3] + (3,), np.float32, chunk_frames)[:] = np.concatenate(
        [pixels, scores[..., None]], axis=-1)
    require_array(ctx.round, "triangulated", points.shape, np.float32, chunk_frames, fill_value=np.nan)[:] = points
    require_array(ctx.round, "triangulated_inliers", inlier_count.shape, np.int8, chunk_frames)[:] = inlier_count
    require_array(ctx.round, "cubes", cubes.shape, np.float64, chunk_frames)[:] = cubes
    mark_done(ctx.round, "cubes", 1, 0)
    ctx.progress("cubes", 1, 1)
    return ctx.result("cubes", key, 1, 1, started, cube_side=float(cubes[0, 3]),
                      triangulated_fraction=float(np.mean(inlier_count >= 2)))


def _harvest_frames(ctx: HarvestContext, frames: np.ndarray, limb_lengths: np.ndarray, device: torch.device):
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


def limbs_stage(ctx: HarvestContext, max_frames: int = 48) -> StageResult:
    """The subject's limb lengths: medians over confidently triangulated frames, then refined on
    the means of the most confident PS joints of a sample of frames."""
    started = time.perf_counter()
    key, pending = ctx.begin("limbs", 1)
    if not pending:
        return ctx.result("limbs", key, 1, 0, started)
    skeleton = ctx.session.skeleton
    points = np.asarray(ctx.round["triangulated"][:], dtype=np.float64)
    inliers = np.asarray(ctx.round["triangulated_inliers"][:])
    min_views = min(3, len(ctx.session.camera_names))
    lengths, counts = estimate_limb_lengths(points, inliers >= min_views, skeleton.parents, skeleton.joint_names,
                                            ctx.config.limbs.min_confident_frames)
    sample = np.unique(np.linspace(0, ctx.plan.num_frames - 1, min(max_frames, ctx.plan.num_frames)).round().astype(int))
    device = default_device()
    for refine in range(ctx.config.limbs.refine_passes):
        means = np.empty((len(sample), skeleton.num_joints, 3))
        uncertainty = np.empty((len(sample), skeleton.num_joints))
        for i, (_, frame) in enumerate(_harvest_frames(ctx, sample, lengths, device)):
            means[i], uncertainty[i] = frame.mean, covariance_uncertainty(frame.covariance)
            ctx.progress(f"limbs (refine {refine + 1})", i + 1, len(sample))
        confident = select_most_confident(uncertainty, ctx.config.selection.fraction)
        lengths, counts = estimate_limb_lengths(means, confident, skeleton.parents, skeleton.joint_names,
                                                min(ctx.config.limbs.min_confident_frames, len(sample)))
    require_array(ctx.round, "limb_lengths", (skeleton.num_joints,), np.float64, skeleton.num_joints,
                  fill_value=np.nan)[:] = lengths
    ctx.round.attrs["limb_lengths"] = {
        f"{skeleton.joint_names[p]}-{skeleton.joint_names[c]}": round(float(lengths[c]), 5)
        for c, p in enumerate(skeleton.parents) if p >= 0
    }
    mark_done(ctx.round, "limbs", 1, 0)
    return ctx.result("limbs", key, 1, 1, started, frames_used=float(counts[counts > 0].min()))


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
        for f, frame in _harvest_frames(ctx, np.arange(local.start, local.stop), limb_lengths, device):
            i = f - local.start
            out["marginals"][i], out["marginal_origin"][i] = frame.window, frame.window_origin
            out["marginal_mass"][i], out["mean"][i], out["cov"][i] = frame.window_mass, frame.mean, frame.covariance
        for name, values in out.items():
            arrays[name][local] = values
        mark_done(ctx.round, "ps", ctx.plan.num_chunks, chunk)
        ctx.progress("ps", n + 1, len(todo))
    return ctx.result("ps", key, ctx.plan.num_chunks, len(todo), started)


def selection_stage(ctx: HarvestContext) -> StageResult:
    """Per joint type, the configured fraction of most confident joints over the session."""
    started = time.perf_counter()
    key, pending = ctx.begin("selection", 1)
    cfg = ctx.config.selection
    covariance = np.asarray(ctx.round["cov"][:], dtype=np.float64)
    if pending:
        valid = np.isfinite(covariance).all(axis=(-1, -2))
        heatmap_scores = np.asarray(ctx.round["peaks"][..., 2]).max(axis=1) if cfg.rule == "heatmap_max" else None
        selected = select(cfg.rule, cfg.fraction, covariance=covariance, heatmap_scores=heatmap_scores, valid=valid)
        require_array(ctx.round, "selected", selected.shape, bool, ctx.plan.chunk_frames)[:] = selected
        mark_done(ctx.round, "selection", 1, 0)
    selected = np.asarray(ctx.round["selected"][:])
    return ctx.result("selection", key, 1, int(bool(pending)), started, selected_fraction=float(selected.mean()))


def run_all_stages(ctx: HarvestContext) -> list[StageResult]:
    """Every stage of `ctx`'s round in this process, in order, without orchestration (benchmarks,
    tests): the keys are recorded first, as a flow's plan task does."""
    ctx.begin_all()
    stage_functions = {"heatmaps": heatmaps_stage, "cubes": cubes_stage, "limbs": limbs_stage, "ps": ps_stage,
                       "selection": selection_stage}
    return [stage_functions[stage](ctx) for stage in STAGES]


def read_round(store_uri: str, session_id: str, round_index: int = 0) -> zarr.Group:
    """A finished round, read-only; refuses rounds whose PS or selection is incomplete."""
    group = round_group(open_session(store_uri, session_id, mode="r"), round_index, create=False)
    for stage in ("ps", "selection"):
        name = f"done/{stage}"
        if name not in group or not np.asarray(group[name][:]).all():
            raise SessionError(f"session {session_id} round {round_index}: stage {stage} has not finished; run `harvest run` first")
    return group

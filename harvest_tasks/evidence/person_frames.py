"""Exact PS of every person present in a block of a round's frames, each from its own views alone
(its round's adapter's `own_views`), for the ps stage and one subject's limb refinement."""

from __future__ import annotations

import weakref
from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial

import numpy as np
import torch

from harvest_tasks.evidence.base import RoundContext
from harvest_tasks.fusion.temporal_prior import TemporalPrior
from harvest_tasks.fusion.unaries import fusion_cameras
from harvest_tasks.geometry.camera import CameraGroup
from harvest_tasks.identity.path_prediction import predicted_frames
from harvest_tasks.solve_pool import shared_map
from harvest_tasks.ps.batched import harvest_frames_dense
from harvest_tasks.ps.frame import FrameMarginals, harvest_frame
from harvest_tasks.store.reads import read_array
from storage_schemas.configs import FusionConfig, PSConfig


# A rig's fusion cameras by device, once per rig object: every person-frame solved in this process
# names the same rig (a worker gets a copy with each item, and builds them again).
_RIG_CAMERAS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _fusion_cameras(rig: CameraGroup, device: torch.device) -> list:
    by_device = _RIG_CAMERAS.setdefault(rig, {})
    if str(device) not in by_device:
        by_device[str(device)] = fusion_cameras(rig, device)
    return by_device[str(device)]


def temporal_prior(predictions: np.ndarray | None, ps: PSConfig, device: torch.device) -> TemporalPrior | None:
    """The temporal prior of predicted joints (J, 3) or (B, J, 3) under `ps`'s settings; None
    without predictions."""
    if predictions is None:
        return None
    return TemporalPrior(torch.as_tensor(predictions, dtype=torch.float32, device=device), ps.temporal_sigma,
                         ps.temporal_epsilon)


def solve_person_frame(inputs: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None],
                       rig: CameraGroup, parents: tuple[int, ...], fusion: FusionConfig, ps: PSConfig,
                       device: torch.device | str = "cpu") -> FrameMarginals:
    """harvest_frame of one person-frame's (heatmaps (C, J, H, W), rois (C, 2, 3), cube (4,),
    limb lengths (J,), predicted joints (J, 3) or None), plain arrays: the unit of work a worker
    process is given."""
    heatmaps, rois, cube, limb_lengths, predictions = inputs
    device = torch.device(device)
    return harvest_frame(torch.as_tensor(heatmaps, dtype=torch.float32, device=device),
                         torch.as_tensor(rois, dtype=torch.float32, device=device), _fusion_cameras(rig, device),
                         torch.as_tensor(cube, dtype=torch.float32, device=device), parents, limb_lengths, fusion, ps,
                         temporal_prior(predictions, ps, device))


@dataclass(frozen=True)
class PersonFrameInputs:
    """What the PS of a block of frames reads from the store: every person present in a frame with
    a cube, as jobs[k] = (row of `frames`, person) with its own views and cube."""

    frames: np.ndarray  # (F,) store-local frame indices
    jobs: list[tuple[int, int]]
    views: list[tuple[np.ndarray, np.ndarray]]  # per job: heatmaps (C, J, H, W), rois (C, 2, 3)
    cubes: np.ndarray  # (len(jobs), 4)
    predictions: np.ndarray | None  # (len(jobs), J, 3) predicted joints of the temporal prior; None: no prior


def read_predictions(ctx: RoundContext, frames: np.ndarray) -> np.ndarray:
    """The temporal prior's predicted joints (len(frames), P, J, 3) at store-local `frames`, from
    the triangulated joints of the frames around them (identity/path_prediction.py)."""
    reach = ctx.config.ps.temporal_frames
    first = max(int(frames.min()) - reach, 0)
    last = min(int(frames.max()) + reach + 1, ctx.plan.num_frames)
    around = read_array(ctx.round["triangulated"], slice(first, last))
    return predicted_frames(around, first, frames, reach)


def read_person_frames(ctx: RoundContext, frames: np.ndarray) -> PersonFrameInputs:
    """The PersonFrameInputs of store-local `frames`, each array read once."""
    evidence = ctx.evidence
    frames = np.asarray(frames)
    group = ctx.round
    cubes, present = read_array(group["cubes"], frames), read_array(group["present"], frames)
    arrays = evidence.read_view_inputs(group, frames)
    jobs = [(i, int(person)) for i in range(len(frames))
            for person in np.flatnonzero(present[i] & np.isfinite(cubes[i]).all(-1))]
    views = [evidence.own_views(arrays, i, person, ctx.config.persons) for i, person in jobs]
    predictions = None
    if ctx.config.ps.temporal_epsilon < 1 and jobs:
        predicted = read_predictions(ctx, frames)
        predictions = np.stack([predicted[i, person] for i, person in jobs])
    return PersonFrameInputs(frames, jobs, views, np.array([cubes[i, person] for i, person in jobs]).reshape(-1, 4),
                             predictions)


def harvest_person_frames(ctx: RoundContext, frames: np.ndarray, limb_lengths: np.ndarray,
                          device: torch.device, workers: int = 0) -> Iterator[tuple[int, int, FrameMarginals]]:
    """solve_person_frames of read_person_frames(ctx, frames)."""
    return solve_person_frames(ctx, read_person_frames(ctx, frames), limb_lengths, device, workers)


def solve_person_frames(ctx: RoundContext, inputs: PersonFrameInputs, limb_lengths: np.ndarray,
                        device: torch.device, workers: int = 0) -> Iterator[tuple[int, int, FrameMarginals]]:
    """Yield (local frame, person, FrameMarginals) for every job of `inputs`; limb_lengths (P, J).

    Frame by frame, the person-frames are solved in this thread and in `workers` worker processes
    (harvest_tasks/solve_pool.py), and yielded as they finish. With `ps.batch_frames` > 1 each
    person's frames are solved that many at a time by exact dense inference
    (harvest_tasks/ps/batched.py, the GPU path), person by person, in order.
    """
    parents = ctx.session.skeleton.parents
    fusion, ps = ctx.config.fusion, ctx.config.ps
    frames, jobs, cubes = inputs.frames, inputs.jobs, inputs.cubes
    if ps.batch_frames == 1:
        solve = partial(solve_person_frame, rig=ctx.session.rig, parents=parents, fusion=fusion, ps=ps,
                        device=str(device))
        items = [(*views, cube, limb_lengths[person], None if inputs.predictions is None else inputs.predictions[k])
                 for k, ((_, person), views, cube) in enumerate(zip(jobs, inputs.views, cubes))]
        for index, frame in shared_map(solve, items, workers):
            i, person = jobs[index]
            yield int(frames[i]), person, frame
        return
    for person in sorted({person for _, person in jobs}):
        # One batch holds frames of one voxel size (the shells are measured in voxels).
        by_side: dict[float, list[int]] = {}
        for k, (_, p) in enumerate(jobs):
            if p == person:
                by_side.setdefault(float(cubes[k, 3]), []).append(k)
        for same_side in by_side.values():
            for start in range(0, len(same_side), ps.batch_frames):
                batch = same_side[start:start + ps.batch_frames]
                views = torch.as_tensor(np.stack([inputs.views[k][0] for k in batch]), device=device).float()
                view_rois = torch.as_tensor(np.stack([inputs.views[k][1] for k in batch]), dtype=torch.float32,
                                            device=device)
                batch_cubes = torch.as_tensor(cubes[batch], dtype=torch.float32, device=device)
                prior = temporal_prior(None if inputs.predictions is None else inputs.predictions[batch], ps, device)
                solved = harvest_frames_dense(views, view_rois, _fusion_cameras(ctx.session.rig, device), batch_cubes,
                                              parents, limb_lengths[person], fusion, ps, prior)
                for k, frame in zip(batch, solved):
                    yield int(frames[jobs[k][0]]), person, frame

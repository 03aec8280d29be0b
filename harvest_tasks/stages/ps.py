"""Stage `ps`: unaries and exact pictorial-structures inference for every person in every frame
it is present in; marginal windows, means and covariances to the store."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import torch

from harvest_tasks.device import default_device
from harvest_tasks.fusion.unaries import fusion_cameras
from harvest_tasks.multiperson.bottom_up import person_masked_heatmaps
from harvest_tasks.multiperson.person_ps import keypoint_heatmaps
from harvest_tasks.ps.batched import harvest_frames_dense
from harvest_tasks.ps.frame import FrameMarginals, harvest_frame
from harvest_tasks.stages.context import HarvestContext, StageResult
from harvest_tasks.store.layout import mark_done, read_array
from harvest_tasks.store.rounds import member_crops
from storage_schemas.configs import PersonsConfig

# What the PS of each kind of round reads (round_evidence), frame by frame.
PS_INPUTS = {"subject": ("heatmaps", "rois"), "crops": ("crop_heatmaps", "crop_rois", "members"),
             "bottom-up": ("heatmaps", "rois", "peaks", "members", "keypoints2d"), "keypoints": ("peaks",)}


def round_evidence(group) -> str:
    """The 2D evidence a round holds (docs/formats.md, Store layout): "subject" (one subject's
    heatmaps), "crops" (a video of several people), "bottom-up" (full-frame heatmaps grouped into
    2D people) or "keypoints" (2D keypoints only)."""
    if "crop_heatmaps" in group:
        return "crops"
    if "heatmaps" in group:
        return "bottom-up" if "keypoints2d" in group else "subject"
    return "keypoints"


def person_views(evidence: str, arrays: dict[str, np.ndarray], i: int, person: int,
                 config: PersonsConfig) -> tuple[np.ndarray, np.ndarray]:
    """Heatmaps (C, J, H, W) and rois (C, 2, 3) of one person's own evidence in row `i` of the
    `arrays` (PS_INPUTS[evidence], read for a block of frames)."""
    if evidence == "subject":
        return arrays["heatmaps"][i], arrays["rois"][i]
    if evidence == "crops":
        return member_crops(arrays["crop_heatmaps"][i], arrays["crop_rois"][i], arrays["members"][i, person])
    if evidence == "bottom-up":
        others = other_people(arrays["keypoints2d"][i], arrays["members"][i, person])
        return person_masked_heatmaps(arrays["heatmaps"][i], arrays["rois"][i], arrays["peaks"][i, person], others,
                                      config.bottom_up), arrays["rois"][i]
    return keypoint_heatmaps(arrays["peaks"][i, person], config.person_heatmaps)


def harvest_frames(ctx: HarvestContext, frames: np.ndarray, limb_lengths: np.ndarray,
                   device: torch.device) -> Iterator[tuple[int, int, FrameMarginals]]:
    """Yield (local frame, person, FrameMarginals) for the store-local frame indices `frames` and
    every person present in each with a cube, reading the inputs once; limb_lengths (P, J).

    The views' evidence is the person's own alone, so no other person's joints can pull its PS:
    one subject's stored heatmaps; a multi-person video's heatmaps of the person's own crop in each
    view it is in; full-frame bottom-up heatmaps cut to the cells nearer the person's own joints
    than anyone else's; (keypoint sessions) heatmaps drawn from the person's own 2D joints.

    With `ps.batch_frames` > 1 each person's frames are solved that many at a time by exact dense
    inference (harvest_tasks/ps/batched.py, the GPU path), person by person.
    """
    cameras = fusion_cameras(ctx.session.rig, device)
    frames = np.asarray(frames)
    group = ctx.round
    cubes, present = read_array(group["cubes"], frames), read_array(group["present"], frames)
    evidence = round_evidence(group)
    arrays = {name: read_array(group[name], frames) for name in PS_INPUTS[evidence]}
    parents = ctx.session.skeleton.parents
    fusion, ps = ctx.config.fusion, ctx.config.ps
    jobs = [(i, int(person)) for i in range(len(frames))
            for person in np.flatnonzero(present[i] & np.isfinite(cubes[i]).all(-1))]

    def inputs(rows: list[int], person: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        views = [person_views(evidence, arrays, i, person, ctx.config.persons) for i in rows]
        return (torch.as_tensor(np.stack([v for v, _ in views]), device=device).float(),
                torch.as_tensor(np.stack([r for _, r in views]), dtype=torch.float32, device=device),
                torch.as_tensor(cubes[rows, person], dtype=torch.float32, device=device))

    if ps.batch_frames == 1:
        for i, person in jobs:
            views, view_rois, cube = inputs([i], person)
            yield int(frames[i]), person, harvest_frame(views[0], view_rois[0], cameras, cube[0], parents,
                                                        limb_lengths[person], fusion, ps)
        return
    for person in sorted({person for _, person in jobs}):
        rows = [i for i, p in jobs if p == person]
        # One batch holds frames of one voxel size (the shells are measured in voxels).
        by_side: dict[float, list[int]] = {}
        for i in rows:
            by_side.setdefault(float(cubes[i, person, 3]), []).append(i)
        for same_side in by_side.values():
            for start in range(0, len(same_side), ps.batch_frames):
                batch = same_side[start:start + ps.batch_frames]
                views, view_rois, batch_cubes = inputs(batch, person)
                solved = harvest_frames_dense(views, view_rois, cameras, batch_cubes, parents, limb_lengths[person],
                                              fusion, ps)
                for i, frame in zip(batch, solved):
                    yield int(frames[i]), person, frame


def other_people(people2d: np.ndarray, members: np.ndarray) -> np.ndarray:
    """(C, K, J, 3) a frame's stored 2D people `people2d` (keypoints2d) without one person's own,
    members (C,) (its row per view, -1: none): those rows NaN."""
    others = np.array(people2d, dtype=np.float64)
    views = np.flatnonzero(members >= 0)
    others[views, members[views]] = np.nan
    return others


def ps_stage(ctx: HarvestContext, chunks: list[int] | None = None) -> StageResult:
    """Unaries and exact PS for every person present in every frame; marginal windows, means and
    covariances to the store (NaN and zero where a person is absent).

    A frame with no possible pose, or a joint without evidence, is stored empty (NaN mean and
    covariance, zero marginal) and the rest go on; figures: the empty frames (a present person's
    frame without any joint) and joints found.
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
        out = {name: np.full((local.stop - local.start, *array.shape[1:]), array.fill_value, array.dtype)
               for name, array in arrays.items()}
        for f, person, frame in harvest_frames(ctx, np.arange(local.start, local.stop), limb_lengths, device):
            i = (f - local.start, person)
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

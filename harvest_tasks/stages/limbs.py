"""Stage `limbs`: each person's limb lengths, from its triangulated joints (and, for one subject,
refined on PS means)."""

from __future__ import annotations

import time

import numpy as np

from harvest_tasks.device import default_device
from harvest_tasks.multiperson.person_ps import person_limb_lengths
from harvest_tasks.ps.limbs import estimate_limb_lengths
from harvest_tasks.selection.rules import covariance_uncertainty, select_most_confident
from harvest_tasks.stages.context import HarvestContext, StageResult
from harvest_tasks.stages.ps import harvest_frames
from harvest_tasks.store.layout import mark_done, read_array


def limbs_stage(ctx: HarvestContext) -> StageResult:
    """Limb lengths (P, J), the limb from each joint's parent.

    One subject: medians over confidently triangulated frames, then refined on the means of the
    most confident PS joints of a sample of frames. Several people: each
    person's medians over its track of the limbs the association triangulated.
    """
    started = time.perf_counter()
    key, pending = ctx.begin("limbs", 1)
    if not pending:
        return ctx.result("limbs", key, 1, 0, started)
    skeleton = ctx.session.skeleton
    points = read_array(ctx.round["triangulated"]).astype(np.float64)  # (F, P, J, 3)
    if ctx.session.multi_person:
        lengths = person_limb_lengths(points, skeleton.parents)
        frames_used = float(read_array(ctx.round["present"]).sum(axis=0).min())
    else:
        subject, frames_used = _subject_limb_lengths(ctx, points[:, 0], read_array(ctx.round["triangulated_inliers"])[:, 0])
        lengths = subject[None]
    ctx.outputs("limbs")["limb_lengths"][:] = lengths
    ctx.round.attrs["limb_lengths"] = [{
        f"{skeleton.joint_names[p]}-{skeleton.joint_names[c]}": round(float(person[c]), 5)
        for c, p in enumerate(skeleton.parents) if p >= 0 and np.isfinite(person[c])
    } for person in lengths]
    mark_done(ctx.round, "limbs", 1, 0)
    return ctx.result("limbs", key, 1, 1, started, frames_used=frames_used)


def _subject_limb_lengths(ctx: HarvestContext, points: np.ndarray, inliers: np.ndarray) -> tuple[np.ndarray, float]:
    skeleton = ctx.session.skeleton
    min_views = min(3, len(ctx.session.camera_names))
    lengths, counts = estimate_limb_lengths(points, inliers >= min_views, skeleton.parents, skeleton.joint_names,
                                            ctx.config.limbs.min_confident_frames)
    sample = np.unique(np.linspace(0, ctx.plan.num_frames - 1, min(ctx.config.limbs.refine_frames, ctx.plan.num_frames)).round().astype(int))
    device = default_device()
    for refine in range(ctx.config.limbs.refine_passes):
        means = np.empty((len(sample), skeleton.num_joints, 3))
        uncertainty = np.empty((len(sample), skeleton.num_joints))
        for i, (_, _, frame) in enumerate(harvest_frames(ctx, sample, lengths[None], device)):
            with np.errstate(invalid="ignore"):  # an empty joint's NaN covariance: NaN, never confident
                means[i], uncertainty[i] = frame.mean, covariance_uncertainty(frame.covariance)
            ctx.progress(f"limbs (refine {refine + 1})", i + 1, len(sample))
        confident = select_most_confident(uncertainty, ctx.config.selection.fraction)
        lengths, counts = estimate_limb_lengths(means, confident, skeleton.parents, skeleton.joint_names,
                                                min(ctx.config.limbs.min_confident_frames, len(sample)))
    return lengths, float(counts[counts > 0].min())

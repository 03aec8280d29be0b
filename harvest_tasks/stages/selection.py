"""Stage `selection`: per person and joint type, the configured fraction of its most confident joints,
as a hard cut (`selected`) and as soft weights (`selection_weight`)."""

from __future__ import annotations

import time

import numpy as np

from harvest_tasks.selection.rules import select_per_person, selection_weights_per_person
from harvest_tasks.stages.context import HarvestContext, StageResult
from harvest_tasks.store.done import mark_done
from harvest_tasks.store.reads import read_array


def selection_stage(ctx: HarvestContext) -> StageResult:
    """Per person and joint type, the configured fraction of its most confident joints over the
    frames it is present in, so that every person gets annotations, not only the best seen one; an
    empty joint (no evidence, or no possible pose in its frame: NaN covariance) is never selected.
    Beside the cut, each joint's weight in [0, 1] (`selection.soft_band`), continuous in the
    covariances, which the annotation products carry. Figures: the selected fraction of the present
    persons' joints, the mean weight over them, and their empty frames and joints."""
    started = time.perf_counter()
    key, pending = ctx.begin("selection", 1)
    cfg = ctx.config.selection
    covariance = read_array(ctx.round["cov"]).astype(np.float64)  # (F, P, J, 3, 3)
    present = read_array(ctx.round["present"])  # (F, P)
    valid = np.isfinite(covariance).all(axis=(-1, -2))
    if pending:
        peaks = read_array(ctx.round["peaks"]) if cfg.rule == "heatmap_max" else None
        outputs = ctx.outputs("selection")
        outputs["selected"][:] = select_per_person(cfg.rule, cfg.fraction, covariance, present, peaks)
        outputs["selection_weight"][:] = selection_weights_per_person(
            cfg.rule, cfg.fraction, cfg.soft_band, covariance, present, peaks).astype(np.float32)
        mark_done(ctx.round, "selection", 1, 0)
    selected = read_array(ctx.round["selected"])
    weights = read_array(ctx.round["selection_weight"])
    present_joints = np.broadcast_to(present[..., None], valid.shape)
    return ctx.result("selection", key, 1, int(bool(pending)), started,
                      selected_fraction=float(selected[present_joints].mean()),
                      mean_weight=float(weights[present_joints].mean()),
                      empty_frames=float(((~valid).all(axis=2) & present).sum()),
                      empty_joints=float((~valid & present_joints).sum()))

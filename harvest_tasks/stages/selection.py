"""Stage `selection`: per joint type, the configured fraction of most confident joints."""

from __future__ import annotations

import time

import numpy as np

from harvest_tasks.selection.rules import select
from harvest_tasks.stages.context import HarvestContext, StageResult
from harvest_tasks.store.layout import mark_done, read_array


def selection_stage(ctx: HarvestContext) -> StageResult:
    """Per joint type, the configured fraction of most confident joints over the session; an
    empty joint (no evidence, or no possible pose in its frame: NaN covariance) is never selected.
    Figures: the selected fraction and the session's empty frames and joints."""
    started = time.perf_counter()
    key, pending = ctx.begin("selection", 1)
    cfg = ctx.config.selection
    covariance = read_array(ctx.round["cov"]).astype(np.float64)
    valid = np.isfinite(covariance).all(axis=(-1, -2))
    if pending:
        heatmap_scores = read_array(ctx.round["peaks"])[..., 2].max(axis=1) if cfg.rule == "heatmap_max" else None
        with np.errstate(invalid="ignore"):  # the determinants of empty joints' NaN covariances
            selected = select(cfg.rule, cfg.fraction, covariance=covariance, heatmap_scores=heatmap_scores, valid=valid)
        ctx.outputs("selection")["selected"][:] = selected
        mark_done(ctx.round, "selection", 1, 0)
    selected = read_array(ctx.round["selected"])
    return ctx.result("selection", key, 1, int(bool(pending)), started, selected_fraction=float(selected.mean()),
                      empty_frames=float((~valid).all(axis=1).sum()), empty_joints=float((~valid).sum()))



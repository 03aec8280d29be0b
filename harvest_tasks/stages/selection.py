"""Stage `selection`: per joint type, the configured fraction of most confident joints."""

from __future__ import annotations

import time

import numpy as np

from harvest_tasks.selection.rules import select
from harvest_tasks.stages.context import HarvestContext, StageResult
from harvest_tasks.store.layout import mark_done, require_array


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



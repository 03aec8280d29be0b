"""Stage `evidence`: the round's per-view evidence, whatever its kind (harvest_tasks/evidence):
joint heatmaps and ROIs of one subject's crops, of every person's crop in a video, full-frame maps
with each view's 2D people grouped from them, or each view's 2D people from keypoint JSON.
Computed chunk by chunk; a chunk is marked done once its arrays are stored."""

from __future__ import annotations

import time

from harvest_tasks.stages.context import HarvestContext, StageResult


def evidence_stage(ctx: HarvestContext, chunks: list[int] | None = None) -> StageResult:
    """The round's evidence arrays of the pending chunks (all, or those of `chunks`)."""
    started = time.perf_counter()
    key, todo = ctx.begin("evidence", ctx.plan.num_chunks, chunks)
    ctx.evidence.write_evidence(ctx, todo)
    return ctx.result("evidence", key, ctx.plan.num_chunks, len(todo), started)

"""Stage `cubes`: each person's 2D peaks per view, triangulated joints and a cube around them in
every frame it is present in, as the round's kind of evidence places them (harvest_tasks/evidence):
robust triangulation of one subject's heatmap peaks, smoothed in time, or each person's joints as
the association triangulated them."""

from __future__ import annotations

import time

import numpy as np

from harvest_tasks.stages.context import HarvestContext, StageResult
from harvest_tasks.store.done import mark_done
from harvest_tasks.store.reads import read_array


def cubes_stage(ctx: HarvestContext) -> StageResult:
    """Peaks (F, P, C, J, 3), triangulated joints (F, P, J, 3), their views and cubes (F, P, 4)."""
    started = time.perf_counter()
    key, pending = ctx.begin("cubes", 1)
    if not pending:
        return ctx.result("cubes", key, 1, 0, started)
    found = ctx.evidence.place_cubes(ctx)
    outputs = ctx.outputs("cubes")
    for name, values in found.items():
        outputs[name][:] = values
    mark_done(ctx.round, "cubes", 1, 0)
    ctx.progress("cubes", 1, 1)
    cubes, inliers = found["cubes"], found["triangulated_inliers"]
    present = read_array(ctx.round["present"])
    return ctx.result("cubes", key, 1, 1, started, cube_side=float(np.nanmedian(cubes[..., 3])),
                      triangulated_fraction=float(np.mean(inliers[present] >= 2)))

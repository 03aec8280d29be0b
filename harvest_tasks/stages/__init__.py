"""The harvest stages as plain functions over the store: each reads its inputs from the session
store, writes its outputs chunk by chunk, marks a chunk done only after its outputs are written,
and returns a small StageResult. A stage whose key (inputs' content hash, config, code version)
is unchanged and whose chunks are all done returns at once. The Prefect layer in flows/ only wires
these together. The stages, their keys and their chunks: docs/architecture.md, Stages.
"""

from __future__ import annotations

from collections.abc import Callable

from harvest_tasks.stages.context import (
    CHUNKED_STAGES,
    STAGE_VERSIONS,
    STAGES,
    HarvestContext,
    Progress,
    StageResult,
)
from harvest_tasks.stages.cubes import cubes_stage
from harvest_tasks.stages.heatmaps import heatmaps_stage
from harvest_tasks.stages.inputs import HeatmapError
from harvest_tasks.stages.limbs import limbs_stage
from harvest_tasks.stages.ps import ps_stage
from harvest_tasks.stages.selection import selection_stage

# The registry the flow and run_all_stages look stages up in, in pipeline order.
STAGE_FUNCTIONS: dict[str, Callable[..., StageResult]] = {
    "heatmaps": heatmaps_stage, "cubes": cubes_stage, "limbs": limbs_stage, "ps": ps_stage, "selection": selection_stage,
}
assert tuple(STAGE_FUNCTIONS) == STAGES


def run_all_stages(ctx: HarvestContext) -> list[StageResult]:
    """Every stage of `ctx`'s round in this process, in order, without orchestration (benchmarks,
    tests): the keys are recorded first, as a flow's plan task does."""
    ctx.begin_all()
    return [STAGE_FUNCTIONS[stage](ctx) for stage in STAGES]


__all__ = [
    "CHUNKED_STAGES", "STAGES", "STAGE_FUNCTIONS", "STAGE_VERSIONS", "HarvestContext", "HeatmapError", "Progress",
    "StageResult", "cubes_stage", "heatmaps_stage", "limbs_stage", "ps_stage", "run_all_stages",
    "selection_stage",
]

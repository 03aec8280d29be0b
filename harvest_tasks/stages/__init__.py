"""The harvest stages as plain functions over the store: each reads its inputs from the session
store, writes its outputs chunk by chunk, marks a chunk done only after its outputs are written,
and returns a small StageResult. A stage whose key (inputs' content hash, config, code version)
is unchanged and whose chunks are all done returns at once. The Prefect layer in flows/ only wires
these together. The stages, their keys and their chunks: docs/architecture.md, Stages.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from harvest_tasks.stages.context import (
    CHUNKED_STAGES,
    STAGE_VERSIONS,
    STAGES,
    HarvestContext,
    Progress,
    StageResult,
)

if TYPE_CHECKING:
    from collections.abc import Callable

# Where each stage function lives. The stage modules (and torch with them) are imported on first
# use: a run that finds its session finished in the store needs the context only.
_STAGE_FUNCTIONS = {
    "evidence": ("harvest_tasks.stages.evidence", "evidence_stage"),
    "persons": ("harvest_tasks.stages.persons", "persons_stage"),
    "cubes": ("harvest_tasks.stages.cubes", "cubes_stage"),
    "limbs": ("harvest_tasks.stages.limbs", "limbs_stage"),
    "ps": ("harvest_tasks.stages.ps", "ps_stage"),
    "selection": ("harvest_tasks.stages.selection", "selection_stage"),
}
assert tuple(_STAGE_FUNCTIONS) == STAGES


def stage_functions() -> dict[str, Callable[..., StageResult]]:
    """The registry the flow and run_all_stages look stages up in, in pipeline order: one dict
    for the process (also `STAGE_FUNCTIONS`), built on first use."""
    registry = globals().get("STAGE_FUNCTIONS")
    if registry is None:
        registry = globals()["STAGE_FUNCTIONS"] = {
            stage: getattr(importlib.import_module(module), name) for stage, (module, name) in _STAGE_FUNCTIONS.items()}
    return registry


def __getattr__(name: str):
    if name == "STAGE_FUNCTIONS":
        return stage_functions()
    for module, function in _STAGE_FUNCTIONS.values():
        if name == function:
            return getattr(importlib.import_module(module), function)
    if name == "HeatmapError":
        from harvest_tasks.evidence.heatmap_checks import HeatmapError

        return HeatmapError
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def run_all_stages(ctx: HarvestContext) -> list[StageResult]:
    """Every stage of `ctx`'s round in this process, in order, without orchestration (benchmarks,
    tests): the keys are recorded first, as a flow's plan task does."""
    ctx.begin_all()
    return [function(ctx) for function in stage_functions().values()]


__all__ = [
    "CHUNKED_STAGES", "STAGES", "STAGE_FUNCTIONS", "STAGE_VERSIONS", "HarvestContext", "HeatmapError", "Progress",
    "StageResult", "cubes_stage", "evidence_stage", "limbs_stage", "persons_stage", "ps_stage", "run_all_stages",
    "selection_stage", "stage_functions",
]

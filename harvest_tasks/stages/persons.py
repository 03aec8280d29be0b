"""Stage `persons`: the people of the round and their identities over time, as the round's kind of
evidence finds them (harvest_tasks/evidence): one subject present in every frame, or each view's
2D people associated across views frame by frame and tracked. Writes the `persons` table, each
person's presence, its member 2D person per view and its triangulated joints, then creates the
person stages' arrays, whose person axis is known from here on. Several people's table carries
how their identities were made (its `lineage` attribute, harvest_tasks/store/lineage.py).
"""

from __future__ import annotations

import time

from harvest_tasks.stages.context import HarvestContext, StageResult
from harvest_tasks.store.done import mark_done
from harvest_tasks.store.lineage import LINEAGE_ATTRIBUTE
from harvest_tasks.store.reads import read_array
from harvest_tasks.store.schema import PERSON_STAGES


def persons_stage(ctx: HarvestContext) -> StageResult:
    """Find the round's people and store the persons table."""
    started = time.perf_counter()
    key, pending = ctx.begin("persons", 1)
    if pending:
        found = ctx.evidence.find_people(ctx)
        lineage = found.pop(LINEAGE_ATTRIBUTE, None)
        outputs = ctx.outputs("persons", replace=True, persons=len(found["persons"]))
        for name, values in found.items():
            outputs[name][:] = values
        # The table may be an earlier run's, reopened: its lineage goes with it or is replaced.
        if lineage is None:
            outputs["persons"].attrs.pop(LINEAGE_ATTRIBUTE, None)
        else:
            outputs["persons"].attrs[LINEAGE_ATTRIBUTE] = lineage
        mark_done(ctx.round, "persons", 1, 0)
        ctx.create_outputs(PERSON_STAGES[1:])
        ctx.progress("persons", 1, 1)
    table = read_array(ctx.round["persons"])
    return ctx.result("persons", key, 1, int(bool(pending)), started, persons=float(len(table)),
                      mean_frames_present=float(table[:, 3].mean()))

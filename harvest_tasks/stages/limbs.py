"""Stage `limbs`: each person's limb lengths (P, J), the limb from each joint's parent, as the
round's kind of evidence measures them (harvest_tasks/evidence): one subject's refined on the PS
means of its most confident joints, several people's medians over their tracks."""

from __future__ import annotations

import time

import numpy as np

from harvest_tasks.stages.context import HarvestContext, StageResult
from harvest_tasks.store.done import mark_done


def limbs_stage(ctx: HarvestContext) -> StageResult:
    """Limb lengths to the store, and per person by limb name in the round's attributes."""
    started = time.perf_counter()
    key, pending = ctx.begin("limbs", 1)
    if not pending:
        return ctx.result("limbs", key, 1, 0, started)
    skeleton = ctx.session.skeleton
    lengths, frames_used = ctx.evidence.limb_lengths(ctx)
    ctx.outputs("limbs")["limb_lengths"][:] = lengths
    ctx.round.attrs["limb_lengths"] = [{
        f"{skeleton.joint_names[p]}-{skeleton.joint_names[c]}": round(float(person[c]), 5)
        for c, p in enumerate(skeleton.parents) if p >= 0 and np.isfinite(person[c])
    } for person in lengths]
    mark_done(ctx.round, "limbs", 1, 0)
    return ctx.result("limbs", key, 1, 1, started, frames_used=frames_used)

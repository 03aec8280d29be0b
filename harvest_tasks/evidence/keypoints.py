"""Evidence `keypoints`: every view's 2D people as the session's keypoint JSON gives them
(`keypoints2d`), read and checked when the session loads. A person's views are Gaussian heatmaps
drawn from its own 2D joints in its member views, in a square crop around them
(multiperson/person_ps.py, keypoint_heatmaps)."""

from __future__ import annotations

import numpy as np
import zarr

from harvest_tasks.evidence.base import RoundContext
from harvest_tasks.evidence.people import SeveralPeople, keypoints2d_array
from harvest_tasks.store.schema import ArraySpec
from storage_schemas.configs import PersonsConfig


class Keypoints(SeveralPeople):
    kind = "keypoints"
    evidence_names = ("keypoints2d",)
    view_inputs = ("peaks",)
    no_person_hint = "check the calibration's units and the keypoint layout"

    def evidence_arrays(self, ctx: RoundContext) -> dict[str, ArraySpec]:
        return keypoints2d_array(ctx)

    def write_evidence(self, ctx: RoundContext, todo: list[int]) -> None:
        from harvest_tasks.store.done import mark_done

        keypoints2d = ctx.outputs("evidence")["keypoints2d"]
        for n, chunk in enumerate(todo):
            local = ctx.plan.chunk(chunk)
            keypoints2d[local] = ctx.session.keypoints[ctx.plan.start + local.start:ctx.plan.start + local.stop]
            mark_done(ctx.round, "evidence", ctx.plan.num_chunks, chunk)
            ctx.progress("keypoints", n + 1, len(todo))

    def evidence_digest(self, ctx: RoundContext) -> str:
        return "keypoints"

    def own_views(self, arrays: dict[str, np.ndarray], i: int, person: int,
                  config: PersonsConfig) -> tuple[np.ndarray, np.ndarray]:
        from harvest_tasks.multiperson.person_ps import keypoint_heatmaps

        return keypoint_heatmaps(arrays["peaks"][i, person], config.person_heatmaps)

    def person_rois(self, group: zarr.Group, person: int, frames=slice(None)) -> np.ndarray | None:
        return None


EVIDENCE = Keypoints()

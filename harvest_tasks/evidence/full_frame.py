"""Evidence `full-frame`: the session's own full-frame heatmaps, every person's peaks in one map
per view, as bottom-up models give them. The first stage also finds the people in 3D from the rig's
geometry and gives each view's peaks to them (`keypoints2d`, multiperson/bottom_up.py), frame after
frame; with `assembly = "torso"` each frame follows the people of the one before within its chunk
(a chunk starts afresh, so that its people do not depend on which chunks ran before it). A person's views are the
full-frame heatmaps cut to the cells nearer its own joints than anyone else's, on a crop around it."""

from __future__ import annotations

import numpy as np
import zarr

from harvest_tasks.evidence.base import RoundContext
from harvest_tasks.evidence.heatmap_sources import write_heatmap_chunks
from harvest_tasks.evidence.people import SeveralPeople, keypoints2d_array, other_people
from harvest_tasks.evidence.subject import heatmap_arrays
from harvest_tasks.session.loading import SessionError
from harvest_tasks.store.schema import ArraySpec
from storage_schemas.configs import PersonsConfig


class FullFrame(SeveralPeople):
    kind = "full-frame"
    evidence_names = ("heatmaps", "rois", "keypoints2d")
    view_inputs = ("heatmaps", "rois", "peaks", "members", "keypoints2d")

    def evidence_arrays(self, ctx: RoundContext) -> dict[str, ArraySpec]:
        return {**heatmap_arrays(ctx), **keypoints2d_array(ctx)}

    def write_evidence(self, ctx: RoundContext, todo: list[int]) -> None:
        from harvest_tasks.geometry.capture import shared_view_fraction

        if shared_view_fraction(ctx.session.rig) == 0:
            raise SessionError(f"session {ctx.session.session_id}: no two cameras of the calibration see any common "
                               "space, so nobody can be found in 3D: check its rotations, units and image sizes")
        most = ctx.session.max_view_people
        write_heatmap_chunks(ctx, todo, lambda heatmaps, rois: grouped_people(ctx, heatmaps, rois, most))

    def evidence_digest(self, ctx: RoundContext) -> str:
        return f"bottom-up {ctx.config.persons.bottom_up.digest()}"

    def own_views(self, arrays: dict[str, np.ndarray], i: int, person: int,
                  config: PersonsConfig) -> tuple[np.ndarray, np.ndarray]:
        from harvest_tasks.multiperson.bottom_up import person_crop_heatmaps

        others = other_people(arrays["keypoints2d"][i], arrays["members"][i, person])
        return person_crop_heatmaps(arrays["heatmaps"][i], arrays["rois"][i], arrays["peaks"][i, person], others,
                                    config.bottom_up, config.person_heatmaps)

    def person_rois(self, group: zarr.Group, person: int, frames=slice(None)) -> np.ndarray | None:
        from harvest_tasks.store.reads import read_array

        return np.asarray(read_array(group["rois"], frames), np.float64)


def grouped_people(ctx: RoundContext, heatmaps: np.ndarray, rois: np.ndarray, most: int) -> np.ndarray:
    """(F, C, K, J, 3) each view's 2D people of full-frame heatmaps (F, C, J, H, W) and their rois
    (F, C, 2, 3) of one chunk, found in 3D frame after frame (each passed the one before's people,
    for the torso assembly to follow); at most `most` per view, those with the most joints."""
    from harvest_tasks.multiperson.bottom_up import bottom_up_people, joint_candidates

    cfg = ctx.config.persons.bottom_up
    session = ctx.session
    people2d = np.full((*heatmaps.shape[:2], most, heatmaps.shape[2], 3), np.nan, np.float32)
    previous = None
    for f in range(len(heatmaps)):
        candidates = [joint_candidates(heatmaps[f, c].astype(np.float32), rois[f, c], cfg.min_score, cfg.nms_radius,
                                       cfg.max_candidates)
                      for c in range(heatmaps.shape[1])]
        views, previous = bottom_up_people(candidates, session.rig, session.skeleton, cfg, previous)
        for view, people in enumerate(views):
            order = np.argsort(-np.isfinite(people[..., 0]).sum(-1), kind="stable")[:most]
            people2d[f, view, :len(order)] = people[order]
    return people2d


EVIDENCE = FullFrame()

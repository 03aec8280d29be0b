"""Evidence `full-frame`: the session's own full-frame heatmaps, every person's peaks in one map
per view, as bottom-up models give them. The first stage finds the people in 3D from the rig's
geometry and gives each view's peaks to them (`keypoints2d`, multiperson/bottom_up.py), frame after
frame; with `assembly = "torso"` each frame follows the people of the one before within its chunk
(a chunk starts afresh, so that its people do not depend on which chunks ran before it). It then
cuts each view's 2D person a crop of the maps, the cells nearer its own joints than anyone else's
(`view_people_crops`), and stores the crops, not the full-frame maps: the PS reads a person's
S^2 cells per map, and the round holds a few crops per view instead of a copy of every frame."""

from __future__ import annotations

import numpy as np
import torch

from harvest_tasks.evidence.base import RoundContext
from harvest_tasks.evidence.people import PeopleCrops, keypoints2d_array
from harvest_tasks.session.loading import SessionError
from harvest_tasks.store.schema import ArraySpec
from storage_schemas.configs import PersonsConfig


class FullFrame(PeopleCrops):
    kind = "full-frame"
    evidence_names = ("keypoints2d", "crop_heatmaps", "crop_rois")

    def evidence_arrays(self, ctx: RoundContext) -> dict[str, ArraySpec]:
        session = ctx.session
        frames, cameras, most = ctx.plan.num_frames, len(session.camera_names), session.max_view_people
        size = ctx.config.persons.person_heatmaps.heatmap_size
        return {**keypoints2d_array(ctx),
                "crop_heatmaps": ArraySpec((frames, cameras, most, session.skeleton.num_joints, size, size), np.float16),
                "crop_rois": ArraySpec((frames, cameras, most, 2, 3), np.float64, np.nan)}

    def write_evidence(self, ctx: RoundContext, todo: list[int]) -> None:
        from harvest_tasks.evidence.heatmap_checks import read_external_chunk
        from harvest_tasks.geometry.capture_volume import shared_view_fraction
        from harvest_tasks.store.done import mark_done

        session = ctx.session
        if shared_view_fraction(session.rig) == 0:
            raise SessionError(f"session {session.session_id}: no two cameras of the calibration see any common "
                               "space, so nobody can be found in 3D: check its rotations, units and image sizes")
        outputs = ctx.outputs("evidence")
        floor = ctx.config.heatmaps.noise_floor
        for n, chunk in enumerate(todo):
            local = ctx.plan.chunk(chunk)
            heatmaps, rois = read_external_chunk(session.external_heatmaps, ctx.plan, local,
                                                 session.external_camera_map, session.external_joint_map)
            people2d, grouped = grouped_people(ctx, heatmaps, rois, session.max_view_people)
            crops, crop_rois = people_crops(heatmaps, rois, people2d, grouped, ctx.config.persons)
            crops[crops < floor] = 0
            outputs["keypoints2d"][local] = people2d
            # torch converts to float16 in hardware, numpy value by value (ten times slower).
            outputs["crop_heatmaps"][local] = torch.from_numpy(crops).half().numpy()
            outputs["crop_rois"][local] = crop_rois
            mark_done(ctx.round, "evidence", ctx.plan.num_chunks, chunk)
            ctx.progress("evidence", n + 1, len(todo))

    def evidence_digest(self, ctx: RoundContext) -> str:
        persons = ctx.config.persons
        return f"bottom-up {persons.bottom_up.digest()} crops {persons.person_heatmaps.digest()}"


def grouped_people(ctx: RoundContext, heatmaps: np.ndarray, rois: np.ndarray,
                   most: int) -> tuple[np.ndarray, np.ndarray]:
    """(F, C, K, J, 3) each view's 2D people of full-frame heatmaps (F, C, J, H, W) and their rois
    (F, C, 2, 3) of one chunk, found in 3D frame after frame (each passed the one before's people,
    for the torso assembly to follow); at most `most` per view, those with the most joints; and
    grouped (F, C, K, J) bool, which joints of each one's person the grouping found in 3D."""
    from harvest_tasks.multiperson.bottom_up import bottom_up_frame, seen_in_views
    from harvest_tasks.multiperson.full_frame_peaks import joint_candidates

    cfg = ctx.config.persons.bottom_up
    session = ctx.session
    people2d = np.full((*heatmaps.shape[:2], most, heatmaps.shape[2], 3), np.nan, np.float32)
    grouped = np.zeros((*heatmaps.shape[:2], most, heatmaps.shape[2]), bool)
    previous = None
    for f in range(len(heatmaps)):
        candidates = [joint_candidates(heatmaps[f, c], rois[f, c], cfg.min_score, cfg.nms_radius,
                                       cfg.max_candidates)
                      for c in range(heatmaps.shape[1])]
        frame_people, previous = bottom_up_frame(candidates, session.rig, session.skeleton, cfg, previous)
        found = np.isfinite(previous).all(-1)  # (K, J)
        seen = seen_in_views(frame_people, cfg)  # (C, K)
        for view, people in enumerate(frame_people):
            rows = np.flatnonzero(seen[view])
            order = rows[np.argsort(-np.isfinite(people[rows, :, 0]).sum(-1), kind="stable")[:most]]
            people2d[f, view, :len(order)] = people[order]
            grouped[f, view, :len(order)] = found[order]
    return people2d, grouped


def people_crops(heatmaps: np.ndarray, rois: np.ndarray, people2d: np.ndarray, grouped: np.ndarray,
                 config: PersonsConfig) -> tuple[np.ndarray, np.ndarray]:
    """Every view's 2D people's crops of one chunk: heatmaps (F, C, J, H, W), rois (F, C, 2, 3),
    people2d (F, C, K, J, 3) and grouped (F, C, K, J) (`grouped_people`) -> crops (F, C, K, J,
    S, S) float32, zero past a view's people, and their rois (F, C, K, 2, 3), NaN there
    (`view_people_crops`)."""
    from harvest_tasks.multiperson.full_frame_crops import view_people_crops

    size = config.person_heatmaps.heatmap_size
    crops = np.zeros((*people2d.shape[:4], size, size), np.float32)
    crop_rois = np.full((*people2d.shape[:3], 2, 3), np.nan)
    for f, view in zip(*np.nonzero(np.isfinite(people2d[..., :2]).all(-1).any(axis=(-1, -2)))):
        view_crops, view_rois = view_people_crops(heatmaps[f, view], rois[f, view], people2d[f, view],
                                                  config.bottom_up, config.person_heatmaps, grouped[f, view])
        crops[f, view], crop_rois[f, view] = view_crops, view_rois
    return crops, crop_rois


EVIDENCE = FullFrame()

"""Stage `cubes`: heatmap peaks, their robust triangulation and one cube per frame."""

from __future__ import annotations

import time

import numpy as np

from harvest_tasks.fusion.cube import place_cubes, triangulate_peaks
from harvest_tasks.fusion.peaks import heatmap_peaks
from harvest_tasks.stages.context import HarvestContext, StageResult
from harvest_tasks.store.layout import mark_done, read_array


def cubes_stage(ctx: HarvestContext) -> StageResult:
    """Peaks, robust triangulation and one cube per frame (session-wide: the cube is smoothed in time)."""
    started = time.perf_counter()
    key, pending = ctx.begin("cubes", 1)
    if not pending:
        return ctx.result("cubes", key, 1, 0, started)
    cfg = ctx.config.cube
    heatmaps, rois = ctx.round["heatmaps"], ctx.round["rois"]
    num_frames, num_cameras, num_joints = heatmaps.shape[:3]
    pixels = np.empty((num_frames, num_cameras, num_joints, 2))
    scores = np.empty((num_frames, num_cameras, num_joints))
    all_rois = read_array(rois)
    for chunk in range(ctx.plan.num_chunks):
        local = ctx.plan.chunk(chunk)
        pixels[local], scores[local] = heatmap_peaks(read_array(heatmaps, local), all_rois[local])
    roi_scale = np.sqrt(np.abs(np.linalg.det(all_rois[..., :2])))  # heatmap px per image px
    threshold_px = cfg.ransac_threshold_px / np.median(roi_scale, axis=1)
    points, inlier_count = triangulate_peaks(ctx.session.rig, pixels, scores, cfg.peak_threshold, threshold_px)
    cubes = place_cubes(points, inlier_count, cfg)
    outputs = ctx.outputs("cubes")
    outputs["peaks"][:] = np.concatenate([pixels, scores[..., None]], axis=-1)
    outputs["triangulated"][:] = points
    outputs["triangulated_inliers"][:] = inlier_count
    outputs["cubes"][:] = cubes
    mark_done(ctx.round, "cubes", 1, 0)
    ctx.progress("cubes", 1, 1)
    return ctx.result("cubes", key, 1, 1, started, cube_side=float(cubes[0, 3]),
                      triangulated_fraction=float(np.mean(inlier_count >= 2)))



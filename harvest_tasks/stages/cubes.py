"""Stage `cubes`: each person's 2D joints per view, triangulated joints and cube per frame.

One subject (`persons = 1`, a heatmaps.zarr of person crops): heatmap peaks, their robust
triangulation and one cube per frame, smoothed in time. Several people: each person's own 2D
joints in its member views, its joints as the association triangulated them and a cube around
them where it is present.
"""

from __future__ import annotations

import time

import numpy as np

from harvest_tasks.fusion.cube import place_cubes, triangulate_peaks
from harvest_tasks.fusion.peaks import heatmap_peaks
from harvest_tasks.multiperson.person_ps import person_cube
from harvest_tasks.stages.context import HarvestContext, StageResult
from harvest_tasks.store.layout import mark_done, read_array


def cubes_stage(ctx: HarvestContext) -> StageResult:
    """Peaks (F, P, C, J, 3), triangulated joints (F, P, J, 3), their views and cubes (F, P, 4)."""
    started = time.perf_counter()
    key, pending = ctx.begin("cubes", 1)
    if not pending:
        return ctx.result("cubes", key, 1, 0, started)
    found = _person_cubes(ctx) if ctx.session.multi_person else _subject_cubes(ctx)
    outputs = ctx.outputs("cubes")
    for name, values in found.items():
        outputs[name][:] = values
    mark_done(ctx.round, "cubes", 1, 0)
    ctx.progress("cubes", 1, 1)
    cubes, inliers = found["cubes"], found["triangulated_inliers"]
    present = read_array(ctx.round["present"])
    return ctx.result("cubes", key, 1, 1, started, cube_side=float(np.nanmedian(cubes[..., 3])),
                      triangulated_fraction=float(np.mean(inliers[present] >= 2)))


def _subject_cubes(ctx: HarvestContext) -> dict[str, np.ndarray]:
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
    return {"peaks": np.concatenate([pixels, scores[..., None]], axis=-1)[:, None],
            "triangulated": points[:, None], "triangulated_inliers": inlier_count[:, None],
            "cubes": place_cubes(points, inlier_count, cfg)[:, None]}


def _person_cubes(ctx: HarvestContext) -> dict[str, np.ndarray]:
    keypoints2d = read_array(ctx.round["keypoints2d"])  # (F, C, K, J, 3)
    members = read_array(ctx.round["members"]).astype(np.int64)  # (F, P, C)
    joints = read_array(ctx.round["person_joints"]).astype(np.float64)
    present = read_array(ctx.round["present"])
    frames, cameras = np.meshgrid(np.arange(members.shape[0]), np.arange(members.shape[2]), indexing="ij")
    peaks = keypoints2d[frames[:, None], cameras[:, None], np.maximum(members, 0)]  # (F, P, C, J, 3)
    peaks[members < 0] = np.nan
    side = ctx.config.persons.person_heatmaps.cube_side
    cubes = np.full(present.shape + (4,), np.nan)
    for f, p in zip(*np.nonzero(present)):
        cubes[f, p] = person_cube(joints[f, p], side)
    return {"peaks": peaks, "triangulated": joints, "triangulated_inliers": read_array(ctx.round["person_views"]),
            "cubes": cubes}

"""Fusion + PS at 64^3, 17 joints, 4 cameras (`harvest bench ps`): frames/s on synthetic frames
with detector-like failures, against exact dense inference (every voxel evaluated, dense FFT
messages, float64) and a direct shell-sum implementation, all measured in the same run; and, at
each coarse stride of `STRIDES`, frames/s and the deviation of the means and of the per-joint
uncertainty from exact dense inference (the bound of `fusion.coarse_stride`, docs/method.md, Fast
exact inference). Prints one JSON object."""

from __future__ import annotations

import json
import os
import time

import numpy as np
import torch

from harvest_tasks.device import default_device
from harvest_tasks.fusion.unaries import fusion_cameras
from harvest_tasks.ps.batched import harvest_frames_dense
from harvest_tasks.ps.frame import frame_marginals, frame_unaries, harvest_frame
from harvest_tasks.selection.rules import covariance_uncertainty
from storage_schemas.configs import FusionConfig, PSConfig, exact_dense
from storage_schemas.skeleton import load_skeleton

# The coarse strides compared in every run: 2, the default, and 4, which issue 30 weighed.
STRIDES = (2, 4)


def synthetic_frames(num_frames: int, num_cameras: int, seed: int = 0):
    from harvest_tasks.geometry.camera import random_rig
    from harvest_tasks.synthetic import scenes as synthetic

    skeleton = load_skeleton("coco17")
    rng = np.random.default_rng(seed)
    rig = random_rig(num_cameras, radius=4.5, height=1.6, seed=seed, target=(0.0, 0.0, 0.9))
    truth = synthetic.walking_sequence(num_frames, 30.0, skeleton, seed=seed)
    pixels = rig.project(truth)
    frames = []
    for f in range(num_frames):
        rois = np.stack([synthetic.person_roi(pixels[c, f], 64) for c in range(num_cameras)])
        heatmaps = np.stack([
            synthetic.render_heatmaps(synthetic.apply_affine(rois[c], pixels[c, f]), 64, skeleton,
                                      synthetic.DetectorFailures(), rng)
            for c in range(num_cameras)])
        lo, hi = truth[f].min(axis=0), truth[f].max(axis=0)
        frames.append((heatmaps.astype(np.float32), rois, np.array([*((lo + hi) / 2), 2.2])))
    limb_lengths = np.array([np.linalg.norm(truth[0, j] - truth[0, p]) if p >= 0 else np.nan
                             for j, p in enumerate(skeleton.parents)])
    return rig, skeleton, frames, limb_lengths


def uncertainty_mm(covariance: np.ndarray) -> np.ndarray:
    """(..., 3, 3) covariances in m^2 -> (...) det^(1/6) in mm: the selection's per-joint uncertainty
    (the determinant, harvest_tasks/selection/rules.py) as a length, the geometric mean of the
    three standard deviations; it ranks joints as the determinant does."""
    return 1000 * covariance_uncertainty(covariance) ** (1 / 6)


def deviations(means: np.ndarray, covariances: np.ndarray, exact_means: np.ndarray,
               exact_covariances: np.ndarray) -> dict:
    """means (F, J, 3) m and covariances (F, J, 3, 3) m^2 against exact dense inference's -> the
    largest and the median, over the F x J joint-frames, of the distance between the means and of
    the difference of the uncertainties (`uncertainty_mm`), in mm."""
    means_mm = 1000 * np.linalg.norm(means - exact_means, axis=-1)
    uncertainty = np.abs(uncertainty_mm(covariances) - uncertainty_mm(exact_covariances))
    return {"means_max_mm": round(float(means_mm.max()), 4), "means_median_mm": round(float(np.median(means_mm)), 4),
            "uncertainty_max_mm": round(float(uncertainty.max()), 4),
            "uncertainty_median_mm": round(float(np.median(uncertainty)), 4)}


def bench_ps(num_frames: int = 20, num_cameras: int = 4, grid_size: int = 64, batch: int = 0,
             device: str | None = None) -> dict:
    """batch > 0 adds the batched arm: the same frames solved `batch` at a time by exact dense
    inference (ps/batched.py, the GPU path), its frames/s and its error against the float64 frame-by-
    frame exact dense inference."""
    device = default_device(device)
    rig, skeleton, frames, limb_lengths = synthetic_frames(num_frames, num_cameras)
    cameras = fusion_cameras(rig, device)
    fusion, ps = FusionConfig(grid_size=grid_size), PSConfig()

    def tensors(frame, dtype=torch.float32):
        heatmaps, rois, cube = frame
        return (torch.as_tensor(heatmaps, device=device, dtype=dtype), torch.as_tensor(rois, device=device, dtype=dtype),
                torch.as_tensor(cube, device=device, dtype=dtype))

    # Every stride solves every frame, the strides taking turns frame by frame so that a change in
    # the machine's speed during the run falls on all of them alike.
    strides = sorted({*STRIDES, fusion.coarse_stride})
    by_stride = {stride: fusion.model_copy(update={"coarse_stride": stride}) for stride in strides}
    for stride_fusion in by_stride.values():
        harvest_frame(*tensors(frames[0])[:2], cameras, tensors(frames[0])[2], skeleton.parents, limb_lengths,
                      stride_fusion, ps)
    solved = {stride: [] for stride in strides}
    seconds = {stride: [] for stride in strides}
    for index, frame in enumerate(frames):
        heatmaps, rois, cube = tensors(frame)
        for stride in strides[::-1] if index % 2 else strides:
            started = time.perf_counter()
            result = harvest_frame(heatmaps, rois, cameras, cube, skeleton.parents, limb_lengths, by_stride[stride], ps)
            if device.type == "cuda":
                torch.cuda.synchronize()
            seconds[stride].append(time.perf_counter() - started)
            solved[stride].append(result)
    fast_means = [result.mean for result in solved[fusion.coarse_stride]]

    exact_fusion, exact_ps = exact_dense(fusion, ps)
    cameras64 = fusion_cameras(rig, device, torch.float64)
    errors, dense_seconds, exact_solved = [], [], []
    for frame, fast_mean in zip(frames, fast_means):
        heatmaps, rois, cube = tensors(frame, torch.float64)
        started = time.perf_counter()
        exact = harvest_frame(heatmaps, rois, cameras64, cube, skeleton.parents, limb_lengths, exact_fusion, exact_ps)
        dense_seconds.append(time.perf_counter() - started)
        errors.append(np.linalg.norm(exact.mean - fast_mean, axis=-1).max())
        exact_solved.append(exact)
    exact_means = [exact.mean for exact in exact_solved]
    exact_covariances = np.stack([exact.covariance for exact in exact_solved])
    strides_figures = [
        {"coarse_stride": stride, "frames_per_s": round(1.0 / float(np.median(seconds[stride])), 2),
         "ms_per_frame_median": round(1000 * float(np.median(seconds[stride])), 1),
         **deviations(np.stack([r.mean for r in solved[stride]]), np.stack([r.covariance for r in solved[stride]]),
                      np.stack(exact_means), exact_covariances)}
        for stride in strides]

    # The direct shell-sum reference: dense unaries, PS messages as explicit sums over the shell.
    heatmaps, rois, cube = tensors(frames[0])
    voxel = float(cube[3]) / grid_size
    started = time.perf_counter()
    lengths = torch.as_tensor(np.nan_to_num(limb_lengths) / voxel)
    unaries = frame_unaries(heatmaps, rois, cameras, cube, skeleton.parents, lengths, exact_fusion, ps)
    frame_marginals(unaries, skeleton.parents, lengths, ps.model_copy(update={"method": "direct"}))
    direct_seconds = time.perf_counter() - started

    batched = batched_arm(frames, cameras, skeleton, limb_lengths, fusion, batch, exact_means) if batch > 0 else {}
    per_frame = float(np.median(seconds[fusion.coarse_stride]))
    return {**batched,
        "grid": grid_size, "joints": skeleton.num_joints, "cameras": num_cameras, "frames": num_frames,
        "device": str(device), "threads": torch.get_num_threads(),
        "frames_per_s": round(1.0 / per_frame, 2), "ms_per_frame_median": round(1000 * per_frame, 1),
        "coarse_stride": fusion.coarse_stride,
        "ms_per_frame_p90": round(1000 * float(np.percentile(seconds[fusion.coarse_stride], 90)), 1),
        "exact_dense_ms_per_frame": round(1000 * float(np.median(dense_seconds)), 1),
        "direct_ms_per_frame": round(1000 * direct_seconds, 1),
        "direct_speedup": round(direct_seconds / per_frame, 1),
        "max_marginal_error": round(1000 * float(max(errors)), 4),
        "median_marginal_error": round(1000 * float(np.median(errors)), 4),
        "max_marginal_error_unit": "mm (marginal means, fast path vs exact dense inference)",
        "voxel_mm": round(1000 * 2.2 / grid_size, 1),
        "strides": strides_figures,
        "strides_unit": "mm against exact dense inference, largest and median over the joint-frames: the distance "
                        "between the means, the difference of the uncertainties det(cov)^(1/6) (the selection's)",
        "exact_uncertainty_median_mm": round(float(np.median(uncertainty_mm(exact_covariances))), 2),
        "load_average": round(os.getloadavg()[0], 2),
    }


def batched_arm(frames, cameras, skeleton, limb_lengths, fusion: FusionConfig, batch: int,
                exact_means: list[np.ndarray]) -> dict:
    """Frames/s of exact dense fusion + PS `batch` frames at a time on the device (inputs already
    there, the results copied back), after one warm-up batch; max error of its means in mm."""
    device = cameras[0].params.matrix.device
    dense_fusion, dense_ps = exact_dense(fusion, PSConfig(), batch)
    heatmaps, rois, cubes = (torch.as_tensor(np.stack([f[k] for f in frames]), dtype=torch.float32, device=device)
                             for k in range(3))

    def solve(lo: int, hi: int):
        return harvest_frames_dense(heatmaps[lo:hi], rois[lo:hi], cameras, cubes[lo:hi], skeleton.parents,
                                    limb_lengths, dense_fusion, dense_ps)

    solve(0, min(batch, len(frames)))
    if device.type == "cuda":
        torch.cuda.synchronize()
    started = time.perf_counter()
    solved = [frame for lo in range(0, len(frames), batch) for frame in solve(lo, min(lo + batch, len(frames)))]
    seconds = time.perf_counter() - started
    error = max(float(np.linalg.norm(frame.mean - exact, axis=-1).max()) for frame, exact in zip(solved, exact_means))
    return {"batch_frames": batch, "batched_frames_per_s": round(len(frames) / seconds, 2),
            "batched_max_error_mm": round(1000 * error, 4)}


if __name__ == "__main__":
    print(json.dumps(bench_ps()))

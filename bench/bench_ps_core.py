"""Benchmark of the pictorial-structures core (harvest_tasks.ps) at 64^3, COCO-17, 2 CPU threads.

Prints one JSON object. Unaries: Gaussian blobs (sigma 1-2 voxels) around a plausible COCO-17 pose
(35 mm voxels) that random-walks over the frames, a weaker second peak per joint and a noise
floor of ~1e-4 of the peak. The fast path (method "sparse") runs in float32; its marginal means
are compared with dense FFT inference in float64 ("exact dense inference").

Run: .venv/bin/python bench/bench_ps_core.py [--frames N] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import torch

from harvest_tasks.ps import tree_marginal_windows, tree_marginals
from harvest_tasks.ps.direct import direct_shell_correlate
from harvest_tasks.ps.inputs import normalise_unaries
from harvest_tasks.ps.kernels import shell_voxel_count
from harvest_tasks.ps.moments import marginal_mean, window_moments
from harvest_tasks.ps.sparse import DEFAULT_MESSAGE_TOLERANCE, DEFAULT_UNARY_THRESHOLD
from harvest_tasks.ps.tree import children_lists, leaves_to_root_order
from harvest_tasks.synthetic.ps_problems import (
    COCO17_PARENTS,
    coco17_pose_voxels,
    limb_lengths_from_pose,
    peaked_unaries,
)

GRID = 64
VOXEL_MM = 35.0
NOISE_FLOOR = 1e-4
EPS = 1.0


def make_frames(count: int, seed: int = 0, noise_floor: float = NOISE_FLOOR) -> tuple[list[torch.Tensor], torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    positions = coco17_pose_voxels(generator, GRID, voxel_size_mm=VOXEL_MM)
    limb_lengths = limb_lengths_from_pose(positions, COCO17_PARENTS)  # the subject's, fixed
    frames = []
    for _ in range(count):
        # Small motion between frames; limb lengths stay the subject's (the prior is not exact).
        positions = positions + 0.3 * torch.randn(positions.shape, generator=generator, dtype=torch.float64)
        sigma = 1.0 + float(torch.rand(1, generator=generator))
        second = 0.1 + 0.3 * float(torch.rand(1, generator=generator))
        frames.append(
            peaked_unaries(positions, GRID, generator, sigma=sigma, second_peak_height=second, noise_floor=noise_floor)
        )
    return frames, limb_lengths


def time_calls(function, inputs, repeats: int) -> list[float]:
    """Per-input wall times (s): the best of `repeats` runs for each input (others share the CPU)."""
    best = [float("inf")] * len(inputs)
    for _ in range(repeats):
        for index, item in enumerate(inputs):
            start = time.perf_counter()
            function(item)
            best[index] = min(best[index], time.perf_counter() - start)
    return best


def direct_frame_seconds(unaries: torch.Tensor, limb_lengths: torch.Tensor) -> tuple[float, str]:
    """Time the 16 upward direct shell-sum messages of one frame on the full grid; the downward
    pass has the same 16 kernels on the same grid, so the frame costs twice that."""
    children = children_lists(COCO17_PARENTS)
    unaries = normalise_unaries(unaries)
    upward: dict[int, torch.Tensor] = {}
    seconds = 0.0
    for child in leaves_to_root_order(COCO17_PARENTS):
        if COCO17_PARENTS[child] == -1:
            continue
        belief = unaries[child].clone()
        for k in children[child]:
            belief = belief * upward[k]
        belief = belief / belief.max()
        start = time.perf_counter()
        message = direct_shell_correlate(belief, float(limb_lengths[child]), EPS)
        seconds += time.perf_counter() - start
        upward[child] = message / message.max()
    note = "16 upward direct messages timed on frame 0 (full 64^3 grid); x2 for the downward pass (same kernels)"
    return 2 * seconds, note


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--quick", action="store_true", help="skip the direct timing and the tolerance sweep")
    args = parser.parse_args()
    torch.set_num_threads(2)
    load_before = os.getloadavg()[0]
    frames64, limb_lengths = make_frames(args.frames)
    frames32 = [u.float() for u in frames64]
    parents = COCO17_PARENTS

    def fast(unaries, tolerance=DEFAULT_MESSAGE_TOLERANCE):
        return tree_marginal_windows(unaries, parents, limb_lengths, EPS, message_tolerance=tolerance)

    # Warm-up: the kernel-spectrum memo is filled on a pose sequence's first frames.
    for unaries in frames32[:3]:
        fast(unaries)
    fast_seconds = time_calls(fast, frames32, repeats=3)

    dense_seconds = time_calls(lambda u: tree_marginals(u, parents, limb_lengths, EPS, method="fft"), frames32[:3], 2)

    # Accuracy: fast path (float32) vs dense FFT inference in float64.
    exact_means = [marginal_mean(tree_marginals(u, parents, limb_lengths, EPS, method="fft")) for u in frames64]

    def max_error(unaries: torch.Tensor, exact: torch.Tensor, tolerance: float = DEFAULT_MESSAGE_TOLERANCE) -> float:
        return float((window_moments(fast(unaries, tolerance))[0] - exact).abs().max())

    errors = [max_error(u, exact) for u, exact in zip(frames32, exact_means)]
    error_voxels = max(errors)

    result = {
        "grid": GRID,
        "joints": len(parents),
        "frames": args.frames,
        "voxel_size_mm": VOXEL_MM,
        "unaries": f"Gaussian blobs sigma 1-2 voxels + second peak 0.1-0.4 + noise floor {NOISE_FLOOR:g} (x U[0.5,1.5])",
        "threads": torch.get_num_threads(),
        "fast_path": {
            "function": "tree_marginal_windows (method='sparse')",
            "dtype": "float32",
            "message_tolerance": DEFAULT_MESSAGE_TOLERANCE,
            "unary_threshold": DEFAULT_UNARY_THRESHOLD,
            "frames_per_s_median": 1.0 / statistics.median(fast_seconds),
            "frames_per_s_best": 1.0 / min(fast_seconds),
            "ms_per_frame_median": 1e3 * statistics.median(fast_seconds),
        },
        "dense_fft_ms_per_frame": 1e3 * statistics.median(dense_seconds),
        "dense_fft_dtype": "float32",
        "dense_fft_speedup": statistics.median(dense_seconds) / statistics.median(fast_seconds),
        "max_marginal_error": {"voxels": error_voxels, "mm": error_voxels * VOXEL_MM},
        "mean_marginal_error_voxels": statistics.mean(errors),
        "error_reference": "dense FFT sum-product in float64 on the same unaries",
        "cpu_load_average_at_start": load_before,
    }
    if not args.quick:
        direct_seconds, note = direct_frame_seconds(frames32[0], limb_lengths)
        result["direct_ms_per_frame"] = 1e3 * direct_seconds
        result["direct_timing"] = note
        result["direct_shell_offsets_per_frame"] = 2 * sum(
            shell_voxel_count(float(limb_lengths[j]), EPS) for j, p in enumerate(parents) if p != -1
        )
        result["direct_speedup"] = direct_seconds / statistics.median(fast_seconds)
        sweep = []
        for tolerance in (1.0, 0.3, 0.03, 0.01):
            seconds = time_calls(lambda u: fast(u, tolerance), frames32[:5], repeats=2)
            sweep_errors = [max_error(u, exact, tolerance) for u, exact in zip(frames32[:5], exact_means[:5])]
            sweep.append(
                {
                    "message_tolerance": tolerance,
                    "ms_per_frame_median": 1e3 * statistics.median(seconds),
                    "max_marginal_error_voxels": max(sweep_errors),
                }
            )
        result["tolerance_sweep_first_5_frames"] = sweep
        clean64, _ = make_frames(5, noise_floor=0.0)
        clean32 = [u.float() for u in clean64]
        for unaries in clean32[:2]:
            fast(unaries)
        clean_seconds = time_calls(fast, clean32, repeats=2)
        clean_errors = [
            max_error(u32, marginal_mean(tree_marginals(u64, parents, limb_lengths, EPS, method="fft")))
            for u64, u32 in zip(clean64, clean32)
        ]
        result["fast_path_clean_unaries_5_frames"] = {
            "unaries": "same generator, noise floor 0 (Gaussian tails only)",
            "frames_per_s_median": 1.0 / statistics.median(clean_seconds),
            "ms_per_frame_median": 1e3 * statistics.median(clean_seconds),
            "max_marginal_error_voxels": max(clean_errors),
        }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()

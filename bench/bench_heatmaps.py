"""Benchmark: heatmap inference with 3D-guided tracking on a Pose2Sim demo session.

Prints ONE JSON object: frames per second per view and per multi-view frame, the breakdown of the
time (seconds, and milliseconds per multi-view frame) into decoding, colour conversion, the detector,
tracking (triangulation, planning), cropping, the model and the store write, and the tracking and
reprojection figures of the run.

Decoding and conversion run in a background thread beside the others (see
`harvest_tasks.heatmaps.inference.FramePrefetch`): their seconds are that thread's, and `decode_wait`
is the part the model's thread waited for; the parts therefore add up to more than `seconds` when
the pipeline overlaps them. `cpu_seconds` (user + system of the process) is steadier than the wall
time on a shared machine.

    python bench/bench_heatmaps.py [--which Demo_SinglePerson] [--frames 100] [--batch-size 16]
                                   [--model blazepose-full] [--device cpu|cuda] [--threads N]

`--model` takes any heatmap model spec (`blazepose-lite`, `blazepose-heavy`, `hourglass@ckpt.pt`...):
`model_ms_per_crop` compares them.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

PARTS = ("decode", "convert", "detect", "track", "crop", "model")


def _cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def write_to_store(heatmaps: np.ndarray, rois: np.ndarray, noise_floor: float, chunk_frames: int) -> float:
    """Seconds to write heatmaps (F, C, J, H, W) and rois into a local zarr group chunk by chunk, as
    the evidence stage does."""
    import zarr

    from harvest_tasks.store.layout import require_array

    with tempfile.TemporaryDirectory(prefix="harvest-bench-store-") as folder:
        started = time.perf_counter()
        group = zarr.open_group(str(Path(folder) / "round.zarr"), mode="w")
        heatmap_array = require_array(group, "heatmaps", heatmaps.shape, np.float16, chunk_frames)
        roi_array = require_array(group, "rois", rois.shape, np.float64, chunk_frames)
        for start in range(0, len(heatmaps), chunk_frames):
            local = slice(start, start + chunk_frames)
            heatmap_array[local] = np.where(heatmaps[local] < noise_floor, 0, heatmaps[local]).astype(np.float16)
            roi_array[local] = rois[local]
        return time.perf_counter() - started


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--which", default="Demo_SinglePerson", choices=["Demo_SinglePerson", "Demo_MultiPerson"])
    parser.add_argument("--frames", type=int, default=100, help="the first N frames of the session")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--model", default="blazepose-full")
    parser.add_argument("--device", default=None, help="default: cuda when available, else cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--workdir", default=None, help="where the demo session is built (default: a temp dir)")
    args = parser.parse_args(argv)

    from bench.triangulation_summary import triangulation_summary
    from harvest_tasks.heatmaps.inference import infer_heatmaps
    from harvest_tasks.heatmaps.registry import load_heatmap_model
    from harvest_tasks.heatmaps.video.opening import open_frames
    from harvest_tasks.session.demo import build_demo_session
    from harvest_tasks.session.loading import load_session
    from storage_schemas.configs import HeatmapConfig, PipelineConfig

    if args.threads:
        torch.set_num_threads(args.threads)
    workdir = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="harvest-bench-"))
    root = build_demo_session(workdir, args.which)
    started = time.perf_counter()
    session = load_session(root)  # counts every video's frames (the first decode of each)
    load_seconds = time.perf_counter() - started
    sources = [open_frames(root / session.manifest.videos[c]) for c in session.camera_names]
    frames = range(session.frames.start, min(session.frames.stop, session.frames.start + args.frames))
    model = load_heatmap_model(args.model, device=args.device)
    config = HeatmapConfig(model=args.model, batch_size=args.batch_size)

    stats: dict = {}
    started, cpu_started = time.perf_counter(), _cpu_seconds()
    heatmaps, rois, state = infer_heatmaps(sources, session.rig, frames, model, None, config, stats=stats,
                                           fps=session.manifest.fps)
    seconds, cpu_seconds = time.perf_counter() - started, _cpu_seconds() - cpu_started
    store_seconds = write_to_store(heatmaps, rois, config.noise_floor, PipelineConfig().chunk_frames)
    summary = triangulation_summary(session.rig, heatmaps, rois)

    parts = {k: stats[f"{k}_s"] for k in PARTS} | {"decode_wait": stats["decode_wait_s"], "store_write": store_seconds}
    num_frames, num_cameras = len(frames), len(session.camera_names)
    crops_run = stats.get("crops", num_frames * num_cameras)
    result = {
        "bench": "heatmaps",
        "session": session.session_id,
        "model": model.model_id,
        "weights_sha256": model.weights_sha256[:16],
        "device": str(model.device),
        "torch_threads": torch.get_num_threads(),
        "cpu_count": os.cpu_count(),
        "batch_size": args.batch_size,
        "cameras": num_cameras,
        "frames": num_frames,
        "load_session_seconds": round(load_seconds, 3),
        "seconds": round(seconds, 3),
        "cpu_seconds": round(cpu_seconds, 3),
        "fps_per_view": round(num_frames * num_cameras / seconds, 2),
        "fps_multiview_frame": round(num_frames / seconds, 3),
        "share": {k: round(v / seconds, 3) for k, v in parts.items()},
        "seconds_by_part": {k: round(v, 3) for k, v in parts.items()},
        "ms_per_frame_by_part": {k: round(1000 * v / num_frames, 2) for k, v in parts.items()},
        "model_ms_per_crop": round(1000 * parts["model"] / max(crops_run, 1), 2),
        "tracking": {k: stats[k] for k in ("bootstraps", "bootstrap_failures", "redetections", "rejected_jumps",
                                            "lost_frames", "rebootstrap_vetoed", "rebootstrap_ambiguous",
                                            "detector_runs", "crops")},
        "tracking_at_end": bool(state.tracking),
        "triangulation": summary.figures(),
    }
    json.dump(result, sys.stdout)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

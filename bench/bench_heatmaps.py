"""Benchmark: heatmap inference with 3D-guided tracking on a Pose2Sim demo session.

Prints ONE JSON object: frames per second per view and per multi-view frame, the time share of
decoding / cropping / the model / tracking (detector, triangulation), and the tracking and
reprojection figures of the run.

    python bench/bench_heatmaps.py [--which Demo_SinglePerson] [--frames 100] [--batch-size 16]
                                   [--model blazepose-full] [--device cpu|cuda] [--threads N]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import torch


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

    from harvest_tasks.heatmaps.inference import infer_heatmaps, triangulation_summary
    from harvest_tasks.heatmaps.registry import load_heatmap_model
    from harvest_tasks.heatmaps.video import open_frames
    from harvest_tasks.session.demo import build_demo_session
    from harvest_tasks.session.loading import load_session
    from storage_schemas.configs import HeatmapConfig

    if args.threads:
        torch.set_num_threads(args.threads)
    workdir = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="harvest-bench-"))
    root = build_demo_session(workdir, args.which)
    session = load_session(root)
    sources = [open_frames(root / session.manifest.videos[c]) for c in session.camera_names]
    frames = range(session.frames.start, min(session.frames.stop, session.frames.start + args.frames))
    model = load_heatmap_model(args.model, device=args.device)
    config = HeatmapConfig(model=args.model, batch_size=args.batch_size)

    stats: dict = {}
    started = time.perf_counter()
    heatmaps, rois, state = infer_heatmaps(sources, session.rig, frames, model, None, config, stats=stats)
    seconds = time.perf_counter() - started
    summary = triangulation_summary(session.rig, heatmaps, rois)

    parts = {k: stats[f"{k}_s"] for k in ("decode", "crop", "model", "track")}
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
        "seconds": round(seconds, 3),
        "fps_per_view": round(num_frames * num_cameras / seconds, 2),
        "fps_multiview_frame": round(num_frames / seconds, 3),
        "share": {k: round(v / seconds, 3) for k, v in parts.items()},
        "seconds_by_part": {k: round(v, 3) for k, v in parts.items()},
        "model_ms_per_crop": round(1000 * parts["model"] / max(crops_run, 1), 2),
        "tracking": {k: stats[k] for k in ("bootstraps", "bootstrap_failures", "redetections", "rejected_jumps",
                                            "lost_frames", "detector_runs", "crops")},
        "tracking_at_end": bool(state.tracking),
        "triangulation": summary.figures(),
    }
    json.dump(result, sys.stdout)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The whole harvest of the Pose2Sim demo session, stage by stage (`harvest bench pipeline`).
Prints one JSON object."""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

import torch

from harvest_tasks.device import default_device


def bench_pipeline(which: str = "Demo_SinglePerson", workdir: str | None = None, batch: int = 0) -> dict:
    """batch > 0: PS by exact dense inference, `batch` frames at a time (ps/batched.py, the GPU
    path), instead of the default pruned frame-by-frame path."""
    from harvest_tasks import stages
    from harvest_tasks.session.demo import build_demo_session
    from harvest_tasks.session.loading import load_session
    from storage_schemas.configs import PipelineConfig, exact_dense

    config = PipelineConfig()
    if batch > 0:
        fusion, ps = exact_dense(config.fusion, config.ps, batch)
        config = PipelineConfig(fusion=fusion, ps=ps)
    with tempfile.TemporaryDirectory() as scratch:
        session_path = build_demo_session(workdir or scratch, which=which)
        session = load_session(session_path)
        ctx = stages.HarvestContext(session, str(Path(scratch) / "store"), config)
        seconds = {}
        ctx.begin_all()
        for stage in stages.STAGES:
            started = time.perf_counter()
            stages.STAGE_FUNCTIONS[stage](ctx)
            seconds[stage] = round(time.perf_counter() - started, 2)
    frames, views = ctx.plan.num_frames, len(session.camera_names)
    total = sum(seconds.values())
    return {
        "session": session.session_id, "frames": frames, "cameras": views, "device": str(default_device()),
        "ps_batch_frames": config.ps.batch_frames,
        "threads": torch.get_num_threads(), "stage_seconds": seconds,
        "heatmap_frames_per_s_per_view": round(frames * views / seconds["evidence"], 2),
        "heatmap_multiview_frames_per_s": round(frames / seconds["evidence"], 2),
        "fusion_ps_frames_per_s": round(frames / seconds["ps"], 2),
        "harvest_frames_per_s": round(frames / total, 2),
        "load_average": round(os.getloadavg()[0], 2),
    }


if __name__ == "__main__":
    print(json.dumps(bench_pipeline()))

"""`harvest serve`, `harvest models pull` and `harvest bench`: the commands around harvests rather
than of one: the scheduled scan, the model cache, the benchmarks."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from storage_schemas.errors import HarvestError


def cmd_models_pull(args: argparse.Namespace) -> int:
    from harvest_tasks.heatmaps.models import pull_models
    from harvest_tasks.heatmaps.models.blazepose import BLAZEPOSE_VARIANTS
    from harvest_tasks.heatmaps.registry import DEFAULT_MODEL, parse_model_spec

    spec = parse_model_spec(args.model or DEFAULT_MODEL)  # an unknown id: one line listing the known ones
    # The person detector always; a BlazePose variant's landmark network too (its @checkpoint, like
    # a torch: class, is the user's file; hourglass is built here): nothing else is fetched.
    names = (BLAZEPOSE_VARIANTS[spec.name],) if spec.name in BLAZEPOSE_VARIANTS else ()
    for name, files in pull_models(names=(*names, "pose_detection")).items():
        print(f"{name}: {files.state_dict}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from bench import run_benchmark
    from harvest_tasks.threads import threads_for_tasks

    if args.data is not None and args.what != "shelf":
        raise HarvestError(f"--data is for the shelf benchmark, not {args.what}")
    if args.evidence is not None and args.what != "shelf":
        raise HarvestError(f"--evidence is for the shelf benchmark, not {args.what}")
    if args.batch is not None and args.what not in ("ps", "pipeline"):
        raise HarvestError(f"--batch is for the ps and pipeline benchmarks, not {args.what}")
    scale = {"frames": args.frames, "people": args.people, "people_frames": args.people_frames,
             "chunk_frames": args.chunk_frames}
    given = [f"--{name.replace('_', '-')}" for name, value in scale.items() if value is not None]
    if given and args.what != "scale":
        raise HarvestError(f"{', '.join(given)}: for the scale benchmark, not {args.what}")
    if args.repeats is not None:
        if args.what not in ("scale", "trial"):
            raise HarvestError(f"--repeats: for the scale and trial benchmarks, not {args.what}")
        if args.repeats < 1:
            raise HarvestError(f"--repeats must be at least 1, got {args.repeats}")
        scale["repeats"] = args.repeats
    threads_for_tasks(args.concurrency)
    if args.device is not None:
        import os

        import torch

        from harvest_tasks.device import DEVICE_ENV

        try:
            torch.empty(0, device=args.device)
        except (RuntimeError, ValueError, AssertionError) as err:  # a CPU-only torch asserts on "cuda"
            raise HarvestError(f"--device {args.device}: {str(err).splitlines()[0]}") from None
        os.environ[DEVICE_ENV] = args.device  # every stage's default device, in this process
    options = {"data": args.data, "batch": args.batch, "evidence": args.evidence, **scale}
    result = run_benchmark(args.what, **{k: v for k, v in options.items() if v is not None})
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return 0


def scan_deployment(sessions_root: str, store: str, cron: str, config: Path | None):
    from flows.scan_sessions import scan_sessions

    return scan_sessions.to_deployment(
        name="harvest-scan", cron=cron,
        parameters={"sessions_root": sessions_root, "store_uri": store, "config_path": str(config) if config else None},
        description=f"Harvest new or changed sessions under {sessions_root} into {store}",
    )


def cmd_serve(args: argparse.Namespace) -> int:
    from prefect import serve
    from prefect.client.orchestration import get_client

    from flows.harvest_session import MODEL_TAG
    from harvest_tasks.claims import release_claim
    from storage_schemas.configs import load_config

    release_claim()  # the server only waits; its flow runs, processes of their own, claim their share
    load_config(args.config)  # a bad config fails now, not at the first scheduled run
    with get_client(sync_client=True) as client:
        client.create_concurrency_limit(tag=MODEL_TAG, concurrency_limit=args.model_concurrency)
    print(f"harvest: serving the scan of {args.sessions_root} on '{args.cron}' (Ctrl-C stops)", file=sys.stderr)
    serve(scan_deployment(args.sessions_root, args.store, args.cron, args.config))
    return 0

"""Orchestration costs on a synthetic session: first run against an all-cache-hit rerun, the
time Prefect adds per task, the overhead of resuming after an interruption, and the zarr
compression ratios of the stored arrays. Prints one JSON object.

    python bench/bench_orchestration.py [--frames 32] [--chunk 4]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import flows  # noqa: F401 - Prefect's analytics off before Prefect loads
from harvest_tasks.products.rounds import finished_round_group


def stored_ratio(array) -> float:
    return round(array.nbytes / max(array.nbytes_stored(), 1), 2)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=32)
    parser.add_argument("--chunk", type=int, default=4)
    args = parser.parse_args(argv)

    from prefect.testing.utilities import prefect_test_harness

    from flows.harvest_session import harvest_session
    from harvest_tasks import stages
    from harvest_tasks.session.loading import load_session
    from harvest_tasks.synthetic.scenes import make_synthetic_session
    from harvest_tasks.threads import threads_for_tasks
    from storage_schemas.configs import PipelineConfig

    config = PipelineConfig(chunk_frames=args.chunk)
    with tempfile.TemporaryDirectory() as scratch:
        root = Path(scratch)
        session = make_synthetic_session(root / "walk", num_frames=args.frames, seed=0).path

        def direct(store: str, ps_chunks: list[int] | None = None) -> float:
            """The stages one after the other in this process, with the threads of a lone task
            (the flow's tasks set their own, from how many of them run at once)."""
            threads_for_tasks(1)
            started = time.perf_counter()
            ctx = stages.HarvestContext(load_session(session), store, config)
            for name, run in stages.STAGE_FUNCTIONS.items():
                if name == "ps" and ps_chunks is not None:
                    run(ctx, chunks=ps_chunks)
                    return time.perf_counter() - started
                run(ctx)
            return time.perf_counter() - started

        uninterrupted = direct(str(root / "direct"))
        num_chunks = -(-args.frames // args.chunk)
        first_half = direct(str(root / "resumed"), ps_chunks=list(range(num_chunks // 2)))
        resumed = direct(str(root / "resumed"))

        with prefect_test_harness(server_startup_timeout=120):
            started = time.perf_counter()
            harvest_session(str(session), str(root / "flow"), config, report=False)
            first_flow = time.perf_counter() - started
            started = time.perf_counter()
            again = harvest_session(str(session), str(root / "flow"), config, report=False)
            cached_flow = time.perf_counter() - started
        # plan, an evidence task per chunk (heatmap-only session), PS as one task (the threads
        # runner: HarvestRequest.whole_stage), persons, cubes, limbs and selection
        task_runs = 1 + num_chunks + 1 + 4
        group = finished_round_group(str(root / "flow"), "walk")
        result = {
            "frames": args.frames, "chunk_frames": args.chunk, "chunks": num_chunks,
            "direct_s": round(uninterrupted, 2),
            "flow_first_run_s": round(first_flow, 2),
            "flow_cache_hit_rerun_s": round(cached_flow, 2),
            "cache_hit_rerun_all_cached": all(r.cached for r in again),
            "prefect_s_per_task": round((first_flow - uninterrupted) / task_runs, 3),
            "resume_overhead_s": round(first_half + resumed - uninterrupted, 2),
            "compression_ratio": {name: stored_ratio(group[name]) for name in ("heatmaps", "marginals", "cov", "mean")},
        }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Throughput of N runs at once: N separate processes, each doing the work of `harvest bench ps`
(fusion + PS at 64^3, 17 joints, 4 cameras) for the same wall-clock window, with the threads that
harvest_tasks.threads gives a task among N (cores // N). Prints one JSON object: total frames/s
for each N, and each total over the total of one run alone (the issue asks >= 0.9 for N = 2).

    python -m bench.bench_concurrency [--runs 1 2] [--seconds 20]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from harvest_tasks.threads import available_cores, thread_env, threads_per_task

NUM_FRAMES = 8  # distinct synthetic frames, harvested over and over for the window


def worker(concurrency: int, seconds: float, threads: int | None = None) -> dict:
    """One run among `concurrency`: set up, say "ready", wait for "go" on stdin, then harvest
    frames for `seconds`. `threads` overrides the threads harvest_tasks.threads gives it."""
    import torch

    from bench.bench_ps import synthetic_frames
    from harvest_tasks.device import default_device
    from harvest_tasks.fusion.unaries import fusion_cameras
    from harvest_tasks.ps.frame import harvest_frame
    from harvest_tasks.threads import threads_for_tasks, use_threads
    from storage_schemas.configs import FusionConfig, PSConfig

    threads = threads_for_tasks(concurrency) if threads is None else use_threads(threads)
    device = default_device()
    rig, skeleton, frames, limb_lengths = synthetic_frames(NUM_FRAMES, 4)
    cameras = fusion_cameras(rig, device)
    fusion, ps = FusionConfig(grid_size=64), PSConfig()
    tensors = [tuple(torch.as_tensor(a, device=device, dtype=torch.float32) for a in frame) for frame in frames]

    def harvest(index: int) -> None:
        heatmaps, rois, cube = tensors[index % len(tensors)]
        harvest_frame(heatmaps, rois, cameras, cube, skeleton.parents, limb_lengths, fusion, ps)

    harvest(0)  # warm-up: first-call allocations and caches
    print("ready", flush=True)
    sys.stdin.readline()
    started = time.perf_counter()
    done = 0
    while time.perf_counter() - started < seconds:
        harvest(done)
        done += 1
    elapsed = time.perf_counter() - started
    return {"frames": done, "seconds": round(elapsed, 3), "threads": threads}


def run_together(n: int, seconds: float, threads: int | None = None) -> dict:
    """N worker processes started together, released at the same moment once all are set up."""
    threads = threads_per_task(n) if threads is None else threads
    env = {**os.environ, **thread_env(threads)}  # numpy's BLAS reads these once, at start
    command = [sys.executable, "-m", "bench.bench_concurrency", "--worker", str(n), "--seconds", str(seconds),
               "--threads", str(threads)]
    processes = [subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
                 for _ in range(n)]
    try:
        for process in processes:
            if process.stdout.readline().strip() != "ready":
                raise RuntimeError(f"benchmark worker {process.pid} failed to start")
        load = os.getloadavg()[0]
        for process in processes:
            process.stdin.write("go\n")
            process.stdin.flush()
        runs = [json.loads(process.communicate()[0].strip().splitlines()[-1]) for process in processes]
    finally:
        for process in processes:
            if process.poll() is None:
                process.kill()
    each = [round(r["frames"] / r["seconds"], 2) for r in runs]
    return {"threads_per_run": threads, "frames_per_s_each": each, "frames_per_s_total": round(sum(each), 2),
            "load_average_at_start": round(load, 2)}


def bench_concurrency(runs: tuple[int, ...] = (1, 2), seconds: float = 20.0, threads: int | None = None) -> dict:
    results = {str(n): run_together(n, seconds, threads) for n in runs}
    ratios = {}
    if "1" in results:
        alone = results["1"]["frames_per_s_total"]
        ratios = {n: round(r["frames_per_s_total"] / alone, 2) for n, r in results.items()}
    return {"cores": available_cores(), "seconds": seconds, "runs": results, "total_over_one_alone": ratios}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, nargs="+", default=[1, 2], help="numbers of concurrent runs to measure")
    parser.add_argument("--seconds", type=float, default=20.0, help="measured window of each run")
    parser.add_argument("--threads", type=int, help="threads of every run, instead of cores // N (to compare)")
    parser.add_argument("--worker", type=int, help=argparse.SUPPRESS)  # internal: one run among N
    args = parser.parse_args(argv)
    if args.worker is not None:
        print(json.dumps(worker(args.worker, args.seconds, args.threads)))
    else:
        print(json.dumps(bench_concurrency(tuple(args.runs), args.seconds, args.threads)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

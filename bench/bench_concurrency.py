"""Harvests sharing one machine's cores: separate processes that know of each other only through
their claims (harvest_tasks.claims), as two commands typed in two terminals do. Prints one JSON
object with the issue's two figures:

- `ps`: N processes at once, each doing the work of `harvest bench ps` (fusion + PS at 64^3, 17
  joints, 4 cameras) for the same wall-clock window, each deciding its threads as a harvest does
  (harvest_tasks.threads: cores // harvests running, taken again at every frame as at every task
  start), or with `--threads` fixed (as processes that do not know of each other). For each
  OpenMP wait policy asked for: the frames/s of each N, and each total over one run alone
  (target for N = 2: >= 0.9).
- `harvest_run`: two `harvest run`s of heatmap-only synthetic sessions (120 frames), as
  bench_throughput runs them, started side by side against one after the other; the
  throughput ratio is the sequential wall time over the side-by-side wall time (target >= 0.95).

    python -m bench.bench_concurrency [--runs 1 2] [--seconds 20] [--wait-policies passive default]
                                      [--frames 120] [--repeats 1] [--only ps|run] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from harvest_tasks.threads import available_cores, thread_env

NUM_FRAMES = 8  # distinct synthetic frames, harvested over and over for the window

# OpenMP's wait policies, as the environment of a run sets them (OpenMP reads it once, when torch
# loads it). "default" is libgomp's own, made explicit (its spin count when no policy is set,
# about 3 ms before a waiting thread sleeps), the harvest's.
WAIT_POLICIES = {"default": {"GOMP_SPINCOUNT": "300000"}, "passive": {"OMP_WAIT_POLICY": "PASSIVE"},
                 "active": {"OMP_WAIT_POLICY": "ACTIVE"}}
WAIT_POLICY_ENV = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")

PS_TARGET, RUN_TARGET = 0.9, 0.95


def worker(seconds: float, threads: int | None = None) -> dict:
    """One run: claim its place as `harvest` does, set up, say "ready", wait for "go" on stdin,
    then harvest frames for `seconds`, deciding its threads before each frame (as a task does
    when it starts) unless `threads` fixes them."""
    from harvest_tasks.threads import share_cores

    share_cores()  # first, as flows.cli.entry does: before torch loads, so that neighbours count it
    import torch

    from bench.bench_ps import synthetic_frames
    from harvest_tasks.device import default_device
    from harvest_tasks.fusion.unaries import fusion_cameras
    from harvest_tasks.ps.frame import harvest_frame
    from harvest_tasks.threads import threads_for_tasks, use_threads
    from storage_schemas.configs import FusionConfig, PSConfig

    def decide_threads() -> int:
        return threads_for_tasks(1) if threads is None else use_threads(threads)

    decide_threads()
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
    done, used = 0, set()
    while time.perf_counter() - started < seconds:
        used.add(decide_threads())
        harvest(done)
        done += 1
    elapsed = time.perf_counter() - started
    return {"frames": done, "seconds": round(elapsed, 3), "threads": sorted(used)}


def worker_env(wait_policy: str, threads: int | None) -> dict[str, str]:
    """A worker's environment: the wait policy's variables in place of any of ours, and with
    fixed `threads` numpy's BLAS threads too (read once, at start)."""
    env = {k: v for k, v in os.environ.items() if k not in WAIT_POLICY_ENV}
    env.update(WAIT_POLICIES[wait_policy])
    return {**env, **thread_env(threads)} if threads is not None else env


def run_together(n: int, seconds: float, wait_policy: str = "default", threads: int | None = None) -> dict:
    """N worker processes started together, released at the same moment once all are set up."""
    command = [sys.executable, "-m", "bench.bench_concurrency", "--worker", "--seconds", str(seconds)]
    command += ["--threads", str(threads)] if threads is not None else []
    env = worker_env(wait_policy, threads)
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
    return {"threads_each": [r["threads"] for r in runs], "frames_per_s_each": each,
            "frames_per_s_total": round(sum(each), 2), "load_average_at_start": round(load, 2)}


def ps_arm(runs: tuple[int, ...], seconds: float, wait_policy: str, threads: int | None) -> dict:
    """run_together for each N under one wait policy, and each total over one run alone."""
    results = {str(n): run_together(n, seconds, wait_policy, threads) for n in runs}
    ratios = {}
    if "1" in results:
        alone = results["1"]["frames_per_s_total"]
        ratios = {n: round(r["frames_per_s_total"] / alone, 2) for n, r in results.items()}
    return {"runs": results, "total_over_one_alone": ratios}


def side_by_side(sessions: list[Path], stores: list[Path]) -> float:
    """Wall seconds from starting a `harvest run` of every session at once to the last one's end."""
    from bench.bench_throughput import harvest_run

    started = time.perf_counter()
    with ThreadPoolExecutor(len(sessions)) as pool:
        list(pool.map(harvest_run, sessions, stores))
    return time.perf_counter() - started


def one_after_the_other(sessions: list[Path], stores: list[Path]) -> float:
    """Wall seconds of a `harvest run` of every session, each started when the one before ends."""
    from bench.bench_throughput import harvest_run

    return sum(harvest_run(session, store)["wall_s"] for session, store in zip(sessions, stores))


def run_arm(frames: int, repeats: int, workdir: str | None) -> dict:
    """Two `harvest run`s of `frames`-frame heatmap-only sessions, side by side against one after
    the other, `repeats` times (the order of the two ways alternating), each into fresh stores."""
    from bench.bench_throughput import harvest_run
    from harvest_tasks.synthetic.scenes import make_synthetic_session

    with tempfile.TemporaryDirectory(dir=workdir) as scratch:
        root = Path(scratch)
        warm = make_synthetic_session(root / "warm-up", num_frames=10, seed=2).path
        harvest_run(warm, root / "warm-up-store")  # the first run after install pays for cold file caches
        sessions = [make_synthetic_session(root / f"walk{k}", num_frames=frames, seed=k).path for k in range(2)]
        ways = {"one_after_the_other": one_after_the_other, "side_by_side": side_by_side}
        walls: dict[str, list[float]] = {name: [] for name in ways}
        for repeat in range(repeats):
            for name in (list(ways) if repeat % 2 == 0 else list(ways)[::-1]):
                stores = [root / f"store-{name}-{repeat}-{k}" for k in range(len(sessions))]
                walls[name].append(round(ways[name](sessions, stores), 2))
    ratios = [round(s / t, 3) for s, t in zip(walls["one_after_the_other"], walls["side_by_side"])]
    return {"frames": frames, "runs": len(sessions), "repeats": repeats, "wall_s": walls,
            "throughput_side_by_side_over_one_after_the_other": ratios,
            "median_ratio": round(statistics.median(ratios), 3)}


def bench_concurrency(runs: tuple[int, ...] = (1, 2), seconds: float = 20.0, threads: int | None = None,
                      wait_policies: tuple[str, ...] = ("passive", "default"), frames: int = 120, repeats: int = 1,
                      only: str | None = None, workdir: str | None = None) -> dict:
    result: dict = {"cores": available_cores(), "load_average_at_start": round(os.getloadavg()[0], 2)}
    targets = {}
    if only in (None, "ps"):
        result["ps"] = {"seconds": seconds, "threads": threads or "per claims",
                        **{policy: ps_arm(runs, seconds, policy, threads) for policy in wait_policies}}
        targets["ps_two_over_one_alone"] = {policy: result["ps"][policy]["total_over_one_alone"].get("2")
                                            for policy in wait_policies}
    if only in (None, "run"):
        result["harvest_run"] = run_arm(frames, repeats, workdir)
        targets["harvest_run_side_by_side_over_one_after_the_other"] = result["harvest_run"]["median_ratio"]
    result["targets"] = {**targets, "ps_target": PS_TARGET, "harvest_run_target": RUN_TARGET}
    result["load_average_at_end"] = round(os.getloadavg()[0], 2)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, nargs="+", default=[1, 2], help="numbers of concurrent ps runs to measure")
    parser.add_argument("--seconds", type=float, default=20.0, help="measured window of each ps run")
    parser.add_argument("--threads", type=int, help="threads of every ps run, fixed instead of decided by the claims "
                        "(processes that do not know of each other)")
    parser.add_argument("--wait-policies", nargs="+", choices=list(WAIT_POLICIES), default=["default", "passive"],
                        help="OpenMP wait policies to measure the ps runs under (passive: the harvest's own)")
    parser.add_argument("--frames", type=int, default=120, help="frames of each harvest run's session")
    parser.add_argument("--repeats", type=int, default=1, help="harvest run: measurements of each way, alternating")
    parser.add_argument("--only", choices=["ps", "run"], help="measure one of the two figures only")
    parser.add_argument("--workdir", default=None,
                        help="where the harvest runs' sessions and stores go (a temporary folder in it)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)  # internal: one ps run
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(args.seconds, args.threads)))
    else:
        print(json.dumps(bench_concurrency(tuple(args.runs), args.seconds, args.threads, tuple(args.wait_policies),
                                           args.frames, args.repeats, args.only, args.workdir)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Throughput of the whole service, measured from outside (`harvest bench throughput`): `harvest
run` as a user runs it (a fresh process each time, its own temporary Prefect server), against
the cost of its parts measured in this process. Prints one JSON object:

- `marginal`: the per-frame cost of a long run over a short one on heatmap-only synthetic
  sessions, and the same frames' PS cost as `harvest bench ps` measures it (fusion + exact PS,
  frame by frame, in one process with every core); their ratio. Each run is made `--repeats`
  times, short and long alternating: `ratio` from the medians, `fastest_ratio` from the fastest
  run of each length (interference only adds time). The difference of two single runs moved by
  15% and more from one try to the next on a shared VM.
- `rerun`: an unchanged, finished session run again, as a share of its first run.
- `startup`: importing the command line and the flow, and the temporary server's start-up.
- `breakdown`: where a run's wall time went, stage by stage (from its own report), Prefect
  (start-up and the flow engine's task runs) and the report being the rest.
- `demo` (with --demo): the Pose2Sim demo session, wall time and stages; and `every_person`, the
  same recording with no `persons` set (the subject and a bystander), its person-frames and the PS
  stage's milliseconds per person-frame.

    python -m bench.bench_throughput [--short 10] [--long 70] [--repeats 3] [--rerun-frames 60] [--demo]
                                     [--workdir DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import flows  # noqa: F401 - Prefect's analytics off before Prefect loads

# A stage line of `harvest run`: "ps         5/5 chunks computed    15.06 s figures..."
STAGE_LINE = re.compile(r"^(\w+)\s+(\d+)/(\d+) chunks computed\s+([\d.]+) s")


def harvest_run(session: Path, store: Path, *options: str) -> dict:
    """Wall time of `harvest run` in a fresh process, and each stage's seconds from its output."""
    env = {k: v for k, v in os.environ.items() if k != "PREFECT_API_URL"}
    started = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "flows.cli", "run", str(session), "--store", str(store), *options],
                          capture_output=True, text=True, env=env, check=False)
    wall = time.perf_counter() - started
    if done.returncode != 0:
        raise RuntimeError(f"harvest run {session} failed ({done.returncode}): {done.stderr[-2000:]}")
    stages, computed = {}, 0
    for line in done.stdout.splitlines():
        match = STAGE_LINE.match(line)
        if match:
            stages[match[1]] = float(match[4])
            computed += int(match[2])
    return {"wall_s": round(wall, 2), "stage_s": stages, "chunks_computed": computed}


def ps_seconds(session: Path, store: Path) -> np.ndarray:
    """Per-frame seconds of fusion + exact PS over every frame of a finished store round, with
    its cubes and limb lengths, as `harvest bench ps` times them (nothing read or written inside
    the timing)."""
    import torch

    from harvest_tasks.device import default_device
    from harvest_tasks.fusion.unaries import fusion_cameras
    from harvest_tasks.ps.frame import harvest_frame
    from harvest_tasks.session.loading import load_session
    from harvest_tasks.stages import HarvestContext
    from harvest_tasks.store.reads import read_array
    from harvest_tasks.threads import threads_for_tasks
    from storage_schemas.configs import PipelineConfig

    threads_for_tasks(1)
    ctx = HarvestContext(load_session(session), str(store), PipelineConfig())
    device = default_device()
    cameras = fusion_cameras(ctx.session.rig, device)
    heatmaps, rois = (read_array(ctx.round[name]) for name in ("heatmaps", "rois"))
    # One subject: person 0 of the person-major cubes (F, P, 4) and limb lengths (P, J).
    cubes, limb_lengths = read_array(ctx.round["cubes"])[:, 0], read_array(ctx.round["limb_lengths"])[0]
    config = ctx.config
    seconds = []
    for f in range(len(heatmaps)):
        inputs = (torch.as_tensor(heatmaps[f], device=device).float(),
                  torch.as_tensor(rois[f], dtype=torch.float32, device=device))
        cube = torch.as_tensor(cubes[f], dtype=torch.float32, device=device)
        started = time.perf_counter()
        harvest_frame(*inputs, cameras, cube, ctx.session.skeleton.parents, limb_lengths, config.fusion, config.ps)
        seconds.append(time.perf_counter() - started)
    return np.array(seconds)


def startup_seconds() -> dict:
    """Importing the command line with what a run needs, and a temporary server's start-up alone."""
    from flows.prefect_api import TemporaryServer

    env = {**os.environ, "PREFECT_API_URL": "http://127.0.0.1:9/api"}  # configured: nothing hooks a server
    started = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import flows.cli, flows.already_harvested, flows.harvest_session"], env=env,
                   check=True)
    imports = time.perf_counter() - started
    started = time.perf_counter()
    server = TemporaryServer()
    try:
        server.wait_ready()
        ready = time.perf_counter() - started
    finally:
        server.stop()
    return {"imports_s": round(imports, 2), "temporary_server_s": round(ready, 2)}


def store_io_seconds(store: Path, session_id: str) -> float:
    """Reading every input of the PS stage of a finished round and writing its outputs again (into
    a copy beside it, same chunks and codecs): the store's share of the PS stage."""
    import zarr

    from harvest_tasks.store.reads import read_array

    group = zarr.open_group(str(store / f"{session_id}.zarr" / "round-0"), mode="r")
    started = time.perf_counter()
    outputs = {name: read_array(group[name]) for name in ("marginals", "marginal_origin", "marginal_mass", "mean",
                                                          "cov")}
    for name in ("heatmaps", "rois", "cubes"):
        read_array(group[name])
    copy = zarr.open_group(str(store / "io-copy.zarr"), mode="w")
    for name, values in outputs.items():
        source = group[name]
        target = copy.create_array(name, shape=source.shape, chunks=source.chunks, dtype=source.dtype,
                                   compressors=source.compressors, fill_value=source.fill_value)
        target[:] = values
    return time.perf_counter() - started


def report_seconds(session: Path, store: Path) -> float:
    from harvest_tasks.products.report import build_report
    from harvest_tasks.session.loading import load_session

    started = time.perf_counter()
    build_report(str(store), load_session(session), out=str(store / "report-again"))
    return time.perf_counter() - started


def breakdown(run: dict, startup: dict, store_io_s: float, report_s: float, frames: int, chunk_frames: int) -> dict:
    """A run's wall time by part: its stages (the PS stage's store I/O measured apart), the
    report, Prefect's start-up, and the rest per task run (the flow engine: plan, a task per chunk
    of `evidence` on a heatmap-only session, one for each other stage, PS included, the report)."""
    stage_total = sum(run["stage_s"].values())
    chunks = -(-frames // chunk_frames)
    task_runs = 1 + chunks + 5 + 1
    rest = run["wall_s"] - stage_total - report_s - startup["temporary_server_s"]
    return {**{f"{stage}_s": s for stage, s in run["stage_s"].items()},
            "ps_store_io_s": round(store_io_s, 2), "report_s": round(report_s, 2),
            "prefect_startup_s": startup["temporary_server_s"], "imports_s": startup["imports_s"],
            "task_runs": task_runs, "prefect_per_task_s": round(rest / task_runs, 3)}


def bench_throughput(short: int = 10, long: int = 70, rerun_frames: int = 60, demo: bool = False,
                     workdir: str | None = None, repeats: int = 3) -> dict:
    from harvest_tasks.synthetic.scenes import make_synthetic_session
    from storage_schemas.configs import PipelineConfig

    with tempfile.TemporaryDirectory(dir=workdir) as scratch:
        root = Path(scratch)
        warm = make_synthetic_session(root / "warm-up", num_frames=short, seed=2).path
        harvest_run(warm, root / "warm-up-store")  # the first run after install pays for cold file caches
        sessions = {frames: make_synthetic_session(root / f"walk{frames}", num_frames=frames, seed=0).path
                    for frames in (short, long)}
        runs: dict[int, list[dict]] = {short: [], long: []}
        for repeat in range(repeats):
            for frames, session in sessions.items():
                runs[frames].append(harvest_run(session, root / f"store{frames}-{repeat}"))
        walls = {frames: [run["wall_s"] for run in done] for frames, done in runs.items()}
        marginal_run = (np.median(walls[long]) - np.median(walls[short])) / (long - short)
        # The VM's interference only ever adds time: the fastest of each length is its cost with the
        # least of it.
        marginal_fastest = (min(walls[long]) - min(walls[short])) / (long - short)
        # The same frames' bench-ps cost: the long run's frames beyond the short run's count, the
        # median of `repeats` passes frame by frame.
        ps_long = np.median([ps_seconds(sessions[long], root / f"store{long}-0") for _ in range(repeats)], axis=0)
        marginal_ps = float(ps_long[short:].sum()) / (long - short)

        session = make_synthetic_session(root / f"rerun{rerun_frames}", num_frames=rerun_frames, seed=1).path
        first = harvest_run(session, root / "rerun-store")
        again = harvest_run(session, root / "rerun-store")
        startup = startup_seconds()
        result = {
            "marginal": {
                "frames": [short, long], "repeats": repeats,
                "run_wall_s": {str(frames): done for frames, done in walls.items()},
                "run_ms_per_frame": round(1000 * marginal_run, 1),
                "bench_ps_ms_per_frame": round(1000 * marginal_ps, 1),
                "ratio": round(marginal_run / marginal_ps, 2),
                "fastest_run_ms_per_frame": round(1000 * marginal_fastest, 1),
                "fastest_ratio": round(marginal_fastest / marginal_ps, 2),
            },
            "rerun": {"frames": rerun_frames, "first_s": first["wall_s"], "again_s": again["wall_s"],
                      "share": round(again["wall_s"] / first["wall_s"], 3),
                      "chunks_computed_again": again["chunks_computed"]},
            "startup": startup,
        }
        long_session, long_store = root / f"walk{long}", root / f"store{long}-0"
        middle = sorted(runs[long], key=lambda run: run["wall_s"])[len(runs[long]) // 2]  # the median run
        result["breakdown"] = {f"{long}_frames": breakdown(
            middle, startup, store_io_seconds(long_store, long_session.name), report_seconds(long_session, long_store),
            long, PipelineConfig().chunk_frames)}
        if demo:
            result["demo"] = demo_run(root)
    result["load_average"] = round(os.getloadavg()[0], 2)
    return result


def every_person_session(session: Path, target: Path) -> Path:
    """A copy of a session directory whose session.toml sets no `persons`: everyone is found."""
    shutil.copytree(session, target, dirs_exist_ok=True)
    manifest = target / "session.toml"
    lines = manifest.read_text().splitlines(keepends=True)
    manifest.write_text("".join(line for line in lines if not line.startswith("persons")))
    return target


def person_frames(store: Path, session_id: str) -> int:
    """The (frame, person) pairs a finished round's PS solved: its `present` flags."""
    import zarr

    return int(np.asarray(zarr.open_group(str(store / f"{session_id}.zarr" / "round-0"), mode="r")["present"]).sum())


def demo_run(root: Path) -> dict:
    """`harvest run` of the Pose2Sim demo session (fetched and cached as `harvest demo` does), and
    of the same recording with every person (the balancing trial's default run)."""
    from harvest_tasks.heatmaps.models import pull_models
    from harvest_tasks.session.demo import build_demo_session

    pull_models()
    session = build_demo_session(root / "demo")
    run = harvest_run(session, root / "demo-store")
    everyone = every_person_session(session, root / "every-person" / session.name)
    everyone_run = harvest_run(everyone, root / "every-person-store")
    solved = person_frames(root / "every-person-store", session.name)
    # The evidence stage of a video by part (decode, convert, detect, track, crop, model, store write).
    parts = subprocess.run([sys.executable, str(Path(__file__).with_name("bench_heatmaps.py")), "--frames", "100",
                            "--workdir", str(root / "demo-heatmaps")], capture_output=True, text=True, check=True)
    return {"frames": 100, "wall_s": run["wall_s"], "frames_per_s": round(100 / run["wall_s"], 2),
            "stage_s": run["stage_s"], "heatmaps_breakdown": json.loads(parts.stdout.strip().splitlines()[-1]),
            "every_person": {"wall_s": everyone_run["wall_s"], "stage_s": everyone_run["stage_s"],
                             "person_frames": solved,
                             "ps_ms_per_person_frame": round(1000 * everyone_run["stage_s"]["ps"] / solved, 1)}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--short", type=int, default=10)
    parser.add_argument("--long", type=int, default=70)
    parser.add_argument("--repeats", type=int, default=3, help="runs of each length, alternating")
    parser.add_argument("--rerun-frames", type=int, default=60)
    parser.add_argument("--demo", action="store_true", help="also run the demo session (video, the 2D model)")
    parser.add_argument("--workdir", default=None)
    args = parser.parse_args(argv)
    print(json.dumps(bench_throughput(args.short, args.long, args.rerun_frames, args.demo, args.workdir,
                                  args.repeats)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

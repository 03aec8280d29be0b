"""The single-view 3D network on the demo session (`harvest bench single-view`; docs/method.md,
Single-view network).

Harvest round 0 of the Pose2Sim demo with the generic BlazePose-Full (or reuse the finished round
in WORKDIR/store-round0 that bench/bench_personalize.py leaves), train the single-view network
from scratch on the round's annotations of the fine-tune frames (alternate blocks of 20 frames,
all 4 views), and on the HELD-OUT frames compare it with the baseline of predicting the training
set's mean pose for every view: 2D error in pixels of the round's 256-pixel crops, absolute depth
error (metres, relative to the mid-hip). Both are agreement with the multi-view harvest, not
accuracy: the session has no ground truth.

    .venv/bin/python bench/bench_single_view.py [--epochs 40] [--input-size 128] [--seed 0]

Prints one JSON object on stdout, progress on stderr; the store is only read when it has a round.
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

from harvest_tasks.device import default_device
from harvest_tasks.products.single_view import SingleViewConfig


def bench_single_view(workdir: str | os.PathLike | None = None, config=None, out: str | os.PathLike | None = None,
                      progress=None) -> dict:
    """Harvest round 0 of the demo session under `workdir` (reused when a round is finished there,
    in `workdir`/store-round0, as `bench/bench_personalize.py` leaves it), train the single-view
    network on the fine-tune frames (alternate blocks of 20) and evaluate it on the held-out ones
    against the mean training pose: 2D error in the round's crop pixels (256), depth error in
    metres relative to the mid-hip."""
    from harvest_tasks import stages
    from harvest_tasks.products.single_view import SingleViewConfig, latest_round, train3d
    from harvest_tasks.session.demo import build_demo_session
    from harvest_tasks.session.loading import load_session
    from storage_schemas.configs import PipelineConfig

    config = config or SingleViewConfig()
    progress = progress or log_progress  # each stage's count on stderr when it ends
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as scratch:
        root = Path(workdir) if workdir is not None else Path(scratch)
        session = load_session(build_demo_session(root))
        store = str(root / "store-round0")
        try:
            round_index = latest_round(store, session.session_id)
            harvest_s = None
        except ValueError:
            t = time.perf_counter()
            stages.run_all_stages(stages.HarvestContext(session, store, PipelineConfig(), 0, progress=progress))
            round_index, harvest_s = 0, round(time.perf_counter() - t, 1)
        figures = train3d([session.root], store, out or Path(scratch) / "single-view-3d.pt", config, round_index,
                          device=default_device(), progress=progress)
    trained, baseline = figures["heldout"], figures["heldout_mean_pose"]
    keys = ("xy_px_mean", "xy_px_median", "z_abs_mean", "z_abs_median")
    return {
        "session": session.session_id, "round": round_index, "device": str(default_device()),
        "threads": torch.get_num_threads(), "config": config.model_dump(mode="json"),
        "train_views": figures["train"]["views"], "heldout_views": trained["views"], "heldout_joints": trained.get("joints"),
        "heldout": trained, "heldout_mean_pose": baseline,
        "heldout_over_mean_pose": {k: round(trained[k] / baseline[k], 3) for k in keys if k in trained and baseline.get(k)},
        "train_fit": figures["train_fit"], "epoch_losses": figures["train"]["epoch_losses"],
        "units": {"xy": "pixels of the round's 256-pixel crops", "z": "metres, camera depth relative to the mid-hip"},
        "seconds": {"harvest_round0": harvest_s, "train": figures["train"]["seconds"],
                    "total": round(time.perf_counter() - started, 1)},
        "model": str(out) if out else None, "load_average": round(os.getloadavg()[0], 2),
    }



def log(message: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def log_progress(stage: str, done: int, total: int) -> None:
    if done == total:
        log(f"  {stage}: {done}/{total}")


def main() -> None:
    defaults = SingleViewConfig()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/harvest-bench-personalize"))
    parser.add_argument("--epochs", type=int, default=defaults.epochs)
    parser.add_argument("--input-size", type=int, default=defaults.input_size)
    parser.add_argument("--channels", type=int, default=defaults.channels)
    parser.add_argument("--learning-rate", type=float, default=defaults.learning_rate)
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--seed", type=int, default=0, help="initialisation, batch order, augmentation")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--out", type=Path, default=None, help="keep the trained model here")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    config = SingleViewConfig(epochs=args.epochs, input_size=args.input_size, channels=args.channels,
                              learning_rate=args.learning_rate, batch_size=args.batch_size, seed=args.seed)
    log(f"single-view network: {config.epochs} epochs, input {config.input_size}, {config.channels} channels, "
        f"seed {config.seed}, {torch.get_num_threads()} threads")
    result = bench_single_view(args.workdir, config, args.out)
    trained, baseline = result["heldout"], result["heldout_mean_pose"]
    log(f"held-out: {trained['xy_px_mean']:.1f} px / {100 * trained['z_abs_mean']:.1f} cm (mean), mean pose "
        f"{baseline['xy_px_mean']:.1f} px / {100 * baseline['z_abs_mean']:.1f} cm; train {result['seconds']['train']} s")
    print(json.dumps(result))


if __name__ == "__main__":
    main()

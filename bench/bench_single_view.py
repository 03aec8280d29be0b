"""The single-view 3D network on the demo session (PAPER.md section 6; `harvest bench single-view`).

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
import sys
import time
from pathlib import Path

import torch

from harvest_tasks.benchmarks import bench_single_view
from harvest_tasks.single_view import SingleViewConfig


def log(message: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def progress(stage: str, done: int, total: int) -> None:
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
    result = bench_single_view(args.workdir, config, args.out, progress)
    trained, baseline = result["heldout"], result["heldout_mean_pose"]
    log(f"held-out: {trained['xy_px_mean']:.1f} px / {100 * trained['z_abs_mean']:.1f} cm (mean), mean pose "
        f"{baseline['xy_px_mean']:.1f} px / {100 * baseline['z_abs_mean']:.1f} cm; train {result['seconds']['train']} s")
    print(json.dumps(result))


if __name__ == "__main__":
    main()

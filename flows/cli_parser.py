"""The `harvest` command line's arguments: a subcommand per command, each set to call its handler
in flows/commands/."""

from __future__ import annotations

import argparse
from pathlib import Path

from flows.commands.learning import cmd_personalize, cmd_predict3d, cmd_train3d
from flows.commands.operations import cmd_bench, cmd_models_pull, cmd_serve
from flows.commands.products import cmd_evaluate, cmd_export
from flows.commands.run import cmd_demo, cmd_run
from harvest_tasks.store.uris import DEFAULT_STORE

DESCRIPTION = ("The `harvest` command line. Every command prints progress on long work and exits non-zero with a\n"
               "one-line reason on bad input.")


class _BenchmarkNames:
    """The bench command's choices, read from `bench` only when argparse checks or lists them: the
    other commands run without importing the benchmarks."""

    def __contains__(self, name: object) -> bool:
        return name in _benchmark_names()

    def __iter__(self):
        return iter(_benchmark_names())


def _benchmark_names() -> list[str]:
    from bench import BENCHMARKS

    return list(BENCHMARKS)


def _sizes(text: str) -> tuple[int, ...]:
    """A comma-separated list of positive integers: "100,550,1000"."""
    try:
        values = tuple(int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of integers: {text!r}") from None
    if min(values) < 1:
        raise argparse.ArgumentTypeError(f"not all positive: {text!r}")
    return values


def add_runner_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runner", choices=["threads", "dask"], default="threads",
                        help="threads in this process, or a Dask cluster (local unless --dask-address)")
    parser.add_argument("--workers", type=int, default=2, help="parallel chunk tasks (threads or local Dask workers)")
    parser.add_argument("--dask-address", help="scheduler of an existing Dask cluster, e.g. tcp://10.0.0.5:8786")


def add_verbose_argument(parser: argparse.ArgumentParser) -> None:
    """For the commands that run flows: Prefect's per-state log lines are in its UI; this shows them here too."""
    parser.add_argument("--verbose", action="store_true",
                        help="also print Prefect's log lines of every flow and task run (always in the Prefect UI)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="harvest", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="harvest 3D annotations from one session")
    run.add_argument("session", type=Path)
    run.add_argument("--store", default=DEFAULT_STORE)
    run.add_argument("--config", type=Path)
    run.add_argument("--frames", help="A:B, session frames to process")
    add_runner_arguments(run)
    add_verbose_argument(run)
    run.set_defaults(func=cmd_run)

    serve = sub.add_parser("serve", help="serve the scheduled scan of a root of sessions (Prefect deployment)")
    serve.add_argument("--sessions-root", required=True, help="local folder or s3:// URI holding session directories")
    serve.add_argument("--store", default=DEFAULT_STORE)
    serve.add_argument("--cron", default="*/15 * * * *")
    serve.add_argument("--config", type=Path)
    serve.add_argument("--model-concurrency", type=int, default=1, help="2D model tasks running at once")
    serve.set_defaults(func=cmd_serve)

    export = sub.add_parser("export", help="export a finished round")
    export.add_argument("session")
    export.add_argument("--store", default=DEFAULT_STORE)
    export.add_argument("--round", type=int, default=0)
    export.add_argument("--format", choices=["npz", "coco", "trc", "training-set", "bvh"], required=True)
    export.add_argument("--crops", action="store_true", help="coco: write person crops beside the JSON (sessions with videos)")
    export.add_argument("--bvh-up", choices=["y", "z"], help="bvh: the file's up axis (default y, the BVH convention)")
    export.add_argument("--bvh-units", choices=["m", "cm"], help="bvh: metres (default) or centimetres")
    export.add_argument("--out", type=Path, required=True)
    export.set_defaults(func=cmd_export)

    evaluate = sub.add_parser("evaluate", help="evaluate a finished round (ground truth, leave-one-camera-out, consistency)")
    evaluate.add_argument("session", type=Path)
    evaluate.add_argument("--store", default=DEFAULT_STORE)
    evaluate.add_argument("--round", type=int, default=0)
    evaluate.add_argument("--out", help="report folder or URI (default <store>/<session_id>.report/round-<k>)")
    evaluate.add_argument("--reference-store", help="also score against a reference harvest in this store "
                          "(e.g. the recording harvested from all cameras)")
    evaluate.add_argument("--reference-session", type=Path, help="the reference's session directory (default: SESSION)")
    evaluate.add_argument("--reference-round", type=int, default=0)
    evaluate.set_defaults(func=cmd_evaluate)

    demo = sub.add_parser("demo", help="fetch the demo session and the generic model, run everything, report")
    demo.add_argument("--workdir", type=Path, default=Path("harvest-demo"))
    demo.add_argument("--store", default=None, help="defaults to WORKDIR/store")
    demo.add_argument("--which", choices=["Demo_SinglePerson", "Demo_MultiPerson"], default="Demo_SinglePerson")
    demo.add_argument("--multi-person", action="store_true",
                      help="harvest every person of Demo_MultiPerson (the same as --which Demo_MultiPerson)")
    add_verbose_argument(demo)
    demo.set_defaults(func=cmd_demo)

    models = sub.add_parser("models", help="the generic 2D model")
    models_sub = models.add_subparsers(dest="models_command", required=True)
    pull = models_sub.add_parser("pull", help="fetch and convert the generic 2D model into the cache")
    pull.add_argument("--model", metavar="SPEC", default=None,
                      help="the heatmap model to fetch, e.g. blazepose-heavy or blazepose-lite, ahead of an "
                           "offline run (default: the default model, blazepose-full); the person detector comes too")
    pull.set_defaults(func=cmd_models_pull)

    bench = sub.add_parser("bench", help="benchmarks, printed as JSON")
    # A metavar of its own: argparse would otherwise list the choices, importing `bench`, as it builds the parser.
    bench.add_argument("what", choices=_BenchmarkNames(), metavar="NAME", help="the benchmark: %(choices)s")
    bench.add_argument("--json", action="store_true")
    bench.add_argument("--data", type=Path, help="the benchmark's data directory (shelf: the Shelf test range)")
    bench.add_argument("--evidence", choices=("keypoints", "heatmaps"),
                       help="shelf: the candidates as PAF-grouped keypoints (default) or full-frame heatmaps")
    bench.add_argument("--device", help="torch device of every stage (cpu, cuda, cuda:1); default: cuda when present")
    bench.add_argument("--batch", type=int, help="ps, pipeline: also (ps) or instead (pipeline) solve frames this many "
                                                 "at a time by exact dense inference, the GPU path")
    bench.add_argument("--concurrency", type=int, default=1,
                       help="runs sharing this machine's cores at once (threads = cores // N)")
    bench.add_argument("--frames", type=_sizes, metavar="A,B,C",
                       help="scale: the frames series' three session lengths (default 100,550,1000; the resume "
                            "kills and resumes the longest)")
    bench.add_argument("--people", type=_sizes, metavar="N,...", help="scale: the people series' counts (default 2,4,8)")
    bench.add_argument("--people-frames", type=int, metavar="N", help="scale: the people series' frames (default 200)")
    bench.add_argument("--repeats", type=int, metavar="N",
                       help="scale: runs of each size, each figure the least of them (default 1); trial: runs "
                            "of each way, alternating (default 5)")
    bench.add_argument("--chunk-frames", type=int, metavar="N", help="scale: the runs' chunk_frames (default the config's)")
    bench.set_defaults(func=cmd_bench)

    personalize = sub.add_parser("personalize", help="fine-tune the 2D model on its own harvest, then harvest again")
    personalize.add_argument("sessions", nargs="+", type=Path)
    personalize.add_argument("--store", default=DEFAULT_STORE)
    personalize.add_argument("--rounds", type=int, default=1)
    personalize.add_argument("--arm", choices=["ps-sel", "ps", "hm-sel", "hm"], default="ps-sel")
    personalize.add_argument("--epochs", type=int, help="fine-tuning epochs (default 4)")
    personalize.add_argument("--config", type=Path)
    personalize.add_argument("--no-loco", action="store_true", help="skip the leave-one-camera-out evaluation")
    add_verbose_argument(personalize)
    personalize.set_defaults(func=cmd_personalize)

    train3d = sub.add_parser("train3d", help="train the single-view 3D network on harvested annotations")
    train3d.add_argument("sessions", nargs="+", type=Path)
    train3d.add_argument("--store", default=DEFAULT_STORE)
    train3d.add_argument("--epochs", type=int, help="default 40")
    train3d.add_argument("--input-size", type=int, help="network input side, a multiple of 32 (default 128; the "
                         "round's 256-pixel crops are resampled to it)")
    train3d.add_argument("--learning-rate", type=float, help="RMSprop, cosine-decayed (default 2.5e-4)")
    train3d.add_argument("--round", type=int, help="harvest round to train on (default: the latest finished)")
    train3d.add_argument("--out", type=Path, default=Path("single-view-3d.pt"))
    train3d.set_defaults(func=cmd_train3d)

    predict3d = sub.add_parser("predict3d", help="3D joints of the person in one image (single-view network)")
    predict3d.add_argument("image", type=Path)
    predict3d.add_argument("--model", type=Path, required=True)
    predict3d.add_argument("--roi", help="X,Y,SIDE[,ROTATION] person crop in image pixels (default: detector)")
    predict3d.set_defaults(func=cmd_predict3d)
    return parser

"""The `harvest` command line. Every command prints progress on long work and exits non-zero with a
one-line reason on bad input."""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys
import time
from pathlib import Path

from storage_schemas.errors import HarvestError, user_error
from harvest_tasks.store.uris import DEFAULT_STORE


def _import_flow() -> None:
    """Import the harvest flow once the API is set (with none, importing it hooks Prefect's own
    temporary server, which costs seconds to import), while our server is still starting."""
    importlib.import_module("flows.harvest_session")


def cmd_run(args: argparse.Namespace) -> int:
    from flows.prefect_api import early_server

    with early_server() as server:
        return _run_session(args, server)


def _run_session(args: argparse.Namespace, server) -> int:
    from flows.already_harvested import finished_run
    from harvest_tasks.session.loading import load_session
    from storage_schemas.configs import load_config
    from storage_schemas.manifest import FrameRange

    config = load_config(args.config)
    frames = FrameRange.parse(args.frames) if args.frames else None
    session = load_session(args.session, frames)  # validate everything before anything is written
    print(f"harvest: session {session.session_id}: {len(session.camera_names)} cameras, "
          f"frames {session.frames.start}:{session.frames.stop}, store {args.store}", file=sys.stderr)
    results = finished_run(session, args.store, config)
    if results is not None:
        print(f"harvest: {session.session_id} is already harvested in this store with these inputs and this "
              "config: nothing to compute", file=sys.stderr)
    else:
        from flows.prefect_api import prefect_api
        from flows.runners import task_runner
        from flows.warm_up import warm_up

        if args.runner == "threads":  # the tasks run in this process: their models can load now
            warm_up(session, config)
        # Before prefect_api: an existing Dask cluster is checked against the API configured by
        # the user, not against the temporary server that its remote workers could not reach.
        runner = task_runner(args.runner, args.workers, args.dask_address)
        with prefect_api(server, prepare=_import_flow):
            from flows.display import prefect_console, stage_progress
            from flows.harvest_session import harvest_session
            from flows.progress import reporting_to

            with prefect_console(args.verbose), stage_progress() as progress, reporting_to(progress):
                results = harvest_session.with_options(task_runner=runner)(str(args.session), args.store, config, frames)
    for result in results:
        figures = " ".join(f"{k}={v:.4g}" for k, v in result.figures.items())
        print(f"{result.stage:10s} {result.chunks_computed}/{result.chunks_total} chunks computed "
              f"{result.seconds:8.2f} s {figures}")
    from harvest_tasks.products.report import default_report_dir

    print(f"results: {results[-1].uri}")
    print(f"report:  {default_report_dir(args.store, session.session_id)}/report.html")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from flows.display import prefect_console, stage_progress
    from flows.prefect_api import early_server, prefect_api
    from flows.progress import reporting_to
    from flows.warm_up import warm_up
    from harvest_tasks.heatmaps.models import pull_models
    from harvest_tasks.products.report import build_report
    from harvest_tasks.session.demo import build_demo_session
    from harvest_tasks.session.loading import load_session
    from storage_schemas.configs import PipelineConfig

    started = time.perf_counter()
    with early_server() as server:  # starts while the model and the session are fetched
        print("harvest: fetching the generic 2D model and the demo session (cached after the first time)",
              file=sys.stderr)
        pull_models()
        which = "Demo_MultiPerson" if args.multi_person else args.which
        session_path = build_demo_session(args.workdir, which=which)
        store = args.store or str(Path(args.workdir) / "store")
        warm_up(load_session(session_path), PipelineConfig())  # see _run_session
        with prefect_api(server, prepare=_import_flow):
            from flows.harvest_session import harvest_session

            with prefect_console(args.verbose), stage_progress() as progress, reporting_to(progress):
                results = harvest_session(str(session_path), store, PipelineConfig(), report=False)
    report = build_report(store, load_session(session_path), stage_results=results)
    figures = report.figures
    print(f"demo session {session_path.name}: harvested in {time.perf_counter() - started:.1f} s")
    for person in figures.persons if len(figures.persons) > 1 else []:
        print(f"  person {person.person_id}: frames {person.first_frame}-{person.last_frame} ({person.frames_present} present), "
              f"{100 * person.selected_fraction:.0f}% selected, reprojection {person.reprojection_px:.1f} px")
    print(f"  selected annotations: {100 * figures.selected_fraction:.0f}% of joints")
    print(f"  median reprojection error: {figures.reprojection_px:.1f} px (selected joints {figures.reprojection_px_selected:.1f} px)")
    print(f"  limb-length variation over time: {figures.limb_stability_pct_median:.1f}% (median over limbs)")
    print(f"session: {session_path}\nstore:   {results[-1].uri}\nreport:  {report.html}")
    return 0


def load_session_id(path: Path) -> str:
    from harvest_tasks.session.loading import infer_manifest

    return infer_manifest(Path(path)).session_id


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


def cmd_export(args: argparse.Namespace) -> int:
    from harvest_tasks.products.exports import export_round
    from harvest_tasks.session.loading import load_session

    bvh_options = {"up": getattr(args, "bvh_up", None), "units": getattr(args, "bvh_units", None)}
    for name, value in bvh_options.items():
        if value is not None and args.format != "bvh":
            raise HarvestError(f"--bvh-{name} is for --format bvh, not {args.format}")
    # coco and training-set need the rig (and videos), trc and bvh the fps: the loaded session; npz the id.
    session = args.session
    if Path(args.session).is_dir():
        session = load_session_id(args.session) if args.format == "npz" else load_session(args.session)
    options = {"images": "crops"} if args.format == "coco" and getattr(args, "crops", False) else {}
    if args.format == "bvh":
        options = {name: value for name, value in bvh_options.items() if value is not None}
    out = export_round(args.format, args.store, session, args.out, args.round, **options)
    for path in out if isinstance(out, list) else [out]:
        print(f"wrote {path}")
    return 0


def check_out(out: str | Path | None, folder: bool) -> None:
    """Refuse a local --out of the wrong kind (a file for a folder, a folder for a file) before
    the work that ends in writing it: minutes of evaluation or training."""
    from harvest_tasks.store.uris import local_path

    path = local_path(out) if out is not None else None
    if path is None:
        return
    if folder and path.exists() and not path.is_dir():
        raise HarvestError(f"--out {path} is a file, expected a folder (or a new path)")
    if not folder and path.is_dir():
        raise HarvestError(f"--out {path} is a directory, expected the file to write")


def cmd_evaluate(args: argparse.Namespace) -> int:
    from flows.display import stage_progress
    from harvest_tasks.products.evaluation import evaluate_round
    from harvest_tasks.session.loading import load_session

    if not Path(args.session).is_dir():
        raise HarvestError(f"harvest evaluate needs the session directory (for its calibration), got {args.session}")
    check_out(args.out, folder=True)
    session = load_session(args.session)
    if args.reference_session is not None and args.reference_store is None:
        raise HarvestError("--reference-session names the reference's session; give its store with --reference-store")
    with stage_progress() as progress:
        result = evaluate_round(args.store, session, args.round, out=args.out, progress=progress,
                                reference_store=args.reference_store, reference_session=args.reference_session,
                                reference_round=args.reference_round)
    print("\n".join(result.summary_lines()))
    print(f"evaluation: {result.files['evaluation.json']}")
    return 0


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


def cmd_bench(args: argparse.Namespace) -> int:
    from bench import run_benchmark
    from harvest_tasks.threads import threads_for_tasks

    threads_for_tasks(args.concurrency)
    if args.data is not None and args.what != "shelf":
        raise HarvestError(f"--data is for the shelf benchmark, not {args.what}")
    if args.evidence is not None and args.what != "shelf":
        raise HarvestError(f"--evidence is for the shelf benchmark, not {args.what}")
    if args.batch is not None and args.what not in ("ps", "pipeline"):
        raise HarvestError(f"--batch is for the ps and pipeline benchmarks, not {args.what}")
    if args.device is not None:
        import os

        import torch

        from harvest_tasks.device import DEVICE_ENV

        try:
            torch.empty(0, device=args.device)
        except (RuntimeError, ValueError, AssertionError) as err:  # a CPU-only torch asserts on "cuda"
            raise HarvestError(f"--device {args.device}: {str(err).splitlines()[0]}") from None
        os.environ[DEVICE_ENV] = args.device  # every stage's default device, in this process
    options = {"data": args.data, "batch": args.batch, "evidence": args.evidence}
    result = run_benchmark(args.what, **{k: v for k, v in options.items() if v is not None})
    print(json.dumps(result) if args.json else json.dumps(result, indent=2))
    return 0


def cmd_personalize(args: argparse.Namespace) -> int:
    from flows.display import prefect_console, stage_progress
    from flows.prefect_api import early_server, prefect_api
    from flows.progress import reporting_to
    from harvest_tasks.products.personalize import PersonalizeConfig
    from storage_schemas.configs import load_config

    with early_server() as server:
        config = load_config(args.config)
        pconfig = config_from_options(PersonalizeConfig, arm=args.arm, epochs=args.epochs)
        with prefect_api(server):
            from flows.personalize import personalize  # once the API is set (see _run_session)

            with prefect_console(args.verbose), stage_progress() as progress, reporting_to(progress):
                summaries = personalize([str(s) for s in args.sessions], args.store, args.rounds, args.arm, config,
                                        pconfig, loco=not args.no_loco)
    for summary in summaries:
        for model in summary["models"]:
            print(f"{summary['session_id']} round {model['round_index']}: {model['model_spec']}"
                  f"{' (reused)' if model['reused'] else ''}")
        print("\n".join(heldout_lines(summary["session_id"], summary["evaluation"])))
    return 0


def heldout_lines(session_id: str, evaluation: list[dict]) -> list[str]:
    """What `harvest personalize` prints of each round's held-out figures (`heldout_figures`):
    a line per round (and per person where there are several) of medians, then each joint's
    leave-one-camera-out error from the first round to the last."""
    lines = []
    for figures in evaluation:
        lines.append(f"{session_id} round {figures['round']} held-out frames: {_error_medians(figures)}")
        if len(figures.get("persons", [])) > 1:
            for person in figures["persons"]:
                lines.append(f"  person {person['person']} ({person['frames']} frames): {_error_medians(person)}")
    if len(evaluation) < 2:
        return lines
    first, last = evaluation[0], evaluation[-1]
    before, after = first.get("loco_median_px_per_joint"), last.get("loco_median_px_per_joint")
    if before and after:
        changes = ", ".join(f"{joint} {_number(before[joint])} -> {_number(after.get(joint))}" for joint in before)
        lines.append(f"{session_id} leave-one-camera-out per joint, round {first['round']} -> {last['round']} "
                     f"(px, medians): {changes}")
    return lines


def _number(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.1f}"


def _error_medians(figures: dict) -> str:
    def px(name: str) -> str:
        value = figures.get(f"{name}_median_px")
        return "n/a" if value is None else f"{value:.2f} px"

    limbs = figures.get("limb_stability_pct_median")
    return (f"reprojection {px('reprojection')}, leave-one-camera-out {px('loco')}, camera agreement "
            f"{px('camera_agreement')}, limb-length variation {'n/a' if limbs is None else f'{limbs:.2f} %'} (medians)")


def config_from_options(model: type, **options):
    """`model` (a pydantic config) from the command's options, those not given left at their
    defaults; a bad value is a one-line HarvestError naming its option."""
    from pydantic import ValidationError

    try:
        return model(**{name: value for name, value in options.items() if value is not None})
    except ValidationError as err:
        first = err.errors()[0]
        option = "--" + str(first["loc"][0]).replace("_", "-") if first.get("loc") else model.__name__
        raise HarvestError(f"{option} {first.get('input')!r}: {first['msg']}") from None


def cmd_train3d(args: argparse.Namespace) -> int:
    from flows.display import stage_progress
    from harvest_tasks.products.single_view import SingleViewConfig, train3d

    config = config_from_options(SingleViewConfig, epochs=args.epochs, input_size=args.input_size,
                                 learning_rate=args.learning_rate)
    check_out(args.out, folder=False)
    with stage_progress() as progress:
        figures = train3d([str(s) for s in args.sessions], args.store, args.out, config,
                          round_index=args.round, progress=progress)
    print(json.dumps(figures, indent=1))
    return 0


def cmd_predict3d(args: argparse.Namespace) -> int:
    from harvest_tasks.products.single_view import parse_roi, predict_image_file

    print(json.dumps(predict_image_file(args.image, args.model, parse_roi(args.roi) if args.roi else None)))
    return 0


def add_runner_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runner", choices=["threads", "dask"], default="threads",
                        help="threads in this process, or a Dask cluster (local unless --dask-address)")
    parser.add_argument("--workers", type=int, default=2, help="parallel chunk tasks (threads or local Dask workers)")
    parser.add_argument("--dask-address", help="scheduler of an existing Dask cluster, e.g. tcp://10.0.0.5:8786")


def add_verbose_argument(parser: argparse.ArgumentParser) -> None:
    """For the commands that run flows: Prefect's per-state log lines are in its UI; this shows them here too."""
    parser.add_argument("--verbose", action="store_true",
                        help="also print Prefect's log lines of every flow and task run (always in the Prefect UI)")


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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="harvest", description=__doc__)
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


class _WarningsToStderr(logging.Handler):
    """Library warnings (a short video, a calibration size mismatch) as `harvest: warning:` lines."""

    def emit(self, record: logging.LogRecord) -> None:
        print(f"harvest: warning: {record.getMessage()}", file=sys.stderr)


def _show_warnings() -> None:
    logger = logging.getLogger("harvest_tasks")
    if not any(isinstance(h, _WarningsToStderr) for h in logger.handlers):
        handler = _WarningsToStderr(level=logging.WARNING)
        logger.addHandler(handler)


def _written_by(args: argparse.Namespace) -> str | None:
    """Where the command writes (its --out, else its store), for an OSError that names no file."""
    for option in ("out", "store", "workdir"):
        if getattr(args, option, None) is not None:
            return str(getattr(args, option))
    return None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _show_warnings()
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("harvest: interrupted; finished chunks are kept and the next run resumes after them", file=sys.stderr)
        return 130
    except Exception as err:
        # Only the project's errors and the environment's (read-only or full disk, unreachable
        # endpoint) are the user's to fix; anything else is a bug and keeps its traceback.
        reported = user_error(err, written=_written_by(args))
        if reported is None:
            raise
        message = str(reported).splitlines()[0] if str(reported) else type(reported).__name__
        print(f"harvest: error: {message}", file=sys.stderr)
        return 2


def entry() -> None:
    """The `harvest` command: main(), then an exit that skips the interpreter's teardown.

    Once the command is done, freeing every module and object of torch, Prefect and the rest one
    by one took 1.7-2 s of a run's wall time (`python -c "import torch"` alone spends a second
    exiting). What an exit must do is done here first: other threads are joined and the atexit
    handlers run (temporary folders, parked video decoders, Dask clusters, log handlers), then
    the streams are flushed and the process ends at once.
    """
    import atexit
    import os
    import threading
    import traceback

    from harvest_tasks.threads import share_cores

    share_cores()  # at start, before torch loads: this process counts among the machine's harvests
    code = 1
    try:
        code = main() or 0
    except SystemExit as done:  # argparse's --help and usage errors
        code = done.code if isinstance(done.code, int) else (0 if done.code is None else 1)
        if done.code is not None and not isinstance(done.code, int):
            print(done.code, file=sys.stderr)
    except BaseException:  # a bug: its traceback, as the interpreter would print it
        traceback.print_exc()
    finally:
        threading._shutdown()  # what the interpreter does first at exit: join non-daemon threads
        atexit._run_exitfuncs()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


if __name__ == "__main__":
    entry()

"""`harvest run` and `harvest demo`: harvesting a session through the flow, with its temporary
Prefect server started first."""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path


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

        # The tasks that run in this process can load their models now: all of them with threads;
        # with Dask the whole-stage tasks (a video's evidence, persons to selection), which Prefect
        # runs in the flow's process, and the report.
        warm_up(session, config, ps_here=args.runner == "threads")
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

"""The harvest flow: wiring only. A planning task validates the session and records every stage's
key in the store; each stage then runs as Prefect tasks (one per frame chunk for the chunked
stages) that call harvest_tasks.stages and return small StageResults, never arrays."""

from __future__ import annotations

import os

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")

from prefect import flow, task, unmapped  # noqa: E402
from prefect.context import TaskRunContext  # noqa: E402
from prefect.futures import as_completed  # noqa: E402
from pydantic import BaseModel  # noqa: E402

from flows.artifacts import RunProgress, report_task  # noqa: E402
from harvest_tasks import stages  # noqa: E402
from harvest_tasks.session.loading import load_session  # noqa: E402
from harvest_tasks.store.layout import SessionLock  # noqa: E402
from storage_schemas.configs import PipelineConfig  # noqa: E402
from storage_schemas.manifest import FrameRange  # noqa: E402

# Progress callbacks of the process that started the flow (the CLI's printer); tasks running in
# other processes (Dask, workers) report through Prefect artifacts instead.
PROGRESS_LISTENERS: list[stages.Progress] = []
# Tag of the tasks that run the 2D model: a Prefect tag concurrency limit on it (created by
# `harvest serve`) keeps parallel sessions from all loading the network at once.
MODEL_TAG = "harvest-model"


def _report(stage: str, done: int, total: int) -> None:
    for listener in PROGRESS_LISTENERS:
        listener(stage, done, total)


def _report_within_chunk(stage: str, done: int, total: int) -> None:
    """Progress inside one task ("heatmaps frames 0-15", "limbs (refine 1)"); the flow itself
    reports chunk counts, which a task running a single chunk cannot know."""
    if " " in stage:
        _report(stage, done, total)


class HarvestRequest(BaseModel):
    """Everything a stage task needs to rebuild its context; small enough to pass by value."""

    session_path: str
    store_uri: str
    config: PipelineConfig
    frames: FrameRange | None = None
    round_index: int = 0
    stage_keys: dict[str, str]
    store_instance: str
    num_chunks: int
    sequential_heatmaps: bool = False
    model_timeout_s: float = 3600.0

    def context(self) -> stages.HarvestContext:
        session = load_session(self.session_path, self.frames)
        return stages.HarvestContext(session, self.store_uri, self.config, self.round_index, progress=_report_within_chunk,
                                     precomputed_keys=self.stage_keys)


def stage_cache_key(context: TaskRunContext, parameters: dict) -> str:
    """A stage chunk is the same work when its key (inputs' hash, config, code version) and the
    store copy it writes to are the same."""
    request: HarvestRequest = parameters["request"]
    stage, chunk = parameters["stage"], parameters.get("chunk")
    return f"harvest-{stage}-{request.stage_keys[stage]}-{request.store_instance}-{chunk}"


@task(name="plan", retries=2, retry_delay_seconds=[2, 10])
def plan_session(session_path: str, store_uri: str, config: PipelineConfig, frames: FrameRange | None,
                 round_index: int = 0) -> HarvestRequest:
    ctx = stages.HarvestContext(load_session(session_path, frames), store_uri, config, round_index)
    ctx.begin_all()
    return HarvestRequest(session_path=session_path, store_uri=store_uri, config=config, frames=frames,
                          round_index=round_index, stage_keys=ctx.keys, store_instance=ctx.group.attrs["instance"],
                          num_chunks=ctx.plan.num_chunks,
                          sequential_heatmaps=ctx.session.external_heatmaps is None)


@task(name="stage", task_run_name="{stage}-{chunk}", cache_key_fn=stage_cache_key, persist_result=True,
      retries=1, retry_delay_seconds=5)
def run_stage(stage: str, request: HarvestRequest, chunk: int | None = None) -> stages.StageResult:
    ctx = request.context()
    run = getattr(stages, f"{stage}_stage")
    return run(ctx, chunks=[chunk]) if chunk is not None else run(ctx)


def _outcome(state) -> stages.StageResult:
    """The task's StageResult; a Prefect cache hit computed nothing in this run."""
    result = state.result()
    if state.name == "Cached":
        result = result.model_copy(update={"chunks_computed": 0, "seconds": 0.0, "cached": True})
    return result


def merge_chunk_results(stage: str, results: list[stages.StageResult]) -> stages.StageResult:
    first = results[0]
    return stages.StageResult(stage=stage, uri=first.uri, key=first.key, chunks_total=first.chunks_total,
                              chunks_computed=sum(r.chunks_computed for r in results),
                              seconds=round(sum(r.seconds for r in results), 3),
                              cached=all(r.cached for r in results))


def _run_chunks(stage: str, request: HarvestRequest, progress: stages.Progress) -> stages.StageResult:
    chunks = list(range(request.num_chunks))
    results: list[stages.StageResult] = []
    if stage == "heatmaps" and request.sequential_heatmaps:
        # The tracker carries the subject from one chunk to the next, so video chunks run in order.
        model_task = run_stage.with_options(tags=[MODEL_TAG], timeout_seconds=request.model_timeout_s)
        for chunk in chunks:
            results.append(_outcome(model_task(stage, request, chunk, return_state=True)))
            progress(stage, len(results), len(chunks))
    else:
        for future in as_completed(run_stage.map(unmapped(stage), unmapped(request), chunks)):
            future.wait()
            results.append(_outcome(future.state))
            progress(stage, len(results), len(chunks))
    return merge_chunk_results(stage, results)


@flow(name="harvest-session", log_prints=True)
def harvest_session(session_path: str, store_uri: str, config: PipelineConfig | None = None,
                    frames: FrameRange | None = None, round_index: int = 0,
                    report: bool = True) -> list[stages.StageResult]:
    """Harvest one session into the store: every stage, then the report and dashboard artifacts."""
    config = config or PipelineConfig()
    session_id = load_session(session_path, frames).session_id
    artifact = RunProgress.create(session_id, round_index)

    def progress(stage: str, done: int, total: int) -> None:
        artifact(stage, done, total)
        _report(stage, done, total)

    results: list[stages.StageResult] = []
    with SessionLock(store_uri, session_id):
        request = plan_session(session_path, store_uri, config, frames, round_index)
        for stage in stages.STAGES:
            if stage in stages.CHUNKED_STAGES:
                results.append(_run_chunks(stage, request, progress))
            else:
                results.append(_outcome(run_stage(stage, request, return_state=True)))
                progress(stage, 1, 1)
    if report:
        report_task(session_path, store_uri, results, frames, round_index)
    artifact.finish(f"{session_id}: {sum(r.chunks_computed for r in results)} chunks computed")
    return results

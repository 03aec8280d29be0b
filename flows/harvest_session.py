"""The harvest flow: wiring only. A planning task validates the session and records every stage's
key in the store; each stage then runs as Prefect tasks (one per frame chunk for the chunked
stages) that call the stage functions of harvest_tasks.stages and return small StageResults,
never arrays. The flow body itself reads and writes nothing in the store."""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from pathlib import Path
from uuid import UUID

from prefect import flow, get_run_logger, task, unmapped
from prefect.cache_policies import INPUTS, TASK_SOURCE
from prefect.context import FlowRunContext
from prefect.futures import as_completed
from prefect.runtime import flow_run
from pydantic import BaseModel

from flows.artifacts import RunProgress, report_task
from flows.failures import quiet_user_errors, retry_transient
from flows.prefect_api import configured_api_url, tie_temporary_servers_to_this_process
from flows.progress import report as report_progress
from flows.progress import report_within_chunk
from flows.runners import tasks_at_once
from harvest_tasks import stages
from harvest_tasks.chunk_plan import ChunkPlan
from harvest_tasks.session.loading import Session, SessionError, infer_manifest, load_session
from harvest_tasks.store.lock import SessionLock
from harvest_tasks.threads import threads_for_tasks
from storage_schemas.configs import PipelineConfig
from storage_schemas.manifest import FrameRange

# Tag of the tasks that run the 2D model: a Prefect tag concurrency limit on it (created by
# `harvest serve`) keeps parallel sessions from all loading the network at once.
MODEL_TAG = "harvest-model"

if configured_api_url() is None:  # Prefect will start a temporary server: it must not outlive us
    tie_temporary_servers_to_this_process()
quiet_user_errors()


class StageCall(BaseModel):
    """What one stage task computes, all of it: its Prefect cache key is the hash of these
    fields (and of the task's source), so no part of the identity can be left out of the key.
    `key` covers the inputs' content, the config sections the stage reads, the frames and the
    code version; `store_instance` which copy of the store it writes to; `round_index` and
    `chunk` where in it."""

    stage: str
    key: str
    store_instance: str
    round_index: int
    chunk: int | None = None  # None: the whole stage in one task
    frames: tuple[int, int]  # first and last session frame it covers

    def label(self) -> str:
        return f"{self.stage} frames {self.frames[0]}-{self.frames[1]}"


class HarvestRequest(BaseModel):
    """How a task process rebuilds the round's context; small enough to pass by value. What a
    stage's outputs depend on is in its key, so the request itself is not part of a cache key."""

    session_path: str
    store_uri: str
    config: PipelineConfig
    frames: FrameRange | None = None
    round_index: int = 0
    stage_keys: dict[str, str]
    store_instance: str
    frame_start: int
    frame_stop: int
    num_chunks: int
    sequential_evidence: bool = False
    sequential_ps: bool = False
    parallel_tasks: int | None = None  # the flow's thread pool size; None: tasks run in other processes
    model_timeout_s: float = 3600.0  # per chunk of frames
    progress_artifact: UUID | None = None  # the run's progress artifact, for tasks that run a whole stage

    def context(self, whole_stage: bool = False) -> stages.HarvestContext:
        """The round's context in a task; one that runs a whole chunked stage reports its chunks
        itself (to the run's printer and its progress artifact), as the flow does for chunk tasks."""
        session = request_session(self)
        progress = report_within_chunk
        if whole_stage:
            artifact = RunProgress(self.progress_artifact, "")

            def progress(stage: str, done: int, total: int) -> None:
                report_progress(stage, done, total)
                if " " not in stage:
                    artifact(stage, done, total)

        return stages.HarvestContext(session, self.store_uri, self.config, self.round_index,
                                     progress=progress, precomputed_keys=self.stage_keys)

    def call(self, stage: str, chunk: int | None = None) -> StageCall:
        frames = range(self.frame_start, self.frame_stop) if chunk is None else ChunkPlan(
            self.frame_start, self.frame_stop, self.config.chunk_frames).session_frames(chunk)
        return StageCall(stage=stage, key=self.stage_keys[stage], store_instance=self.store_instance,
                         round_index=self.round_index, chunk=chunk, frames=(frames.start, frames.stop - 1))

    def whole_stage(self, stage: str) -> bool:
        """Whether the chunked `stage` runs as one task that goes through its chunks in order:
        video heatmaps, whose decoder, model and tracker then go on from one chunk to the next in
        one pipeline (a task per chunk restarted them, and the model waited for every chunk's first
        frames to decode), and PS in this process, which then reads each next chunk's inputs while
        it solves the current one (a task per chunk read its own first, with the workers idle)."""
        return (stage == "evidence" and self.sequential_evidence) or (stage == "ps" and self.sequential_ps)

    def tasks_at_once(self, stage: str) -> int:
        """Tasks of `stage` running at the same time in one process."""
        if self.parallel_tasks is None or stage not in stages.CHUNKED_STAGES:
            return 1
        if self.whole_stage(stage):
            return 1
        return max(1, min(self.parallel_tasks, self.num_chunks))


# The sessions this process's tasks have loaded, the latest last. A task per chunk that loaded its
# session afresh parsed every frame's keypoint JSON of the session again, so a keypoint session's
# evidence and ps stages cost its frames times its chunks (docs/measurements.md, Cost as a session
# grows). A few are kept: a long-lived process (`harvest serve`, a Dask worker) harvests many.
_LOADED_SESSIONS: OrderedDict[tuple, Session] = OrderedDict()
_LOADED_SESSIONS_KEPT = 2
_LOADED_SESSIONS_LOCK = threading.Lock()


def _loaded_session_key(session_path: str, frames: FrameRange | None, evidence_key: str) -> tuple:
    # The evidence key hashes the session's manifest (its frames included) and the content of every
    # input file, so a session whose files changed since it was loaded is a new key.
    return session_path, None if frames is None else (frames.start, frames.stop), evidence_key


def remember_session(key: tuple, session: Session) -> None:
    with _LOADED_SESSIONS_LOCK:
        _LOADED_SESSIONS[key] = session
        _LOADED_SESSIONS.move_to_end(key)
        while len(_LOADED_SESSIONS) > _LOADED_SESSIONS_KEPT:
            _LOADED_SESSIONS.popitem(last=False)


def request_session(request: HarvestRequest) -> Session:
    """The request's session, loaded once per process: the plan task's load is reused by the tasks
    that run beside it, and a task in another process loads it once for every task after it."""
    key = _loaded_session_key(request.session_path, request.frames, request.stage_keys["evidence"])
    with _LOADED_SESSIONS_LOCK:  # held while loading: a task beside it waits for this load, not its own
        session = _LOADED_SESSIONS.get(key)
        if session is None:
            session = load_session(request.session_path, request.frames)
    remember_session(key, session)
    return session


def session_id_of(session_path: str) -> str:
    """The session's id from its session.toml or its folder name (no calibration or video read)."""
    return infer_manifest(Path(session_path)).session_id


def run_name_of(session_path: str) -> str:
    """The session's id for a run's name; its folder name where session.toml does not parse
    (naming must not fail the run: the flow reports the error itself)."""
    try:
        return session_id_of(session_path)
    except SessionError:
        return Path(session_path).name


def _flow_run_name() -> str:
    parameters = flow_run.parameters
    return f"{run_name_of(parameters['session_path'])} round {parameters.get('round_index', 0)}"


def _stage_run_name(parameters: dict) -> str:
    return parameters["call"].label()


@task(name="plan", task_run_name="plan round {round_index}", retries=2, retry_delay_seconds=[2, 10],
      retry_condition_fn=retry_transient)
def plan_session(session_path: str, store_uri: str, config: PipelineConfig, frames: FrameRange | None,
                 round_index: int = 0, parallel_tasks: int | None = None) -> HarvestRequest:
    ctx = stages.HarvestContext(load_session(session_path, frames), store_uri, config, round_index)
    ctx.begin_all()
    remember_session(_loaded_session_key(session_path, frames, ctx.keys["evidence"]), ctx.session)
    return HarvestRequest(session_path=session_path, store_uri=store_uri, config=config, frames=frames,
                          round_index=round_index, stage_keys=ctx.keys, store_instance=ctx.group.attrs["instance"],
                          frame_start=ctx.plan.start, frame_stop=ctx.plan.stop, num_chunks=ctx.plan.num_chunks,
                          sequential_evidence=ctx.evidence.runs_model(ctx.session),
                          # PS in this process is one task over the process's cores, through worker
                          # processes (harvest_tasks/solve_pool.py): chunk tasks side by side at one
                          # thread each were held back by the GIL. Dask maps its chunks.
                          sequential_ps=parallel_tasks is not None, parallel_tasks=parallel_tasks)


# The task's whole identity is its `call`; the request only says how to rebuild the context.
STAGE_CACHE_POLICY = INPUTS - "request" + TASK_SOURCE


@task(name="stage", task_run_name=_stage_run_name, cache_policy=STAGE_CACHE_POLICY, persist_result=True,
      retries=1, retry_delay_seconds=5, retry_condition_fn=retry_transient)
def run_stage(call: StageCall, request: HarvestRequest) -> stages.StageResult:
    threads_for_tasks(request.tasks_at_once(call.stage))
    run = stages.STAGE_FUNCTIONS[call.stage]
    ctx = request.context(whole_stage=request.whole_stage(call.stage))
    return run(ctx, chunks=[call.chunk]) if call.chunk is not None else run(ctx)


def _outcome(state) -> stages.StageResult:
    """The task's StageResult; a Prefect cache hit computed nothing in this run."""
    result = state.result()
    if state.name == "Cached":
        result = result.model_copy(update={"chunks_computed": 0, "seconds": 0.0, "cached": True})
    return result


def merge_chunk_results(stage: str, results: list[stages.StageResult], seconds: float) -> stages.StageResult:
    """One StageResult of a stage's chunk tasks. `seconds` is the stage's wall time: tasks that
    ran side by side would count their common seconds twice in a sum."""
    first = results[0]
    cached = all(r.cached for r in results)
    return stages.StageResult(stage=stage, uri=first.uri, key=first.key, chunks_total=first.chunks_total,
                              chunks_computed=sum(r.chunks_computed for r in results),
                              seconds=0.0 if cached else round(seconds, 3), cached=cached)


def _run_chunks(stage: str, request: HarvestRequest, progress: stages.Progress) -> stages.StageResult:
    if request.whole_stage(stage):
        # One task through the pending chunks in order (HarvestRequest.whole_stage), marking each
        # done as it goes and reporting them itself.
        task = run_stage
        if stage == "evidence":  # it runs the 2D model
            task = run_stage.with_options(tags=[MODEL_TAG],
                                          timeout_seconds=request.model_timeout_s * request.num_chunks)
        return _outcome(task(request.call(stage), request, return_state=True))
    started = time.perf_counter()
    calls = [request.call(stage, chunk) for chunk in range(request.num_chunks)]
    report_progress(stage, 0, len(calls))  # the terminal's bar starts with the stage, not at its first chunk
    results: list[stages.StageResult] = []
    for future in as_completed(run_stage.map(calls, unmapped(request))):
        future.wait()
        results.append(_outcome(future.state))
        progress(stage, len(results), len(calls))
    return merge_chunk_results(stage, results, time.perf_counter() - started)


def stage_summary(result: stages.StageResult) -> str:
    """One line of a stage's figures for the run log."""
    figures = "".join(f", {k}={v:.4g}" for k, v in result.figures.items())
    if result.cached:
        return f"{result.stage}: cached{figures}"
    return f"{result.stage}: {result.chunks_computed}/{result.chunks_total} chunks computed in {result.seconds:.2f} s{figures}"


@flow(name="harvest-session", flow_run_name=_flow_run_name, log_prints=True)
def harvest_session(session_path: str, store_uri: str, config: PipelineConfig | None = None,
                    frames: FrameRange | None = None, round_index: int = 0,
                    report: bool = True) -> list[stages.StageResult]:
    """Harvest one session into the store: every stage, then the report and dashboard artifacts."""
    config = config or PipelineConfig()
    logger = get_run_logger()
    session_id = session_id_of(session_path)
    artifact = RunProgress.create(session_id, round_index)

    def progress(stage: str, done: int, total: int) -> None:
        artifact(stage, done, total)
        report_progress(stage, done, total)

    results: list[stages.StageResult] = []
    with SessionLock(store_uri, session_id):
        request = plan_session(session_path, store_uri, config, frames, round_index,
                               tasks_at_once(FlowRunContext.get().task_runner))
        request = request.model_copy(update={"progress_artifact": artifact.artifact_id})
        logger.info("%s round %d: frames %d-%d in %d chunks of %d, store %s", session_id, round_index,
                    request.frame_start, request.frame_stop - 1, request.num_chunks, config.chunk_frames, store_uri)
        for stage in stages.STAGES:
            if stage in stages.CHUNKED_STAGES:
                result = _run_chunks(stage, request, progress)
            else:
                report_progress(stage, 0, 1)  # the terminal's bar runs while the stage does
                result = _outcome(run_stage(request.call(stage), request, return_state=True))
                progress(stage, 1, 1)
            results.append(result)
            logger.info(stage_summary(result))
    if report:
        report_task(session_path, store_uri, results, frames, round_index)
    done = f"{session_id}: {sum(r.chunks_computed for r in results)} chunks computed"
    artifact.finish(done)
    logger.info(done)
    return results


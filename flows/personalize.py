"""The personalisation flow (docs/method.md, Personalisation): wiring only. For each session:
harvest round 0, then `rounds` times fine-tune the 2D model on round k's annotations (fine-tune
frames only, their selection ranked over them alone) and harvest round k+1 with it; every round is
evaluated on the held-out frames (LOCO, reprojection, camera agreement, limb-length stability)."""

from __future__ import annotations

import numpy as np
from prefect import flow, task
from prefect.runtime import flow_run
from pydantic import ValidationError

from flows.harvest_session import harvest_session, run_name_of
from flows.progress import report
from storage_schemas.errors import HarvestError
from harvest_tasks.products.personalize import (
    ARMS,
    PersonalizeConfig,
    PersonalizeResult,
    check_personalizable,
    heldout_figures,
    next_round_config,
    personalize_round,
    split_frames,
)
from harvest_tasks.session.loading import load_session
from harvest_tasks.threads import threads_for_tasks
from storage_schemas.configs import PipelineConfig
from storage_schemas.manifest import FrameRange


@task(name="fine-tune", task_run_name="fine-tune round {round_index}")
def fine_tune_task(session_path: str, store_uri: str, config: PipelineConfig, round_index: int,
                   pconfig: PersonalizeConfig, frames: FrameRange | None = None) -> PersonalizeResult:
    threads_for_tasks(1)
    session = load_session(session_path, frames)
    return personalize_round(session, store_uri, config, round_index, pconfig, progress=report)


@task(name="evaluate-heldout", task_run_name="evaluate round {round_index}")
def evaluate_task(session_path: str, store_uri: str, round_index: int, heldout: list[int], config: PipelineConfig,
                  frames: FrameRange | None = None, loco: bool = True) -> dict:
    threads_for_tasks(1)
    session = load_session(session_path, frames)
    return heldout_figures(session, store_uri, round_index, np.asarray(heldout), config, loco=loco, progress=report)


def _flow_run_name() -> str:
    parameters = flow_run.parameters
    sessions = ", ".join(run_name_of(p) for p in parameters["session_paths"])
    return f"personalize {sessions} ({parameters.get('rounds', 1)} rounds, {parameters.get('arm', 'ps-sel')})"


@flow(name="personalize", flow_run_name=_flow_run_name, log_prints=True)
def personalize(session_paths: list[str], store_uri: str, rounds: int = 1, arm: str = "ps-sel",
                config: PipelineConfig | None = None, pconfig: PersonalizeConfig | None = None,
                frames: FrameRange | None = None, evaluate: bool = True, loco: bool = True) -> list[dict]:
    """Personalise each session independently (one model per subject/session). Returns per session
    {"session_id", "models": [PersonalizeResult...], "evaluation": [held-out figures of round 0..rounds]}."""
    config = config or PipelineConfig()
    try:  # the arm is checked here, before any work
        pconfig = PersonalizeConfig.model_validate({**(pconfig or PersonalizeConfig()).model_dump(), "arm": arm})
    except ValidationError:
        raise HarvestError(f"unknown personalisation arm {arm!r}; choose from {', '.join(ARMS)}") from None
    sessions = [load_session(p, frames) for p in session_paths]
    for session in sessions:  # every session is checked before any is harvested
        check_personalizable(session)
    summaries = []
    for path, session in zip(session_paths, sessions):
        round_config = config
        harvest_session(str(path), store_uri, round_config, frames, 0, report=False)
        _, heldout = split_frames(session.frames.stop - session.frames.start, pconfig)
        heldout = [int(f) for f in heldout]
        evaluation = [evaluate_task(str(path), store_uri, 0, heldout, round_config, frames, loco)] if evaluate else []
        models = []
        for k in range(rounds):
            result = fine_tune_task(str(path), store_uri, round_config, k, pconfig, frames)
            models.append(result)
            round_config = next_round_config(round_config, result.model_spec)
            harvest_session(str(path), store_uri, round_config, frames, k + 1, report=False)
            if evaluate:
                evaluation.append(evaluate_task(str(path), store_uri, k + 1, heldout, round_config, frames, loco))
        summaries.append({"session_id": session.session_id, "arm": pconfig.arm,
                          "models": [m.model_dump(mode="json") for m in models], "evaluation": evaluation})
    return summaries

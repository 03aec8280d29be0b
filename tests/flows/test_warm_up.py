"""The warm-up of `harvest run`: while the command waits for its Prefect server it loads the
session's 2D model and detector into the process-wide caches the evidence stage uses, and it never
fails a run (a model that cannot load is left for the stage to report)."""

from __future__ import annotations

import pytest
import subprocess
import sys
import threading
from pathlib import Path
from types import SimpleNamespace

from flows.warm_up import warm_up
from harvest_tasks.heatmaps import shared_models
from storage_schemas.configs import HeatmapConfig, PipelineConfig
from tests.conftest import REPO_ROOT


@pytest.mark.slow
def test_warm_up_loads_the_model_the_stage_will_ask_for(monkeypatch):
    loaded = []
    real = shared_models.load_heatmap_model

    def counting(model_id, device=None):
        loaded.append(model_id)
        return real(model_id, device)

    monkeypatch.setattr(shared_models, "load_heatmap_model", counting)
    monkeypatch.setattr(shared_models, "_INFERENCE_MODELS", {})
    monkeypatch.setattr("harvest_tasks.heatmaps.shared_models.load_detector",
                        lambda device: SimpleNamespace(detect=lambda image: []))
    config = PipelineConfig(heatmaps=HeatmapConfig(model="hourglass"))
    warm_up(SimpleNamespace(inputs="video"), config).join(timeout=120)
    assert loaded == ["hourglass"]
    model = shared_models.inference_model("hourglass", "cpu")  # what the stage asks for: no second load
    assert loaded == ["hourglass"] and model.model_id == "hourglass"


@pytest.mark.slow
def test_warm_up_never_raises(monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("no such checkpoint")

    escaped = []
    monkeypatch.setattr(shared_models, "inference_model", broken)
    monkeypatch.setattr(threading, "excepthook", escaped.append)
    thread = warm_up(SimpleNamespace(inputs="video"), PipelineConfig())
    thread.join(timeout=120)
    assert not thread.is_alive() and escaped == []
    # sessions without video load no model
    warm_up(SimpleNamespace(inputs="heatmaps"), PipelineConfig()).join(timeout=120)


@pytest.mark.slow
def test_warm_up_imports_the_stages_for_every_kind_of_session():
    # In a fresh process: this one has long imported them.
    code = ("import sys; from types import SimpleNamespace; from flows.warm_up import warm_up; "
            "from storage_schemas.configs import PipelineConfig; "
            "assert 'harvest_tasks.stages.ps' not in sys.modules and 'torch' not in sys.modules; "
            "warm_up(SimpleNamespace(inputs='heatmaps'), PipelineConfig()).join(timeout=120); "
            "print(all(m in sys.modules for m in ('torch', 'harvest_tasks.stages.ps', 'harvest_tasks.stages.cubes')))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                          cwd=REPO_ROOT)
    assert done.stdout.strip() == "True"


def test_warm_up_starts_the_workers_the_ps_stage_will_use(monkeypatch):
    from harvest_tasks import solve_pool, threads

    started = []
    monkeypatch.setattr(solve_pool.POOL, "start", started.append)
    monkeypatch.setattr(threads, "available_cores", lambda: 4)
    monkeypatch.setattr(threads, "harvests_running", lambda: 1)
    warm_up(SimpleNamespace(inputs="heatmaps"), PipelineConfig()).join(timeout=120)
    assert started == [solve_pool.workers_for("cpu", 4)] == [3]


@pytest.fixture
def warm_up_steps(monkeypatch) -> list[str]:
    """The warm-up's steps as it takes them: "workers" (the solve pool started), "stages" (their
    modules imported), "model" (the 2D model asked for, which then fails: the rest is the stage's)."""
    from harvest_tasks import solve_pool, stages

    steps = []
    monkeypatch.setattr(solve_pool.POOL, "start", lambda workers: steps.append("workers"))
    monkeypatch.setattr(stages, "stage_functions", lambda: steps.append("stages"))

    def model(model_id, device):
        steps.append("model")
        raise RuntimeError("stop here: the rest is the stage's")

    monkeypatch.setattr(shared_models, "inference_model", model)
    return steps


def test_the_workers_start_before_the_stages_and_models_load(warm_up_steps):
    """The workers import torch in their own processes, on the core this process's start-up leaves
    idle, so they are started before this process's own imports and model loads (started after,
    they took that core from the evidence stage)."""
    warm_up(SimpleNamespace(inputs="video"), PipelineConfig()).join(timeout=120)
    assert warm_up_steps == ["workers", "stages", "model"]


def test_under_dask_the_warm_up_starts_no_ps_workers(warm_up_steps):
    """With Dask the PS runs in the Dask workers: workers of this process's solve pool would only
    take a core and memory from theirs as they start (and, started first, the forkserver the Dask
    workers fork from would come up without their preloaded modules)."""
    warm_up(SimpleNamespace(inputs="video"), PipelineConfig(), ps_here=False).join(timeout=120)
    assert warm_up_steps == ["stages", "model"]

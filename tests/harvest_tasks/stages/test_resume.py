"""A harvest killed with SIGKILL and started again ends identical to an uninterrupted one, and
does not redo the chunks that were finished."""

import subprocess
import sys
import time

import numpy as np
import pytest
import torch
import zarr

from harvest_tasks import stages
from harvest_tasks.session.loading import load_session
from harvest_tasks.synthetic.scenes import make_synthetic_session
from storage_schemas.configs import PipelineConfig

CONFIG = PipelineConfig(chunk_frames=2)
RUNNER = """
import sys, torch
torch.set_num_threads(1)
from harvest_tasks import stages
from harvest_tasks.session.loading import load_session
from storage_schemas.configs import PipelineConfig
ctx = stages.HarvestContext(load_session(sys.argv[1]), sys.argv[2], PipelineConfig(chunk_frames=2))
for name in stages.STAGES:
    getattr(stages, f"{name}_stage")(ctx)
"""


def run_all(session_path, store):
    ctx = stages.HarvestContext(load_session(session_path), str(store), CONFIG)
    return ctx, {name: getattr(stages, f"{name}_stage")(ctx) for name in stages.STAGES}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("resume")
    synthetic = make_synthetic_session(root / "walk", num_frames=10, seed=11)
    ctx, _ = run_all(synthetic.path, root / "reference")
    return synthetic.path, ctx.round


def done_chunks(store, stage):
    try:
        return int(np.asarray(zarr.open_group(str(store / "walk.zarr" / "round-0"), mode="r")[f"done/{stage}"][:]).sum())
    except (FileNotFoundError, KeyError):
        return 0


@pytest.mark.slow
@pytest.mark.parametrize("stage, kill_after", [("evidence", 2), ("ps", 2)])
def test_sigkill_then_resume(reference, tmp_path, stage, kill_after):
    session_path, expected = reference
    store = tmp_path / "store"
    process = subprocess.Popen([sys.executable, "-c", RUNNER, str(session_path), str(store)])
    try:
        deadline = time.monotonic() + 240
        while done_chunks(store, stage) < kill_after:
            assert process.poll() is None, "the run finished before it could be killed"
            assert time.monotonic() < deadline
            time.sleep(0.05)
        process.kill()
        process.wait()
    finally:
        process.kill()
    finished = done_chunks(store, stage)
    assert finished >= kill_after
    ctx, results = run_all(session_path, store)
    assert results[stage].chunks_computed == 5 - finished  # finished chunks are not redone
    for name in ("heatmaps", "rois", "cubes", "limb_lengths", "mean", "cov", "marginals", "selected"):
        assert np.array_equal(ctx.round[name][:], expected[name][:], equal_nan=True), name

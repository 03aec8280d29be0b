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
from storage_schemas.configs import FusionConfig, PipelineConfig, PSConfig

CONFIG = PipelineConfig(chunk_frames=2)
# Every stage of a session into a store, under a config given as JSON: the run that is killed.
RUNNER = """
import sys, torch
torch.set_num_threads(1)
from harvest_tasks import stages
from harvest_tasks.session.loading import load_session
from storage_schemas.configs import PipelineConfig
ctx = stages.HarvestContext(load_session(sys.argv[1]), sys.argv[2], PipelineConfig.model_validate_json(sys.argv[3]))
for name in stages.STAGES:
    getattr(stages, f"{name}_stage")(ctx)
"""


def run_all(session_path, store, config=CONFIG):
    ctx = stages.HarvestContext(load_session(session_path), str(store), config)
    return ctx, {name: getattr(stages, f"{name}_stage")(ctx) for name in stages.STAGES}


def kill_after_chunks(session_path, store, config, session_id, stage, chunks):
    """Run every stage in a child process and SIGKILL it once `chunks` chunks of `stage` are
    done; -> the chunks of `stage` done then."""
    process = subprocess.Popen([sys.executable, "-c", RUNNER, str(session_path), str(store),
                                config.model_dump_json()])
    try:
        deadline = time.monotonic() + 240
        while done_chunks_of(store, session_id, stage) < chunks:
            assert process.poll() is None, "the run finished before it could be killed"
            assert time.monotonic() < deadline
            time.sleep(0.05)
        process.kill()
        process.wait()
    finally:
        process.kill()
    return done_chunks_of(store, session_id, stage)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("resume")
    synthetic = make_synthetic_session(root / "walk", num_frames=10, seed=11)
    ctx, _ = run_all(synthetic.path, root / "reference")
    return synthetic.path, ctx.round


def done_chunks_of(store, session_id, stage):
    try:
        group = zarr.open_group(str(store / f"{session_id}.zarr" / "round-0"), mode="r")
        return int(np.asarray(group[f"done/{stage}"][:]).sum())
    except (FileNotFoundError, KeyError):
        return 0


@pytest.mark.slow
@pytest.mark.parametrize("stage, kill_after", [("evidence", 2), ("ps", 2)])
def test_sigkill_then_resume(reference, tmp_path, stage, kill_after):
    session_path, expected = reference
    store = tmp_path / "store"
    finished = kill_after_chunks(session_path, store, CONFIG, "walk", stage, kill_after)
    assert finished >= kill_after
    ctx, results = run_all(session_path, store)
    assert results[stage].chunks_computed == 5 - finished  # finished chunks are not redone
    for name in ("heatmaps", "rois", "cubes", "limb_lengths", "mean", "cov", "marginals", "selected"):
        assert np.array_equal(ctx.round[name][:], expected[name][:], equal_nan=True), name


@pytest.mark.slow
def test_identities_and_the_temporal_prior_survive_a_sigkill(tmp_path):
    """Three people, one entering late and leaving early, killed in the middle of the PS and
    resumed: the same identities (table, presence, members, lineage) and the same PS means, the
    temporal prior reading frames of chunks solved before the kill, as an uninterrupted run."""
    from harvest_tasks.store.lineage import LINEAGE_ATTRIBUTE
    from harvest_tasks.synthetic.multiperson import make_multiperson_session

    torch.set_num_threads(1)
    config = PipelineConfig(chunk_frames=4, fusion=FusionConfig(grid_size=16), ps=PSConfig(temporal_epsilon=0.2))
    session_path = make_multiperson_session(tmp_path / "three", num_frames=24, num_people=3).path
    whole, _ = run_all(session_path, tmp_path / "whole", config)
    store = tmp_path / "store"
    assert kill_after_chunks(session_path, store, config, "three", "ps", 2) < 6
    resumed, _ = run_all(session_path, store, config)
    assert len(whole.round["persons"][:]) == 3
    for name in ("persons", "present", "members", "person_joints", "cubes", "mean", "cov", "selected"):
        assert np.array_equal(resumed.round[name][:], whole.round[name][:], equal_nan=True), name
    assert resumed.round["persons"].attrs[LINEAGE_ATTRIBUTE] == whole.round["persons"].attrs[LINEAGE_ATTRIBUTE]

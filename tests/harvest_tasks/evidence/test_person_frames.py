"""The PS of person-frames with the temporal prior: each frame's prediction reads the frames
around it, beyond its chunk, so any chunking (and so a resumed run) solves the same frames."""

import numpy as np
import pytest
import torch

from harvest_tasks import stages
from harvest_tasks.session.loading import load_session
from harvest_tasks.store.reads import read_array
from harvest_tasks.synthetic.scenes import make_synthetic_session
from storage_schemas.configs import PipelineConfig, PSConfig

PRIOR = PSConfig(temporal_epsilon=0.2, temporal_sigma=0.05, temporal_frames=2)


def harvest_means(session_path, store, config):
    ctx = stages.HarvestContext(load_session(session_path), str(store), config)
    stages.run_all_stages(ctx)
    return read_array(ctx.round["mean"]).astype(np.float64)


@pytest.mark.slow
def test_prior_gives_the_same_frames_whatever_the_chunks(tmp_path):
    torch.set_num_threads(1)
    session = make_synthetic_session(tmp_path / "walk", num_frames=10, seed=5).path
    whole = harvest_means(session, tmp_path / "whole", PipelineConfig(chunk_frames=10, ps=PRIOR))
    chunked = harvest_means(session, tmp_path / "chunked", PipelineConfig(chunk_frames=3, ps=PRIOR))
    np.testing.assert_array_equal(chunked, whole)
    without = harvest_means(session, tmp_path / "without", PipelineConfig(chunk_frames=10))
    shift = np.linalg.norm(whole - without, axis=-1)
    assert np.nanmax(shift) > 1e-3  # the prior reached the stored means

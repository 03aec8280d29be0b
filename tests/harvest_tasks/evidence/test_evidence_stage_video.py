"""The heatmaps stage on real video (Pose2Sim's Demo_SinglePerson, frames 0-11): run over all its
chunks in one call, with one decoder thread through them, it stores exactly what one call per
chunk stores (each chunk's tracker starts from the previous chunk's stored last frame either way),
so a run, a resumed run and the flow's one task give the same heatmaps. Skips when the demo or the
model cannot be fetched. ~30 s."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import skip_or_fail
from harvest_tasks.heatmaps.models.cache import FetchError

FRAMES = 12


@pytest.fixture(scope="module")
def demo_root(tmp_path_factory):
    from harvest_tasks.session.demo import build_demo_session

    try:
        return build_demo_session(tmp_path_factory.mktemp("sessions"), "Demo_SinglePerson")
    except FetchError as exc:
        skip_or_fail(f"cannot download the demo or the model: {exc}")


def _stage_outputs(root, store, chunks_per_call):
    from harvest_tasks.session.loading import load_session
    from harvest_tasks.stages import HarvestContext, evidence_stage
    from storage_schemas.configs import PipelineConfig
    from storage_schemas.manifest import FrameRange

    def context():
        return HarvestContext(load_session(root, frames=FrameRange(start=0, stop=FRAMES)), str(store),
                              PipelineConfig(chunk_frames=4))

    ctx = context()
    ctx.begin_all()
    chunks = list(range(ctx.plan.num_chunks))
    results = [evidence_stage(context(), chunks=chunks[i:i + chunks_per_call])
               for i in range(0, len(chunks), chunks_per_call)]
    assert sum(r.chunks_computed for r in results) == len(chunks)
    group = context().round
    return np.asarray(group["heatmaps"][:]), np.asarray(group["rois"][:])


@pytest.mark.slow
@pytest.mark.model
def test_one_call_over_every_chunk_stores_what_a_call_per_chunk_stores(demo_root, tmp_path):
    try:
        whole = _stage_outputs(demo_root, tmp_path / "whole", chunks_per_call=3)
    except FetchError as exc:
        skip_or_fail(f"cannot download the model: {exc}")
    per_chunk = _stage_outputs(demo_root, tmp_path / "per-chunk", chunks_per_call=1)
    assert whole[0].shape == (FRAMES, 4, 17, 64, 64)
    assert (whole[0].max(axis=(-1, -2)) > 0.5).mean() > 0.8  # the subject, not empty maps
    np.testing.assert_array_equal(whole[0], per_chunk[0])
    np.testing.assert_array_equal(whole[1], per_chunk[1])

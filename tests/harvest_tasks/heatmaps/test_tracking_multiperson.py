"""Tracking on Pose2Sim's Demo_MultiPerson: two people close together; the subject must not jump
to the other one (every 4th frame of the 100, 4 views; ~10-25 s on 2 cores)."""

from __future__ import annotations

import numpy as np
import pytest
from tests.conftest import demo_inputs

from bench.triangulation_summary import triangulation_summary
from harvest_tasks.heatmaps.inference import infer_heatmaps
from harvest_tasks.heatmaps.shared_models import load_detector
from storage_schemas.configs import HeatmapConfig

FRAMES = range(0, 100, 4)


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    return demo_inputs(tmp_path_factory, "Demo_MultiPerson")


@pytest.mark.slow
@pytest.mark.model
def test_subject_does_not_jump_to_the_other_person(demo):
    session, sources, model = demo
    detector = load_detector("cpu")
    first = [s.read([0])[0] for s in sources]
    people = [len(detector.detect(image)) for image in first]
    assert sum(n >= 2 for n in people) >= 2  # the bystander is really there (the detector separates them in 2 views)

    stats = {}
    heatmaps, rois, state = infer_heatmaps(sources, session.rig, FRAMES, model, None, HeatmapConfig(), stats=stats)
    summary = triangulation_summary(session.rig, heatmaps, rois)
    print("Demo_MultiPerson tracking:", summary.figures(), {k: stats[k] for k in ("bootstraps", "redetections")})
    assert stats["bootstraps"] == 1
    assert stats["rejected_jumps"] == 0
    assert state.tracking
    assert summary.joints_per_frame.min() >= 12
    assert summary.centre_steps.max() < 0.3  # 4 frames apart; the two people stand ~1 m apart
    assert summary.in_crop.mean() > 0.95
    extent = np.nanmax(summary.points3d, axis=1) - np.nanmin(summary.points3d, axis=1)
    assert (extent[:, 2] > 0.9).all()
    assert (extent[:, 2] < 2.0).all()  # one body, not two mixed

"""3D-guided tracking on Pose2Sim's Demo_SinglePerson (real video, BlazePose; ~10-25 s on 2 cores).

Every 4th frame of the whole sequence (25 frames x 4 views), in two chunks: the second resumes
from the first's tracker state.
"""

from __future__ import annotations


import numpy as np
import pytest
from tests.conftest import demo_inputs

from bench.triangulation_summary import triangulation_summary
from harvest_tasks.heatmaps.inference import infer_heatmaps
from harvest_tasks.heatmaps.heatmap_triangulation import tracker_state_from_heatmaps
from storage_schemas.configs import HeatmapConfig

FRAMES = range(0, 100, 4)


@pytest.fixture(scope="module")
def tracked(tmp_path_factory):
    session, sources, model = demo_inputs(tmp_path_factory, "Demo_SinglePerson")
    first, second = FRAMES[:12], FRAMES[12:]
    stats1, stats2 = {}, {}
    hm1, rois1, state = infer_heatmaps(sources, session.rig, first, model, None, HeatmapConfig(), stats=stats1)
    hm2, rois2, final = infer_heatmaps(sources, session.rig, second, model, state, HeatmapConfig(), stats=stats2)
    return {
        "rig": session.rig, "heatmaps": np.concatenate([hm1, hm2]), "rois": np.concatenate([rois1, rois2]),
        "state": state, "final": final, "stats": (stats1, stats2),
    }


@pytest.mark.slow
@pytest.mark.model
def test_outputs_follow_the_convention(tracked):
    heatmaps, rois = tracked["heatmaps"], tracked["rois"]
    assert heatmaps.shape == (len(FRAMES), 4, 17, 64, 64)
    assert heatmaps.dtype == np.float16
    assert rois.shape == (len(FRAMES), 4, 2, 3)
    assert rois.dtype == np.float64
    assert np.isfinite(heatmaps).all()
    assert heatmaps.min() >= 0
    assert heatmaps.max() <= 1


@pytest.mark.model
def test_subject_stays_tracked_over_the_whole_sequence(tracked):
    stats1, stats2 = tracked["stats"]
    assert stats1["bootstraps"] == 1
    assert stats2["bootstraps"] == 0  # resumed, not re-detected
    assert stats1["rejected_jumps"] == stats2["rejected_jumps"] == 0
    assert tracked["final"].tracking
    assert tracked["final"].frame == FRAMES[-1]
    summary = triangulation_summary(tracked["rig"], tracked["heatmaps"], tracked["rois"])
    print("Demo_SinglePerson tracking:", summary.figures())
    assert summary.joints_per_frame.min() >= 14
    # every view's crop holds the subject: the projected 3D estimate lies inside the heatmap
    assert summary.in_crop.min() >= 0.85
    assert summary.in_crop.mean() > 0.98
    # a plausible body box that moves smoothly (world units: metres)
    extent = np.nanmax(summary.points3d, axis=1) - np.nanmin(summary.points3d, axis=1)
    assert (extent[:, 2] > 0.9).all()
    assert (extent[:, 2] < 2.0).all()
    assert (extent[:, :2] < 2.0).all()
    assert summary.centre_steps.max() < 0.5  # 4 frames apart at 60 fps
    assert summary.median_reprojection_px < 20


@pytest.mark.model
def test_state_rebuilt_from_stored_heatmaps(tracked):
    last = len(FRAMES[:12]) - 1
    rebuilt = tracker_state_from_heatmaps(tracked["rig"], tracked["heatmaps"][last].astype(np.float32),
                                          tracked["rois"][last], frame=FRAMES[last])
    assert rebuilt.tracking
    state = tracked["state"]
    found = np.isfinite(state.joints3d).all(-1) & np.isfinite(rebuilt.joints3d).all(-1)
    assert found.sum() >= 14
    assert np.median(np.linalg.norm(rebuilt.joints3d[found] - state.joints3d[found], axis=-1)) < 0.02

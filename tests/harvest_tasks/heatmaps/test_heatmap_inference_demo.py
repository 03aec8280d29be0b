"""Heatmap inference on Demo_SinglePerson: harvested peaks reproject consistently (~10-20 s on 2 cores).

The median reprojection error of the robustly triangulated peaks is printed (run with -s); on
frames 40..59 it is about 12 px in these 1080x1920 views (a heatmap cell is ~15 px there).
"""

from __future__ import annotations

import pytest
from tests.conftest import demo_inputs

from bench.triangulation_summary import triangulation_summary
from harvest_tasks.heatmaps.inference import infer_heatmaps
from harvest_tasks.heatmaps.video.frame_source import VideoError
from storage_schemas.configs import HeatmapConfig


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    return demo_inputs(tmp_path_factory, "Demo_SinglePerson")


@pytest.mark.slow
@pytest.mark.model
def test_harvested_peaks_reproject_consistently(demo):
    session, sources, model = demo
    calls, stats = [], {}
    frames = range(40, 60)
    heatmaps, rois, state = infer_heatmaps(sources, session.rig, frames, model, None, HeatmapConfig(batch_size=16),
                                           progress=lambda done, total: calls.append((done, total)), stats=stats)
    assert heatmaps.shape == (20, 4, 17, 64, 64)
    assert rois.shape == (20, 4, 2, 3)
    assert calls[-1] == (20, 20)
    assert all(t == 20 for _, t in calls)
    assert len(calls) <= 8  # 4 frames x 4 views per batch, a few batches cut short
    assert {"decode_s", "convert_s", "decode_wait_s", "detect_s", "crop_s", "model_s", "track_s", "bootstraps"} <= set(stats)
    assert state.tracking
    assert state.frame == 59

    summary = triangulation_summary(session.rig, heatmaps, rois)
    print(f"Demo_SinglePerson frames 40..59: median reprojection error {summary.median_reprojection_px:.1f} px,",
          summary.figures())
    assert summary.median_reprojection_px < 20
    assert summary.inliers.mean() > 0.8  # most peaks agree across views
    assert summary.joints_per_frame.min() >= 14


@pytest.mark.model
def test_frames_past_the_end_fail_before_any_work(demo):
    session, sources, model = demo
    with pytest.raises(VideoError, match=r"camera cam01: frames 98\.\.101 asked.*has 100 readable frames"):
        infer_heatmaps(sources, session.rig, range(98, 102), model, None, HeatmapConfig())
    with pytest.raises(ValueError, match="3 frame sources for 4 cameras"):
        infer_heatmaps(sources[:3], session.rig, range(0, 2), model, None, HeatmapConfig())

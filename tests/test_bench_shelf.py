"""`harvest bench shelf`'s session: the Shelf candidates as a keypoint session that Harvest reads,
harvested on a stretch of the test range and scored against the real ground truth."""

from __future__ import annotations

import numpy as np

from bench.bench_shelf import build_shelf_session, shelf_scores
from harvest_tasks.session.loading import load_session
from harvest_tasks.stages import HarvestContext, run_all_stages
from harvest_tasks.products.rounds import read_finished_persons
from storage_schemas.configs import FusionConfig, PipelineConfig
from storage_schemas.manifest import FrameRange


def test_shelf_keypoint_session_is_harvested_to_the_published_accuracy(shelf_dir, tmp_path):
    root, groundtruth = build_shelf_session(shelf_dir, tmp_path / "shelf")
    session = load_session(root, FrameRange(start=0, stop=30))
    assert session.evidence == "keypoints" and len(session.camera_names) == 5
    assert session.recorded_frames == len(groundtruth) == 301
    ctx = HarvestContext(session, str(tmp_path / "store"), PipelineConfig(fusion=FusionConfig(grid_size=32)))
    run_all_stages(ctx)
    poses = np.stack([person.mean for person in read_finished_persons(ctx.store_uri, "shelf")], axis=1)
    scores = shelf_scores(poses, groundtruth[:30])
    # Every actor found and each limb within half its length in nearly every frame (PCP, %).
    assert scores["one_to_one"]["average"] > 93.0
    assert scores["nearest"]["mpjpe_mm"] < 80.0

"""`harvest bench shelf`'s session: the Shelf candidates as a keypoint session that Harvest reads,
harvested on a stretch of the test range and scored against the real ground truth."""

from __future__ import annotations

import pytest
import numpy as np

from bench.bench_shelf import build_shelf_session, ps_at_grid, shelf_scores
from harvest_tasks.session.loading import load_session
from harvest_tasks.stages import HarvestContext, run_all_stages
from harvest_tasks.products.rounds import read_finished_persons
from storage_schemas.configs import FusionConfig, PipelineConfig
from storage_schemas.manifest import FrameRange


@pytest.mark.slow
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
    # The bench's second look at the round's PS, at another grid, against bench ps's frames.
    again = ps_at_grid(root, tmp_path / "store", 16, num_frames=2)
    assert again["person_frames"] == sum(int(person.present[:2].sum())
                                         for person in read_finished_persons(ctx.store_uri, "shelf"))
    assert again["ms_per_person_frame_median"] > 0 and again["bench_ps_ms_per_frame_median"] > 0


@pytest.mark.slow
def test_shelf_heatmaps_hold_every_candidate_as_a_peak(shelf_dir, tmp_path):
    """The rendered full-frame maps give back the candidates: each joint's peaks are the frame's
    candidates of it, within a fifth of a pixel, with their scores."""
    from bench.shelf_data import read_shelf
    from bench.shelf_heatmaps import SIGMA, write_shelf_heatmaps
    from harvest_tasks.multiperson.full_frame_peaks import joint_candidates
    from harvest_tasks.session.keypoints import KEYPOINT_LAYOUTS
    import zarr

    shelf = read_shelf(shelf_dir)
    group = zarr.open_group(str(write_shelf_heatmaps(shelf, tmp_path / "heatmaps.zarr", num_frames=2)), mode="r")
    assert group["heatmaps"].shape[:3] == (2, 5, 17) and group.attrs["camera_names"] == shelf.cameras.names
    body25 = list(KEYPOINT_LAYOUTS["body_25"])
    checked = 0
    for c, camera in enumerate(shelf.cameras.names):
        found = joint_candidates(group["heatmaps"][1, c].astype(np.float32), group["rois"][1, c], 0.05)
        for joint, name in enumerate(group.attrs["joint_names"]):
            truth = shelf.candidates[camera][1].joints[body25.index(name)]
            truth = truth[truth[:, 2] > 0.05]
            for x, y, score in truth:
                distance = np.linalg.norm(found[joint][:, :2] - [x, y], axis=-1)
                apart = np.linalg.norm(truth[:, :2] - [x, y], axis=-1)
                if (apart[apart > 0] < 16).any():
                    continue  # two candidates within four cells merge into one peak, as in a detector's maps
                assert distance.min() < 0.2
                # The map's maximum sits on a cell, up to half a cell diagonal from the candidate.
                lowest = score * np.exp(-0.5 / (2 * SIGMA**2)) - 2e-3  # float16
                assert lowest <= found[joint][distance.argmin(), 2] <= score + 2e-3
                checked += 1
    assert checked > 100


@pytest.mark.slow
def test_shelf_heatmap_session_is_harvested_through_the_full_frame_path(shelf_dir, tmp_path):
    root, groundtruth = build_shelf_session(shelf_dir, tmp_path / "shelf", "heatmaps", num_frames=30)
    session = load_session(root)
    assert session.evidence == "full-frame" and session.recorded_frames == len(groundtruth) == 30
    ctx = HarvestContext(session, str(tmp_path / "store"), PipelineConfig(fusion=FusionConfig(grid_size=32)))
    run_all_stages(ctx)
    poses = np.stack([person.mean for person in read_finished_persons(ctx.store_uri, "shelf")], axis=1)
    scores = shelf_scores(poses, groundtruth)
    # The two actors of these frames found and each limb within half its length in nearly every frame.
    assert scores["one_to_one"]["average"] > 93.0
    assert scores["nearest"]["mpjpe_mm"] < 80.0
    # The bench's second look at the round's PS, at another grid, against bench ps's frames.
    again = ps_at_grid(root, tmp_path / "store", 16, num_frames=2)
    assert again["person_frames"] == sum(int(person.present[:2].sum())
                                         for person in read_finished_persons(ctx.store_uri, "shelf"))
    assert again["ms_per_person_frame_median"] > 0 and again["bench_ps_ms_per_frame_median"] > 0

"""The harvest on synthetic sessions with known 3D ground truth and detector-like failures."""

import numpy as np
import pytest

from harvest_tasks import stages
from harvest_tasks.session.loading import load_session
from harvest_tasks.synthetic.scenes import make_synthetic_session
from storage_schemas.configs import PipelineConfig

CONFIG = PipelineConfig(chunk_frames=8)


def run_all(session_path, store, config=CONFIG, **kwargs):
    ctx = stages.HarvestContext(load_session(session_path), str(store), config, **kwargs)
    return ctx, [getattr(stages, f"{stage}_stage")(ctx) for stage in stages.STAGES]


@pytest.fixture(scope="module")
def harvested(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    synthetic = make_synthetic_session(root / "walk", num_frames=24, seed=3)
    ctx, results = run_all(synthetic.path, root / "store")
    return synthetic, ctx, results


@pytest.mark.slow
def test_ps_beats_ransac_triangulation_of_the_same_peaks(harvested):
    synthetic, ctx, _ = harvested
    truth = synthetic.joints3d
    ps_error = np.linalg.norm(ctx.round["mean"][:, 0] - truth, axis=-1)
    ransac = ctx.round["triangulated"][:, 0]
    ransac_error = np.linalg.norm(ransac - truth, axis=-1)
    # RANSAC leaves some joints untriangulated (NaN); count those as failures of 0.5 m.
    ransac_error = np.where(np.isfinite(ransac_error), ransac_error, 0.5)
    assert np.isfinite(ps_error).all()
    assert ps_error.mean() < 0.8 * ransac_error.mean()
    assert ps_error.mean() < 0.045  # about one voxel (2.1 m / 64 = 33 mm)


@pytest.mark.slow
def test_selected_joints_are_more_accurate_than_all(harvested):
    synthetic, ctx, _ = harvested
    error = np.linalg.norm(ctx.round["mean"][:, 0] - synthetic.joints3d, axis=-1)
    selected = ctx.round["selected"][:, 0]
    assert selected.sum(axis=0).tolist() == [int(np.ceil(0.7 * 24))] * 17
    assert error[selected].mean() < 0.9 * error.mean()
    assert np.percentile(error[selected], 95) < np.percentile(error, 95)


@pytest.mark.slow
def test_limb_lengths_estimated_without_ground_truth(harvested):
    synthetic, ctx, _ = harvested
    truth = np.linalg.norm(synthetic.joints3d[0] - synthetic.joints3d[0, list(ctx.session.skeleton.parents)], axis=-1)
    estimated = ctx.round["limb_lengths"][0]
    limbs = [j for j, p in enumerate(ctx.session.skeleton.parents) if p >= 0]
    assert np.abs(estimated[limbs] - truth[limbs]).max() < 0.04


def test_cube_contains_the_whole_body(harvested):
    synthetic, ctx, _ = harvested
    cubes = ctx.round["cubes"][:, 0]
    offset = np.abs(synthetic.joints3d - cubes[:, None, :3])
    assert (offset < cubes[:, None, 3:4] / 2).all()


def test_marginal_windows_hold_the_mass(harvested):
    _, ctx, _ = harvested
    assert np.median(ctx.round["marginal_mass"][:]) > 0.99
    covariance = ctx.round["cov"][:]
    assert (np.linalg.eigvalsh(covariance.astype(np.float64)) > -1e-6).all()


def test_rerun_is_all_cached(harvested):
    synthetic, ctx, _ = harvested
    again = stages.HarvestContext(ctx.session, ctx.store_uri, CONFIG)
    results = [getattr(stages, f"{stage}_stage")(again) for stage in stages.STAGES]
    assert [r.chunks_computed for r in results] == [0] * len(results)


@pytest.mark.slow
def test_changed_ps_config_recomputes_ps_not_evidence(tmp_path):
    synthetic = make_synthetic_session(tmp_path / "s", num_frames=8, seed=1)
    _, first = run_all(synthetic.path, tmp_path / "store")
    changed = CONFIG.model_copy(update={"ps": CONFIG.ps.model_copy(update={"eps_voxels": 1.5})})
    _, second = run_all(synthetic.path, tmp_path / "store", changed)
    computed = {r.stage: r.chunks_computed for r in second}
    assert computed["evidence"] == 0
    assert computed["cubes"] == 0
    assert computed["limbs"] == 1
    assert computed["ps"] == 1
    assert computed["selection"] == 1
    assert {r.stage: r.key for r in first}["evidence"] == {r.stage: r.key for r in second}["evidence"]


@pytest.mark.slow
def test_resume_after_interruption_matches_uninterrupted(tmp_path):
    synthetic = make_synthetic_session(tmp_path / "s", num_frames=16, seed=2)
    ctx_full, _ = run_all(synthetic.path, tmp_path / "full")

    ctx = stages.HarvestContext(load_session(synthetic.path), str(tmp_path / "resumed"), CONFIG)
    for stage in ("evidence", "persons", "cubes", "limbs"):
        getattr(stages, f"{stage}_stage")(ctx)
    partial = stages.ps_stage(ctx, chunks=[1])  # as if killed after the second chunk
    assert partial.chunks_computed == 1
    resumed = stages.HarvestContext(load_session(synthetic.path), str(tmp_path / "resumed"), CONFIG)
    assert stages.ps_stage(resumed).chunks_computed == 1  # only chunk 0 is left
    stages.selection_stage(resumed)
    for name in ("mean", "cov", "marginals", "selected"):
        assert np.array_equal(resumed.round[name][:], ctx_full.round[name][:]), name

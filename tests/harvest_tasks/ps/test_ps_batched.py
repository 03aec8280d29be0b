"""Frames in batches (harvest_tasks/ps/batched.py, the GPU path, run here on the CPU): every piece
of the batch equals the same computation frame by frame, and the PS stage stores the same poses
whether it solves frames one by one or in batches."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from harvest_tasks.fusion.unaries import fusion_cameras, log_unaries, unaries_from_log
from harvest_tasks.ps.batched import harvest_frames_dense
from harvest_tasks.ps.convolution import fft_shell_correlate
from harvest_tasks.ps.frame import harvest_frame
from harvest_tasks.ps.sum_product import ZeroPosteriorError, dense_belief_propagation
from storage_schemas.configs import FusionConfig, PipelineConfig, PSConfig, exact_dense

GRID = 16
DENSE_FUSION = FusionConfig(grid_size=GRID, prune_threshold=0.0)
DENSE_PS = PSConfig(method="fft", window=8)


def test_a_batch_of_beliefs_gets_each_belief_s_own_message():
    generator = torch.Generator().manual_seed(0)
    beliefs = torch.rand((3, 9, 7, 8), generator=generator, dtype=torch.float64) ** 4
    for lo, hi in (((0, 0, 0), (9, 7, 8)), ((-2, 1, 0), (5, 9, 4))):
        batched = fft_shell_correlate(beliefs, 2.5, 1.0, lo, hi)
        for b in range(3):
            torch.testing.assert_close(batched[b], fft_shell_correlate(beliefs[b], 2.5, 1.0, lo, hi), rtol=1e-10,
                                       atol=1e-12)


def test_dense_sum_product_on_a_batch_equals_each_problem_alone():
    parents = (-1, 0, 1, 1, 0)
    generator = torch.Generator().manual_seed(1)
    unaries = torch.rand((4, len(parents), 10, 10, 10), generator=generator, dtype=torch.float64) ** 3
    lengths = [0.0, 2.0, 3.0, 2.5, 1.5]
    batched = dense_belief_propagation(unaries, parents, lengths, 1.0, fft_shell_correlate)
    assert batched.shape == unaries.shape
    for b in range(4):
        alone = dense_belief_propagation(unaries[b], parents, lengths, 1.0, fft_shell_correlate)
        torch.testing.assert_close(batched[b], alone, rtol=1e-10, atol=1e-14)
    unaries[2, 3] = 0  # one problem of the batch without any pose
    with pytest.raises(ZeroPosteriorError):
        dense_belief_propagation(unaries, parents, lengths, 1.0, fft_shell_correlate)


@pytest.fixture(scope="module")
def frames():
    from bench.bench_ps import synthetic_frames

    rig, skeleton, frames, limb_lengths = synthetic_frames(5, 4, seed=3)
    heatmaps = torch.as_tensor(np.stack([f[0] for f in frames]))
    rois = torch.as_tensor(np.stack([f[1] for f in frames]), dtype=torch.float32)
    cubes = torch.as_tensor(np.stack([f[2] for f in frames]), dtype=torch.float32)
    return fusion_cameras(rig, torch.device("cpu")), skeleton, heatmaps, rois, cubes, limb_lengths


def test_unaries_of_a_batch_of_frames_are_each_frame_s(frames):
    cameras, _, heatmaps, rois, cubes, _ = frames
    batched = log_unaries(heatmaps, rois, cameras, cubes, GRID, -9.0)
    assert batched.shape == (5, 17, GRID, GRID, GRID)
    for b in range(5):
        torch.testing.assert_close(batched[b], log_unaries(heatmaps[b], rois[b], cameras, cubes[b], GRID, -9.0),
                                   rtol=1e-6, atol=1e-5)
    torch.testing.assert_close(unaries_from_log(batched)[1], unaries_from_log(batched[1]))


def test_frames_in_a_batch_get_the_frame_by_frame_marginals(frames):
    cameras, skeleton, heatmaps, rois, cubes, limb_lengths = frames
    heatmaps = heatmaps.clone()
    heatmaps[1, :, 9] = 0  # the left wrist of frame 1: no evidence in any view
    heatmaps[3] = 0  # frame 3: nobody in view
    batch = harvest_frames_dense(heatmaps, rois, cameras, cubes, skeleton.parents, limb_lengths, DENSE_FUSION,
                                 DENSE_PS)
    assert len(batch) == 5
    for b, frame in enumerate(batch):
        alone = harvest_frame(heatmaps[b], rois[b], cameras, cubes[b], skeleton.parents, limb_lengths, DENSE_FUSION,
                              DENSE_PS)
        np.testing.assert_array_equal(frame.empty, alone.empty)
        np.testing.assert_allclose(frame.mean, alone.mean, atol=1e-4)  # metres: a tenth of a millimetre
        np.testing.assert_allclose(frame.covariance, alone.covariance, atol=1e-6)
        np.testing.assert_array_equal(frame.window_origin, alone.window_origin)
        np.testing.assert_allclose(frame.window, alone.window, atol=1e-5)
        np.testing.assert_allclose(frame.window_mass, alone.window_mass, atol=1e-4)
    assert batch[1].empty[9] and not batch[1].empty[:9].any()
    assert batch[3].empty.all()
    with pytest.raises(ValueError, match="voxel size"):
        other = cubes.clone()
        other[0, 3] *= 1.1
        harvest_frames_dense(heatmaps, rois, cameras, other, skeleton.parents, limb_lengths, DENSE_FUSION, DENSE_PS)


def test_batches_need_exact_dense_inference():
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match="ps.batch_frames > 1 .* ps.method = \"fft\" and fusion.prune_threshold = 0"):
        PipelineConfig(ps=PSConfig(batch_frames=8))
    config = PipelineConfig(ps=PSConfig(batch_frames=8, method="fft"), fusion=FusionConfig(prune_threshold=0.0))
    assert config.ps.batch_frames == 8


def test_exact_dense_settings_are_the_ones_batches_need():
    default = PipelineConfig()
    fusion, ps = exact_dense(default.fusion, default.ps, batch_frames=8)
    config = PipelineConfig(fusion=fusion, ps=ps)  # passes the batch validator
    assert (config.fusion.prune_threshold, config.ps.method, config.ps.batch_frames) == (0.0, "fft", 8)
    assert config.fusion.grid_size == default.fusion.grid_size and config.ps.eps_voxels == default.ps.eps_voxels
    fusion, ps = exact_dense(default.fusion, default.ps)  # frame by frame
    assert (fusion.prune_threshold, ps.method, ps.batch_frames) == (0.0, "fft", 1)
    assert default.fusion.prune_threshold > 0 and default.ps.method != "fft"  # the inputs are left as they were


@pytest.mark.slow
def test_the_ps_stage_stores_the_same_poses_in_batches(tmp_path):
    from harvest_tasks import stages
    from harvest_tasks.session.loading import load_session
    from harvest_tasks.synthetic.scenes import make_synthetic_session

    session = make_synthetic_session(tmp_path / "walk", num_frames=7, seed=5).path
    results = {}
    for batch_frames in (1, 4):
        config = PipelineConfig(chunk_frames=4, fusion=DENSE_FUSION, ps=DENSE_PS.model_copy(update={"batch_frames": batch_frames}))
        ctx = stages.HarvestContext(load_session(session), str(tmp_path / f"store-{batch_frames}"), config)
        stages.run_all_stages(ctx)
        results[batch_frames] = {name: np.asarray(ctx.round[name][:]) for name in ("mean", "cov", "marginal_origin")}
    assert np.isfinite(results[1]["mean"]).all()
    np.testing.assert_allclose(results[4]["mean"], results[1]["mean"], atol=1e-4)
    np.testing.assert_allclose(results[4]["cov"], results[1]["cov"], atol=1e-6)
    np.testing.assert_array_equal(results[4]["marginal_origin"], results[1]["marginal_origin"])


def test_the_ps_benchmark_s_batched_arm_runs_and_agrees_with_exact_inference():
    from bench.bench_ps import bench_ps

    result = bench_ps(num_frames=3, grid_size=GRID, batch=2)
    assert result["batch_frames"] == 2 and result["batched_frames_per_s"] > 0
    assert result["batched_max_error_mm"] < 0.01  # float32 batches against float64 frame by frame


def test_bench_refuses_a_device_torch_does_not_know(capfd):
    from flows.cli import main

    assert main(["bench", "ps", "--device", "warp-drive"]) == 2
    assert main(["bench", "shelf", "--batch", "4"]) == 2
    lines = capfd.readouterr().err.strip().splitlines()
    assert lines[0].startswith("harvest: error: --device warp-drive: ") and len(lines) == 2
    assert lines[1] == "harvest: error: --batch is for the ps and pipeline benchmarks, not shelf"
    if not torch.cuda.is_available():  # a CUDA device this machine's torch does not have
        assert main(["bench", "ps", "--device", "cuda"]) == 2
        assert capfd.readouterr().err.strip().startswith("harvest: error: --device cuda: ")

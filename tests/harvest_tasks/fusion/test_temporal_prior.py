"""The temporal prior against its closed form, as a factor of the unaries on every path (dense,
coarse, pruned cells, batched), and what it does to a frame: it settles an ambiguity the views
leave open and cannot veto what they agree on."""

import math

import numpy as np
import pytest
import torch

from harvest_tasks.fusion.grid import voxel_centres
from harvest_tasks.fusion.temporal_prior import TemporalPrior, log_temporal_prior
from harvest_tasks.fusion.unaries import fusion_cameras, log_unaries, unaries_from_log, unaries_in_cells
from harvest_tasks.ps.batched import harvest_frames_dense
from harvest_tasks.ps.frame import frame_unaries, harvest_frame
from harvest_tasks.synthetic import scenes as synthetic
from storage_schemas.configs import FusionConfig, PSConfig, exact_dense
from storage_schemas.skeleton import load_skeleton
from tests.harvest_tasks.fusion.test_unaries import synthetic_frame

SKELETON = load_skeleton("coco17")
CLEAN = synthetic.DetectorFailures(jitter_px=0, outlier=0, swap=0, miss=0, second_peak=0, noise_floor=0)


def limb_lengths(truth):
    return np.array([np.linalg.norm(truth[j] - truth[p]) if p >= 0 else np.nan for j, p in enumerate(SKELETON.parents)])


def test_log_prior_matches_its_closed_form():
    points = torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.3, 0.4], [5.0, 0.0, 0.0]], dtype=torch.float64)
    prediction = torch.zeros(3, dtype=torch.float64)
    sigma, epsilon = 0.1, 0.2
    values = log_temporal_prior(points, prediction, sigma, epsilon).numpy()
    distances = np.array([0.0, 0.1, 0.5, 5.0])
    np.testing.assert_allclose(values, np.log(epsilon + (1 - epsilon) * np.exp(-distances ** 2 / (2 * sigma ** 2))),
                               rtol=1e-12)
    assert values[0] == 0.0  # 1 at the prediction
    assert values[-1] == pytest.approx(math.log(epsilon))  # the floor far away: never -inf
    unknown = torch.full((3,), float("nan"), dtype=torch.float64)
    assert (log_temporal_prior(points, unknown, sigma, epsilon) == 0).all()  # no prediction, no prior
    assert (log_temporal_prior(points, prediction, sigma, 1.0) == 0).all()  # epsilon 1: no prior
    for bad in (0.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="epsilon"):
            log_temporal_prior(points, prediction, sigma, bad)


def test_owned_prior_is_the_per_joint_prior_of_the_owner():
    rng = np.random.default_rng(0)
    predictions = torch.tensor(rng.normal(size=(5, 3)))
    predictions[2] = float("nan")
    prior = TemporalPrior(predictions, 0.2, 0.3)
    points = torch.tensor(rng.normal(size=(40, 3)))
    owner = torch.tensor(rng.integers(0, 5, 40))
    torch.testing.assert_close(prior.owned(points, owner), prior.per_joint(points)[owner, torch.arange(40)])


def _prior_near_truth(truth, offset=0.04, sigma=0.1, epsilon=0.2):
    return TemporalPrior(torch.tensor(truth + offset), sigma, epsilon)


def test_unaries_with_a_prior_are_the_unaries_times_the_prior():
    rig, truth, heatmaps, rois, cube = synthetic_frame(seed=3)
    cameras = fusion_cameras(rig, torch.device("cpu"), torch.float64)
    prior = _prior_near_truth(truth)
    grid = 16
    plain = log_unaries(heatmaps, rois, cameras, cube, grid, -9.0)
    factor = prior.per_joint(voxel_centres(cube, grid).reshape(-1, 3)).unflatten(-1, (grid,) * 3)
    expected = unaries_from_log(plain + factor)
    torch.testing.assert_close(unaries_from_log(log_unaries(heatmaps, rois, cameras, cube, grid, -9.0, prior)),
                               expected)
    every_cell = torch.ones(len(truth), grid // 2, grid // 2, grid // 2, dtype=torch.bool)
    torch.testing.assert_close(unaries_in_cells(heatmaps, rois, cameras, cube, grid, -9.0, every_cell, prior),
                               expected)
    unpruned, _ = exact_dense(FusionConfig(grid_size=grid), PSConfig())
    lengths = torch.as_tensor(np.nan_to_num(limb_lengths(truth)) / float(cube[3] / grid))
    torch.testing.assert_close(frame_unaries(heatmaps, rois, cameras, cube, SKELETON.parents, lengths, unpruned,
                                             PSConfig(), prior), expected)


@pytest.mark.slow
def test_pruned_path_with_a_prior_agrees_with_exact_dense_inference_and_the_batch():
    """The coarse pass sees the prior too, so pruning keeps the same bound as without one; the
    batched dense path applies each frame's own prior."""
    fusion, ps = FusionConfig(grid_size=32), PSConfig()
    exact_fusion, exact_ps = exact_dense(fusion, ps)
    frames = [synthetic_frame(seed=seed) for seed in (1, 2)]
    priors = [_prior_near_truth(truth, offset=0.06) for _, truth, *_ in frames]
    solved = []
    for (rig, truth, heatmaps, rois, cube), prior in zip(frames, priors):
        cameras = fusion_cameras(rig, torch.device("cpu"), torch.float64)
        fast = harvest_frame(heatmaps, rois, cameras, cube, SKELETON.parents, limb_lengths(truth), fusion, ps, prior)
        exact = harvest_frame(heatmaps, rois, cameras, cube, SKELETON.parents, limb_lengths(truth), exact_fusion,
                              exact_ps, prior)
        without = harvest_frame(heatmaps, rois, cameras, cube, SKELETON.parents, limb_lengths(truth), exact_fusion,
                                exact_ps)
        assert np.linalg.norm(fast.mean - exact.mean, axis=-1).max() < 1.5e-3  # metres
        assert np.abs(fast.covariance - exact.covariance).max() < 1e-4
        assert np.linalg.norm(exact.mean - without.mean, axis=-1).max() > 1e-3  # the prior did something
        solved.append(exact)
    rig, truth, heatmaps, rois, cube = frames[0]
    cameras = fusion_cameras(rig, torch.device("cpu"), torch.float32)
    batch = harvest_frames_dense(torch.stack([heatmaps.float()] * 2), torch.stack([rois.float()] * 2), cameras,
                                 torch.stack([cube.float()] * 2), SKELETON.parents, limb_lengths(truth),
                                 exact_fusion, exact_ps.model_copy(update={"batch_frames": 2}),
                                 TemporalPrior(torch.stack([priors[0].predictions, priors[1].predictions]), 0.1, 0.2))
    alone = [harvest_frame(heatmaps.float(), rois.float(), cameras, cube.float(), SKELETON.parents, limb_lengths(truth),
                           exact_fusion, exact_ps, TemporalPrior(prior.predictions.float(), 0.1, 0.2)) for prior in priors]
    for got, want in zip(batch, alone):
        np.testing.assert_allclose(got.mean, want.mean, atol=1e-4)


def _ambiguous_wrist_frame(seed=4):
    """A clean frame whose left wrist has a second, equally strong mode in every view, at the
    same forearm length from the elbow (the limbs cannot tell them apart): (rig, truth, the other
    wrist, heatmaps, rois, cube)."""
    rig, truth, _, rois, cube = synthetic_frame(seed=seed, failures=CLEAN)
    wrist = SKELETON.joint_names.index("left_wrist")
    elbow = SKELETON.parents[wrist]
    forearm = truth[wrist] - truth[elbow]
    axis = np.cross(forearm, [0.0, 0.0, 1.0])
    axis /= np.linalg.norm(axis)
    other = truth.copy()
    other[wrist] = truth[elbow] + np.cross(axis, forearm)  # the forearm turned 90 degrees about an axis across it
    rng = np.random.default_rng(seed)
    maps = []
    for pose in (truth, other):
        pixels = rig.project(pose)
        maps.append(np.stack([synthetic.render_heatmaps(synthetic.apply_affine(rois[c].numpy(), pixels[c]), 64,
                                                        SKELETON, CLEAN, rng) for c in range(len(pixels))]))
    heatmaps = maps[0].copy()
    heatmaps[:, wrist] = np.maximum(maps[0][:, wrist], maps[1][:, wrist])
    return rig, truth, other[wrist], wrist, torch.tensor(heatmaps), rois, cube


@pytest.mark.slow
def test_a_prior_settles_an_ambiguity_and_cannot_veto_the_views():
    rig, truth, other_wrist, wrist, heatmaps, rois, cube = _ambiguous_wrist_frame()
    cameras = fusion_cameras(rig, torch.device("cpu"), torch.float64)
    fusion, ps = FusionConfig(grid_size=32), PSConfig()
    lengths = limb_lengths(truth)
    separation = np.linalg.norm(other_wrist - truth[wrist])
    assert separation > 0.2
    without = harvest_frame(heatmaps, rois, cameras, cube, SKELETON.parents, lengths, fusion, ps)
    assert np.linalg.norm(without.mean[wrist] - truth[wrist]) > 0.25 * separation  # between the two modes

    towards_truth = TemporalPrior(torch.tensor(truth + 0.03), 0.1, 0.1)
    settled = harvest_frame(heatmaps, rois, cameras, cube, SKELETON.parents, lengths, fusion, ps, towards_truth)
    assert np.linalg.norm(settled.mean[wrist] - truth[wrist]) < 0.05
    # The covariance shrinks with the second mode gone.
    assert np.trace(settled.covariance[wrist]) < 0.5 * np.trace(without.covariance[wrist])

    # A prediction 0.5 m off, on a frame whose views all agree: the evidence wins.
    _, _, clean_maps, _, _ = synthetic_frame(seed=4, failures=CLEAN)
    wrong = TemporalPrior(torch.tensor(truth + np.array([0.5, 0.0, 0.0])), 0.1, 0.1)
    clean = harvest_frame(clean_maps, rois, cameras, cube, SKELETON.parents, lengths, fusion, ps)
    vetoed = harvest_frame(clean_maps, rois, cameras, cube, SKELETON.parents, lengths, fusion, ps, wrong)
    assert np.linalg.norm(vetoed.mean - clean.mean, axis=-1).max() < 0.01

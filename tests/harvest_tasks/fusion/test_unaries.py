import pytest
import math

import numpy as np
import torch

from harvest_tasks.fusion.grid import voxel_centres
from harvest_tasks.fusion.unaries import (
    coarse_log_unaries,
    fusion_cameras,
    heatmap_coordinates,
    log_unaries,
    owned_view_log_likelihood,
    unaries_from_log,
    unaries_in_cells,
    view_log_likelihood,
)
from harvest_tasks.geometry.camera import random_rig
from harvest_tasks.ps.frame import harvest_frame
from harvest_tasks.synthetic import scenes as synthetic
from storage_schemas.configs import FusionConfig, PSConfig
from storage_schemas.skeleton import load_skeleton


def synthetic_frame(seed=0, failures=synthetic.DetectorFailures()):
    skeleton = load_skeleton("coco17")
    rng = np.random.default_rng(seed)
    rig = random_rig(4, radius=4.5, height=1.6, seed=seed, target=(0.0, 0.0, 0.9))
    truth = synthetic.walking_sequence(1, 30, skeleton, seed=seed)[0]
    pixels = rig.project(truth)
    rois = np.stack([synthetic.person_roi(pixels[c], 64) for c in range(4)])
    heatmaps = np.stack([synthetic.render_heatmaps(synthetic.apply_affine(rois[c], pixels[c]), 64, skeleton, failures, rng)
                         for c in range(4)])
    lo, hi = truth.min(axis=0), truth.max(axis=0)
    cube = torch.tensor([*((lo + hi) / 2), 2.2], dtype=torch.float64)
    return rig, truth, torch.tensor(heatmaps), torch.tensor(rois), cube


def test_heatmap_coordinates_match_camera_projection_and_roi():
    rig, truth, _, rois, _ = synthetic_frame()
    cameras = fusion_cameras(rig, torch.device("cpu"), torch.float64)
    uv, visible = heatmap_coordinates(torch.tensor(truth), rois[1], cameras[1])
    expected = synthetic.apply_affine(rois[1].numpy(), rig.project(truth)[1])
    assert visible.all()
    assert np.abs(uv.numpy() - expected).max() < 1e-9


def test_points_behind_camera_get_the_floor():
    rig, _, heatmaps, rois, _ = synthetic_frame()
    cameras = fusion_cameras(rig, torch.device("cpu"), torch.float64)
    centre = rig.cameras[0].center
    behind = torch.tensor(centre + (centre - np.array([0.0, 0.0, 0.9])))[None]  # beyond the camera, looking away
    values = view_log_likelihood(heatmaps[0], rois[0], cameras[0], behind, log_floor=-9.0)
    assert (values == -9.0).all()


def test_a_cube_around_a_camera_has_finite_coarse_unaries_equal_to_dense():
    """Voxels behind a camera (a person standing behind one, seen by the others) project to NaN in
    it; the view has no say there, in the coarse guide as in the dense unaries."""
    rig, _, heatmaps, rois, _ = synthetic_frame()
    cameras = fusion_cameras(rig, torch.device("cpu"), torch.float64)
    cube = torch.tensor([*rig.cameras[0].center, 2.0], dtype=torch.float64)  # the camera inside the cube
    coarse = coarse_log_unaries(heatmaps, rois, cameras, cube, 16, -9.0, stride=1)
    dense = log_unaries(heatmaps, rois, cameras, cube, 16, -9.0)
    assert torch.isfinite(coarse).all()
    # the coarse guide samples log-heatmaps, the dense unaries take logs of samples: close, not equal
    assert (coarse - dense).abs().median() < 0.2


@pytest.mark.slow
def test_clean_heatmaps_peak_at_the_true_joint():
    clean = synthetic.DetectorFailures(jitter_px=0, outlier=0, swap=0, miss=0, second_peak=0, noise_floor=0)
    rig, truth, heatmaps, rois, cube = synthetic_frame(failures=clean)
    cameras = fusion_cameras(rig, torch.device("cpu"), torch.float64)
    log_unary = log_unaries(heatmaps, rois, cameras, cube, 64, -9.0)
    centres = voxel_centres(cube, 64).reshape(-1, 3).numpy()
    best = centres[log_unary.flatten(1).argmax(dim=1).numpy()]
    # Within one voxel (34 mm) of the truth, for every joint.
    assert np.linalg.norm(best - truth, axis=-1).max() < 2.2 / 64 * math.sqrt(3)


def test_owned_sampling_equals_per_joint_sampling():
    rig, _, heatmaps, rois, cube = synthetic_frame()
    cameras = fusion_cameras(rig, torch.device("cpu"), torch.float64)
    points = voxel_centres(cube, 8).reshape(-1, 3)
    owner = torch.randint(0, 17, (len(points),))
    full = view_log_likelihood(heatmaps[2], rois[2], cameras[2], points, -9.0)
    owned = owned_view_log_likelihood(heatmaps[2], rois[2], cameras[2], points, owner, -9.0)
    assert torch.allclose(owned, full[owner, torch.arange(len(points))], atol=1e-9)


@pytest.mark.slow
def test_unaries_in_cells_match_dense_where_evaluated():
    rig, _, heatmaps, rois, cube = synthetic_frame(seed=4)
    cameras = fusion_cameras(rig, torch.device("cpu"), torch.float64)
    dense = unaries_from_log(log_unaries(heatmaps, rois, cameras, cube, 64, -9.0))
    cells = torch.zeros(17, 32, 32, 32, dtype=torch.bool)
    best = dense.flatten(1).argmax(dim=1)
    for joint, index in enumerate(best.tolist()):
        x, rest = divmod(index, 64 * 64)
        y, z = divmod(rest, 64)
        cells[joint, x // 2 - 1: x // 2 + 2, y // 2 - 1: y // 2 + 2, z // 2 - 1: z // 2 + 2] = True
    pruned = unaries_in_cells(heatmaps, rois, cameras, cube, 64, -9.0, cells)
    fine_cells = cells.repeat_interleave(2, 1).repeat_interleave(2, 2).repeat_interleave(2, 3)
    assert torch.allclose(pruned[fine_cells], dense[fine_cells], atol=1e-9)
    assert (pruned[~fine_cells] == 0).all()


@pytest.mark.slow
def test_a_blank_view_is_the_floor_everywhere_as_if_sampled():
    """A view whose maps are all zero (a person not seen there) is not sampled, but the unaries of
    every path are those of sampling it: the floor at every voxel."""
    rig, _, heatmaps, rois, cube = synthetic_frame(seed=5)
    cameras = fusion_cameras(rig, torch.device("cpu"), torch.float64)
    heatmaps = heatmaps.clone()
    heatmaps[2] = 0
    points = voxel_centres(cube, 16).flatten(-4, -2)
    sampled = sum(view_log_likelihood(heatmaps[v], rois[v], cameras[v], points, -9.0) for v in range(4))
    torch.testing.assert_close(log_unaries(heatmaps, rois, cameras, cube, 16, -9.0), sampled.unflatten(-1, (16,) * 3))
    batch = torch.stack([heatmaps, heatmaps])
    torch.testing.assert_close(log_unaries(batch, torch.stack([rois, rois]), cameras, torch.stack([cube, cube]), 16,
                                           -9.0)[1], sampled.unflatten(-1, (16,) * 3))
    cells = torch.ones(17, 8, 8, 8, dtype=torch.bool)
    torch.testing.assert_close(unaries_in_cells(heatmaps, rois, cameras, cube, 16, -9.0, cells),
                               unaries_from_log(sampled.unflatten(-1, (16,) * 3)))


def test_coarse_unaries_peak_near_the_fine_peak():
    clean = synthetic.DetectorFailures(jitter_px=0, outlier=0, swap=0, miss=0, second_peak=0, noise_floor=0)
    rig, truth, heatmaps, rois, cube = synthetic_frame(failures=clean)
    cameras = fusion_cameras(rig, torch.device("cpu"), torch.float64)
    coarse = coarse_log_unaries(heatmaps, rois, cameras, cube, 64, -9.0, stride=2)
    centres = voxel_centres(cube, 64)[1::2, 1::2, 1::2].reshape(-1, 3).numpy()
    best = centres[coarse.flatten(1).argmax(dim=1).numpy()]
    assert np.linalg.norm(best - truth, axis=-1).max() < 2 * 2.2 / 64 * math.sqrt(3)


@pytest.mark.slow
def test_fast_path_agrees_with_exact_dense_inference():
    """Coarse-to-fine unaries + windowed PS against every voxel evaluated and dense FFT messages."""
    parents = load_skeleton("coco17").parents
    fast_fusion, fast_ps = FusionConfig(), PSConfig()
    exact_fusion, exact_ps = FusionConfig(prune_threshold=0.0), PSConfig(method="fft")
    for seed in (1, 2):
        rig, truth, heatmaps, rois, cube = synthetic_frame(seed=seed)
        limbs = np.array([np.linalg.norm(truth[j] - truth[p]) if p >= 0 else np.nan for j, p in enumerate(parents)])
        cameras = fusion_cameras(rig, torch.device("cpu"), torch.float64)
        fast = harvest_frame(heatmaps, rois, cameras, cube, parents, limbs, fast_fusion, fast_ps)
        exact = harvest_frame(heatmaps, rois, cameras, cube, parents, limbs, exact_fusion, exact_ps)
        assert np.linalg.norm(fast.mean - exact.mean, axis=-1).max() < 1.5e-3  # metres
        assert np.abs(fast.covariance - exact.covariance).max() < 1e-4

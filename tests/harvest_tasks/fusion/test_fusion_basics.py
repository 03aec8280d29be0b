import numpy as np
import torch

from harvest_tasks.fusion.grid import grid_origin, voxel_centres
from harvest_tasks.fusion.peaks import apply_affine, heatmap_peaks, invert_affine


def test_voxel_centres_closed_form():
    cube = torch.tensor([1.0, -2.0, 0.5, 2.0], dtype=torch.float64)
    centres = voxel_centres(cube, 4)
    assert torch.allclose(centres[0, 0, 0], torch.tensor([0.25, -2.75, -0.25], dtype=torch.float64))
    assert torch.allclose(centres[3, 2, 1], torch.tensor([1.75, -1.75, 0.25], dtype=torch.float64))
    assert torch.allclose(centres.mean(dim=(0, 1, 2)), cube[:3])
    assert torch.allclose(grid_origin(cube, 4), centres[0, 0, 0])


def test_affine_inverse_round_trip():
    rng = np.random.default_rng(0)
    affine = np.concatenate([rng.normal(size=(5, 2, 2)) + 3 * np.eye(2), rng.normal(size=(5, 2, 1))], axis=-1)
    points = rng.normal(size=(5, 2))
    back = apply_affine(invert_affine(affine), apply_affine(affine, points))
    assert np.allclose(back, points)


def test_heatmap_peak_subpixel_and_image_coordinates():
    v, u = np.mgrid[0:32, 0:32]
    true_uv = np.array([12.3, 20.7])
    heatmap = np.exp(-((u - true_uv[0]) ** 2 + (v - true_uv[1]) ** 2) / (2 * 1.5**2))
    roi = np.array([[0.5, 0.0, -10.0], [0.0, 0.5, -4.0]])  # heatmap = 0.5 * image + offset
    pixels, scores = heatmap_peaks(heatmap[None, None], roi[None])
    expected = (true_uv - roi[:, 2]) / 0.5
    assert np.abs(pixels[0, 0] - expected).max() < 0.1 / 0.5  # within 0.1 heatmap px
    assert 0.9 < scores[0, 0] <= 1.0

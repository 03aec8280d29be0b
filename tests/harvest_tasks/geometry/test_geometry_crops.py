"""The crop helper against its closed form: crop index i of an S crop of a square ROI (centre c, side
L, rotation t) is image index c + (L / S) R(t) (i + 0.5 - S / 2) - 0.5; the ROI around image points."""

from __future__ import annotations

import math

import numpy as np
import pytest

from harvest_tasks.fusion.peaks import apply_affine, invert_affine
from harvest_tasks.geometry.crops import (
    Roi,
    crop_affine,
    crop_images,
    crop_roi,
    crop_to_heatmap,
    heatmap_affine,
    heatmap_to_crop,
    project_to_image,
    roi_from_points,
    warp,
)

ROIS = [Roi(210.0, 140.0, 180.0, 0.0), Roi(205.3, 151.7, 97.0, 0.7), Roi(190.0, 160.0, 64.0, -2.5)]


def closed_form(roi: Roi, size: int, index: np.ndarray) -> np.ndarray:
    """Image pixel indices (N, 2) of crop pixel indices (N, 2)."""
    c, s = math.cos(roi.rotation), math.sin(roi.rotation)
    turn = np.array([[c, -s], [s, c]])
    return np.array([roi.x_center, roi.y_center]) + (roi.side / size) * (index + 0.5 - size / 2) @ turn.T - 0.5


@pytest.fixture(scope="module")
def index():
    return np.array([[0.0, 0.0], [63.0, 0.0], [0.0, 63.0], [10.0, 40.0], [31.5, 31.5]])


@pytest.mark.parametrize("roi", ROIS)
def test_crop_to_image_matrix_is_the_closed_form(roi, index):
    np.testing.assert_allclose(apply_affine(roi.crop_to_image_matrix(64), index), closed_form(roi, 64, index),
                               atol=1e-9)


@pytest.mark.parametrize("roi", ROIS)
def test_crop_samples_the_image_where_the_closed_form_says(roi):
    """A linear image is sampled exactly by bilinear interpolation, so crop pixel (row j, column i)
    holds the image's value at the closed-form point, up to OpenCV's 1/32-pixel sample positions."""
    ys, xs = np.mgrid[0:300, 0:400].astype(np.float32)
    image = np.stack([xs, ys], -1)  # channel 0 = x index, channel 1 = y index
    crop = crop_roi(image, roi, 32)
    rows, cols = np.mgrid[0:32, 0:32]
    index = np.stack([cols.ravel(), rows.ravel()], -1).astype(np.float64)
    np.testing.assert_allclose(crop.reshape(-1, 2), closed_form(roi, 32, index), atol=1 / 32)


def test_border_is_replicated_or_zero():
    image = np.full((20, 20), 7, np.uint8)
    far = Roi(100.0, 100.0, 10.0)
    assert (crop_roi(image, far, 8) == 7).all()
    assert (crop_roi(image, far, 8, border="zero") == 0).all()


def test_crop_writes_into_dst():
    image = np.random.default_rng(0).integers(0, 255, (50, 60, 3), np.uint8)
    dst = np.zeros((16, 16, 3), np.uint8)
    crop_roi(image, ROIS[2], 16, dst=dst)
    np.testing.assert_array_equal(dst, crop_roi(image, ROIS[2], 16))


def test_forward_warp_equals_inverse_warp():
    image = np.random.default_rng(1).random((300, 400)).astype(np.float32)
    to_image = ROIS[1].crop_to_image_matrix(32)
    np.testing.assert_allclose(warp(image, invert_affine(to_image), 32), crop_roi(image, ROIS[1], 32), atol=1e-4)


@pytest.mark.parametrize("offset", [0.0, 0.5])
@pytest.mark.parametrize("roi", ROIS)
def test_heatmap_affine_and_crop_affine_are_the_closed_form(roi, offset, index):
    """Heatmap pixel u of an H heatmap covers crop coordinate (u + offset) / H, crop index i covers
    (i + 0.5) / S; crop_affine of the heatmap ROI inverts the crop -> image map."""
    image = closed_form(roi, 256, index)
    uv = apply_affine(heatmap_affine(roi, 64, offset), image)
    np.testing.assert_allclose(uv, (index + 0.5) * 64 / 256 - offset, atol=1e-9)
    np.testing.assert_allclose(crop_to_heatmap(index, 256, 64, offset), uv, atol=1e-9)
    np.testing.assert_allclose(heatmap_to_crop(uv, 256, 64, offset), index, atol=1e-9)
    back = apply_affine(crop_affine(heatmap_affine(roi, 64, offset), 256, 64, offset), image)
    np.testing.assert_allclose(back, index, atol=1e-9)


@pytest.mark.parametrize("roi", ROIS)
def test_project_to_image_uses_continuous_coordinates(roi, index):
    np.testing.assert_allclose(project_to_image(index + 0.5, roi, 64), closed_form(roi, 64, index) + 0.5, atol=1e-9)


def test_heatmap_affine_inverts_the_crop_map():
    roi = Roi(812.3, 401.7, 517.0, 0.7)
    to_image = roi.crop_to_image_matrix(64)
    ij = np.array([[0.0, 0.0], [63.0, 0.0], [10.5, 40.25], [31.5, 31.5]])
    image = ij @ to_image[:, :2].T + to_image[:, 2]
    for offset, shift in ((0.5, 0.0), (0.0, 0.5)):
        a = heatmap_affine(roi, 64, offset)
        np.testing.assert_allclose(image @ a[:, :2].T + a[:, 2], ij + shift, atol=1e-9)


def test_crop_pixels_land_where_the_roi_says():
    """A dot in the image is found in the 256 crop where the heatmap affine puts it (x4 stride)."""
    image = np.zeros((1080, 1920, 3), np.uint8)
    x, y = 1000, 500
    image[y - 2:y + 3, x - 2:x + 3] = 255
    roi = Roi(980.0, 530.0, 400.0, 0.4)
    crop = crop_images([image], [roi], 256)[0, ..., 0].astype(float)
    vs, us = np.mgrid[0:256, 0:256]
    found = np.array([(us * crop).sum(), (vs * crop).sum()]) / crop.sum()  # crop pixel indices
    a = heatmap_affine(roi, 64, 0.5)
    uv = a @ [x, y, 1.0]
    np.testing.assert_allclose((found + 0.5) / 4 - 0.5, uv, atol=0.05)


def test_roi_from_points_contains_the_points_upright():
    rng = np.random.default_rng(0)
    body = np.c_[rng.uniform(-40, 40, 30), rng.uniform(-200, 200, 30)]  # tall, thin
    body[:2] = [[0, -200], [0, 200]]
    angle = 0.6
    turn = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    points = body @ turn.T + [700, 500]
    hip, shoulder = turn @ [0, 150] + [700, 500], turn @ [0, -150] + [700, 500]
    roi = roi_from_points(points, 0.25, up=(hip, shoulder))
    assert roi.rotation == pytest.approx(angle, abs=1e-9)
    uv = points @ heatmap_affine(roi, 64, 0.5)[:, :2].T + heatmap_affine(roi, 64, 0.5)[:, 2]
    assert uv.min() > 64 * 0.25 / 1.5 - 1
    assert uv.max() < 64 - 64 * 0.25 / 1.5
    assert roi.side == pytest.approx(400 * 1.5, rel=0.05)
    assert roi_from_points(np.full((3, 2), np.nan), 0.25) is None

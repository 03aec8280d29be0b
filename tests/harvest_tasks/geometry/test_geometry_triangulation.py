"""DLT and RANSAC triangulation on exact synthetic data, outliers, missing views and cheirality."""

import numpy as np
import pytest
import torch

from harvest_tasks.geometry.camera import Camera, CameraGroup, random_rig
from harvest_tasks.geometry.triangulation import projection_matrices, triangulate_dlt, triangulate_ransac


@pytest.fixture(scope="module")
def rig() -> CameraGroup:
    return random_rig(4, radius=4.0, height=1.5, distortion_scale=0.05, seed=3)


@pytest.fixture(scope="module")
def points() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.uniform([-0.8, -0.8, 0.0], [0.8, 0.8, 1.8], (60, 3))


def test_dlt_recovers_exact_points(rig, points):
    recovered = rig.triangulate(rig.project(points))
    np.testing.assert_allclose(recovered, points, atol=1e-6)
    assert np.abs(recovered - points).max() < 1e-9


def test_dlt_keeps_batch_shape_and_skips_missing_views(rig, points):
    pixels = rig.project(points.reshape(6, 10, 3))  # (C, 6, 10, 2)
    pixels[0, :, :5] = np.nan
    pixels[1, :, :2] = np.nan
    recovered = rig.triangulate(pixels)
    assert recovered.shape == (6, 10, 3)
    np.testing.assert_allclose(recovered, points.reshape(6, 10, 3), atol=1e-9)


def test_dlt_needs_two_views(rig, points):
    pixels = rig.project(points[:3])
    pixels[1:, 0] = np.nan  # one view left
    pixels[:, 1] = np.nan  # none left
    recovered = rig.triangulate(pixels)
    assert np.isnan(recovered[:2]).all()
    np.testing.assert_allclose(recovered[2], points[2], atol=1e-9)


def test_dlt_weights_drop_and_favour_views(rig, points):
    pixels = rig.project(points)
    pixels[3] += 40.0  # a bad camera
    weights = np.ones((4, len(points)))
    weights[3] = 0.0
    np.testing.assert_allclose(rig.triangulate(pixels, weights), points, atol=1e-9)
    unweighted_error = np.linalg.norm(rig.triangulate(pixels) - points, axis=-1).mean()
    weights[3] = 0.1
    weighted_error = np.linalg.norm(rig.triangulate(pixels, weights) - points, axis=-1).mean()
    assert weighted_error < unweighted_error / 2


def test_dlt_closed_form_two_cameras():
    # Cameras at x = -1 and x = +1 looking down +z: a point at depth z sits at x/z = (X +- 1) / z.
    projections = torch.tensor([[[1.0, 0, 0, 1], [0, 1, 0, 0], [0, 0, 1, 0]],
                                [[1.0, 0, 0, -1], [0, 1, 0, 0], [0, 0, 1, 0]]], dtype=torch.float64)
    point = np.array([0.3, -0.2, 5.0])
    normalized = torch.tensor([[[(point[0] + 1) / 5, point[1] / 5]], [[(point[0] - 1) / 5, point[1] / 5]]])
    np.testing.assert_allclose(triangulate_dlt(normalized, projections)[0].numpy(), point, atol=1e-12)


def test_ransac_recovers_points_and_flags_outlier_view(rig, points):
    pixels = rig.project(points)
    pixels[2] += np.array([150.0, -90.0])
    result = rig.triangulate_ransac(pixels, threshold_px=5.0)
    np.testing.assert_allclose(result.points3d, points, atol=1e-6)
    expected = np.ones((4, len(points)), dtype=bool)
    expected[2] = False
    np.testing.assert_array_equal(result.inliers, expected)
    assert result.reprojection_error.max() < 1e-6


def test_ransac_outlier_in_different_views_per_point(rig, points):
    pixels = rig.project(points)
    bad_view = np.arange(len(points)) % 4
    pixels[bad_view, np.arange(len(points))] += 200.0
    result = rig.triangulate_ransac(pixels, threshold_px=5.0)
    np.testing.assert_allclose(result.points3d, points, atol=1e-6)
    assert (~result.inliers[bad_view, np.arange(len(points))]).all()
    assert (result.inliers.sum(0) == 3).all()


def test_ransac_with_scores_and_min_views(rig, points):
    pixels = rig.project(points[:10])
    scores = np.full((4, 10), 0.9)
    scores[0] = 0.0  # a zero score is a missing observation
    result = rig.triangulate_ransac(pixels, scores, threshold_px=5.0, min_views=3)
    np.testing.assert_allclose(result.points3d, points[:10], atol=1e-6)
    assert not result.inliers[0].any()
    strict = rig.triangulate_ransac(pixels, scores, threshold_px=5.0, min_views=4)
    assert np.isnan(strict.points3d).all()
    assert not strict.inliers.any()
    assert np.isnan(strict.reprojection_error).all()


def test_ransac_nan_observations_and_too_few_views(rig, points):
    pixels = rig.project(points[:4])
    pixels[:3, 0] = np.nan  # one view only
    pixels[1, 1] = np.nan
    result = rig.triangulate_ransac(pixels, threshold_px=5.0)
    assert np.isnan(result.points3d[0]).all()
    assert not result.inliers[:, 0].any()
    np.testing.assert_allclose(result.points3d[1:], points[1:4], atol=1e-6)
    assert not result.inliers[1, 1]


def facing_cameras() -> CameraGroup:
    """Two cameras at z = -5 looking up +z and one at z = +5 looking down -z; no distortion."""
    matrix = np.array([[1000.0, 0, 500], [0, 1000.0, 500], [0, 0, 1]])
    def camera(name, center, rotation_matrix):
        return Camera(name, (1000, 1000), matrix, rotation=rotation_matrix, translation=-rotation_matrix @ center)
    turn = np.diag([1.0, -1.0, -1.0])  # pi about x: looks down -z
    return CameraGroup([
        camera("a", np.array([-1.0, 0, -5]), np.eye(3)),
        camera("b", np.array([1.0, 0, -5]), np.eye(3)),
        camera("c", np.array([0.0, 0, 5]), turn),
    ])


def test_point_behind_a_camera_is_never_its_inlier():
    group = facing_cameras()
    point = np.array([[0.2, 0.1, 0.0]])
    pixels = group.project(point)
    result = group.triangulate_ransac(pixels, threshold_px=2.0)
    np.testing.assert_allclose(result.points3d, point, atol=1e-9)
    assert result.inliers.all()

    # In front of a and b, behind c: c's pixel lies exactly on the point's (sign-less) ray, so only
    # the depth test keeps c out.
    behind = np.array([[0.2, 0.1, 7.0]])
    pixels = group.project(behind)
    depth = group.depth(behind)
    assert depth[2, 0] < 0
    result = group.triangulate_ransac(pixels, threshold_px=2.0)
    np.testing.assert_allclose(result.points3d, behind, atol=1e-9)
    np.testing.assert_array_equal(result.inliers[:, 0], [True, True, False])


def test_hypothesis_behind_its_own_cameras_is_rejected():
    # Rays of a and b meet behind both cameras: the pair's DLT point has negative depth in a and b.
    group = facing_cameras().subset(["a", "b"])
    behind_both = np.array([[0.0, 0.0, -8.0]])
    pixels_in_front = group.project(np.array([[0.0, 0.0, -2.0]]))
    # Observations consistent with the point at z = -8 (behind both) are the mirror images.
    mirrored = np.stack([group[c].project(behind_both) for c in range(2)])
    assert (group.depth(behind_both) < 0).all()
    result = group.triangulate_ransac(mirrored, threshold_px=2.0)
    assert np.isnan(result.points3d).all()
    assert not result.inliers.any()
    sane = group.triangulate_ransac(pixels_in_front, threshold_px=2.0)
    np.testing.assert_allclose(sane.points3d, [[0.0, 0.0, -2.0]], atol=1e-9)


def test_torch_ransac_float32():
    group = random_rig(3, seed=1)
    points = torch.tensor([[0.1, 0.2, 1.0], [0.5, -0.3, 0.4]], dtype=torch.float64)
    pixels = torch.tensor(group.project(points.numpy()), dtype=torch.float32)
    t = group.as_tensors(dtype=torch.float32)
    result = triangulate_ransac(pixels, None, *t, threshold_px=3.0)
    assert result.points.dtype == torch.float32
    np.testing.assert_allclose(result.points.numpy(), points.numpy(), atol=1e-3)
    assert projection_matrices(t.rotation_matrix, t.translation).shape == (3, 3, 4)


def test_reprojection_error(rig, points):
    pixels = rig.project(points)
    pixels[1, 0] += [3.0, 4.0]
    pixels[2, 1] = np.nan
    errors = rig.reprojection_error(points, pixels)
    assert errors.shape == (4, len(points))
    assert errors[1, 0] == pytest.approx(5.0)
    assert np.isnan(errors[2, 1])
    assert np.nanmax(np.delete(errors.ravel(), [1 * len(points) + 0])) < 1e-9

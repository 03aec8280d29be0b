"""Rotations, distortion and projection against OpenCV and closed forms."""

import math

import cv2
import numpy as np
import pytest
import torch

from harvest_tasks.geometry.distortion import distort_normalized, undistort_normalized
from harvest_tasks.geometry.projection import (
    camera_center,
    matrix_to_rodrigues,
    project_points,
    rodrigues_to_matrix,
    undistort_pixels,
    world_to_camera,
)

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def random_camera(rng: np.random.Generator):
    matrix = np.array([[rng.uniform(800, 1500), 0.0, rng.uniform(900, 1000)],
                       [0.0, rng.uniform(800, 1500), rng.uniform(500, 580)],
                       [0.0, 0.0, 1.0]])
    distortions = np.array([rng.normal(0, 0.1), rng.normal(0, 0.03), rng.normal(0, 1e-3), rng.normal(0, 1e-3),
                            rng.normal(0, 0.01)])
    rotation = rng.normal(0, 1.0, 3)
    translation = rng.normal(0, 1.0, 3) + [0, 0, 5.0]
    return matrix, distortions, rotation, translation


def points_in_front(rng, rotation, translation, count=200):
    """World points within +-0.5 normalized units of the optical axis, 2 to 8 units deep."""
    in_camera = np.column_stack([rng.uniform(-0.5, 0.5, (count, 2)), np.ones(count)]) * rng.uniform(2, 8, (count, 1))
    rotation_matrix = cv2.Rodrigues(rotation)[0]
    return (in_camera - translation) @ rotation_matrix


# --- rotations -------------------------------------------------------------------------------------

def test_rodrigues_matches_opencv_on_random_vectors():
    rng = np.random.default_rng(0)
    vectors = rng.normal(0, 1.5, (500, 3))
    ours = rodrigues_to_matrix(torch.tensor(vectors)).numpy()
    theirs = np.stack([cv2.Rodrigues(v)[0] for v in vectors])
    np.testing.assert_allclose(ours, theirs, atol=1e-14)
    back = matrix_to_rodrigues(torch.tensor(theirs)).numpy()
    np.testing.assert_allclose(back, np.stack([cv2.Rodrigues(m)[0].ravel() for m in theirs]), atol=1e-10)


def test_rodrigues_closed_forms():
    quarter_turn_about_z = rodrigues_to_matrix(torch.tensor([0.0, 0.0, math.pi / 2], dtype=torch.float64))
    np.testing.assert_allclose(quarter_turn_about_z.numpy(), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    identity = rodrigues_to_matrix(torch.zeros(3, dtype=torch.float64))
    np.testing.assert_array_equal(identity.numpy(), np.eye(3))
    tiny = torch.tensor([1e-9, -2e-9, 3e-9], dtype=torch.float64)
    np.testing.assert_allclose(rodrigues_to_matrix(tiny).numpy(), np.eye(3) + cv2.Rodrigues(tiny.numpy())[0] - np.eye(3), atol=1e-18)
    np.testing.assert_allclose(matrix_to_rodrigues(rodrigues_to_matrix(tiny)).numpy(), tiny.numpy(), rtol=1e-6)


@pytest.mark.parametrize("axis", [[1.0, 0, 0], [0, 1.0, 0], [1.0, 2.0, -2.0]])
def test_matrix_to_rodrigues_at_and_near_pi(axis):
    axis = np.array(axis) / np.linalg.norm(axis)
    for angle in (math.pi, math.pi - 1e-7, math.pi - 1e-3):
        vector = torch.tensor(axis * angle)
        back = matrix_to_rodrigues(rodrigues_to_matrix(vector))
        # At exactly pi, r and -r are the same rotation.
        np.testing.assert_allclose(rodrigues_to_matrix(back).numpy(), rodrigues_to_matrix(vector).numpy(), atol=1e-12)
        assert abs(back.norm().item() - angle) < 1e-9


def test_rodrigues_gradient_is_finite_at_identity():
    vector = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    rodrigues_to_matrix(vector)[0, 1].backward()
    # d R / d r at 0 is the skew matrix: R[0, 1] = -r_z.
    np.testing.assert_allclose(vector.grad.numpy(), [0, 0, -1])


def test_rotations_keep_batch_dims_and_float32():
    vectors = torch.randn(4, 5, 3, generator=torch.Generator().manual_seed(0))
    matrices = rodrigues_to_matrix(vectors)
    assert matrices.shape == (4, 5, 3, 3)
    assert matrices.dtype == torch.float32
    np.testing.assert_allclose(matrix_to_rodrigues(matrices).numpy(), vectors.numpy(), atol=1e-5)


# --- projection ------------------------------------------------------------------------------------

def test_project_points_matches_opencv_on_random_cameras():
    rng = np.random.default_rng(1)
    for _ in range(10):
        matrix, distortions, rotation, translation = random_camera(rng)
        points = points_in_front(rng, rotation, translation)
        theirs = cv2.projectPoints(points, rotation, translation, matrix, distortions)[0][:, 0]
        pixels, depth = project_points(torch.tensor(points), torch.tensor(matrix), torch.tensor(distortions),
                                       rodrigues_to_matrix(torch.tensor(rotation)), torch.tensor(translation))
        np.testing.assert_allclose(pixels.numpy(), theirs, atol=1e-8)
        expected_depth = (points @ cv2.Rodrigues(rotation)[0].T + translation)[:, 2]
        np.testing.assert_allclose(depth.numpy(), expected_depth, atol=1e-12)


def test_pinhole_closed_form():
    # Identity pose, no distortion: u = fx X / Z + cx, v = fy Y / Z + cy.
    matrix = torch.tensor([[1000.0, 0, 640], [0, 900.0, 360], [0, 0, 1]], dtype=torch.float64)
    points = torch.tensor([[0.0, 0, 2], [1.0, -0.5, 4], [-2.0, 3, 10]], dtype=torch.float64)
    pixels, depth = project_points(points, matrix, torch.zeros(5, dtype=torch.float64),
                                   torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64))
    np.testing.assert_allclose(pixels.numpy(), [[640, 360], [890, 247.5], [440, 630]], atol=1e-12)
    np.testing.assert_allclose(depth.numpy(), [2, 4, 10])


def test_world_to_camera_and_center_closed_form():
    rotation_matrix = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64)
    translation = torch.tensor([1.0, 2, 3], dtype=torch.float64)
    point = torch.tensor([[1.0, 0, 0]], dtype=torch.float64)
    np.testing.assert_allclose(world_to_camera(point, rotation_matrix, translation).numpy(), [[1, 3, 3]])
    center = camera_center(rotation_matrix, translation)
    np.testing.assert_allclose(world_to_camera(center, rotation_matrix, translation).numpy(), [0, 0, 0], atol=1e-15)


def test_four_distortions_mean_k3_zero():
    xy = torch.tensor([[0.3, -0.2], [0.5, 0.4]], dtype=torch.float64)
    four = torch.tensor([0.1, -0.05, 1e-3, 2e-3], dtype=torch.float64)
    np.testing.assert_array_equal(distort_normalized(xy, four).numpy(),
                                  distort_normalized(xy, torch.cat([four, torch.zeros(1, dtype=torch.float64)])).numpy())


def test_camera_parameters_broadcast_over_camera_axis():
    rng = np.random.default_rng(2)
    cameras = [random_camera(rng) for _ in range(3)]
    points = torch.tensor(rng.normal(0, 0.3, (7, 3)))
    stacked = [torch.tensor(np.stack(parts)) for parts in zip(*cameras)]
    rotation_matrices = rodrigues_to_matrix(stacked[2])
    pixels, depth = project_points(points, stacked[0][:, None], stacked[1][:, None], rotation_matrices[:, None],
                                   stacked[3][:, None])
    assert pixels.shape == (3, 7, 2)
    assert depth.shape == (3, 7)
    for c, (matrix, distortions, rotation, translation) in enumerate(cameras):
        theirs = cv2.projectPoints(points.numpy(), rotation, translation, matrix, distortions)[0][:, 0]
        np.testing.assert_allclose(pixels[c].numpy(), theirs, atol=1e-8)


# --- undistortion ----------------------------------------------------------------------------------

def test_undistort_matches_opencv_default_iterations():
    rng = np.random.default_rng(3)
    for _ in range(10):
        matrix, distortions, _, _ = random_camera(rng)
        pixels = np.column_stack([rng.uniform(0, 1920, 300), rng.uniform(0, 1080, 300)])
        theirs = cv2.undistortPoints(pixels[:, None], matrix, distortions)[:, 0]
        ours = undistort_pixels(torch.tensor(pixels), torch.tensor(matrix), torch.tensor(distortions), iterations=5)
        # In pixels, as the brief asks: below 1e-6 px.
        np.testing.assert_allclose(ours.numpy() * matrix[0, 0], theirs * matrix[0, 0], atol=1e-6)


def test_undistort_matches_opencv_with_more_iterations():
    rng = np.random.default_rng(4)
    matrix, distortions, _, _ = random_camera(rng)
    pixels = np.column_stack([rng.uniform(0, 1920, 300), rng.uniform(0, 1080, 300)])
    criteria = (cv2.TERM_CRITERIA_COUNT, 20, 0.0)
    theirs = cv2.undistortPoints(pixels[:, None], matrix, distortions, criteria=criteria)[:, 0]
    ours = undistort_pixels(torch.tensor(pixels), torch.tensor(matrix), torch.tensor(distortions), iterations=20)
    np.testing.assert_allclose(ours.numpy() * matrix[0, 0], theirs * matrix[0, 0], atol=1e-6)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype,tolerance", [(torch.float64, 1e-9), (torch.float32, 1e-4)])
def test_projection_round_trips_through_undistort(device, dtype, tolerance):
    rng = np.random.default_rng(5)
    matrix, distortions, rotation, translation = random_camera(rng)
    points = points_in_front(rng, rotation, translation)
    as_tensor = lambda a: torch.tensor(a, dtype=dtype, device=device)  # noqa: E731
    rotation_matrix = rodrigues_to_matrix(as_tensor(rotation))
    pixels, depth = project_points(as_tensor(points), as_tensor(matrix), as_tensor(distortions), rotation_matrix,
                                   as_tensor(translation))
    normalized = undistort_pixels(pixels, as_tensor(matrix), as_tensor(distortions))
    in_camera = world_to_camera(as_tensor(points), rotation_matrix, as_tensor(translation))
    expected = in_camera[:, :2] / in_camera[:, 2:]
    assert normalized.dtype == dtype
    assert normalized.device.type == device
    assert (normalized - expected).abs().max().item() < tolerance
    assert (depth > 0).all()


def test_undistort_inverts_distort_in_normalized_coordinates():
    xy = torch.tensor(np.random.default_rng(6).uniform(-0.6, 0.6, (500, 2)))
    distortions = torch.tensor([-0.2, 0.05, 1e-3, -5e-4, 0.0], dtype=torch.float64)
    back = undistort_normalized(distort_normalized(xy, distortions), distortions, iterations=50)
    np.testing.assert_allclose(back.numpy(), xy.numpy(), atol=1e-12)

"""The numpy Camera / CameraGroup API: parameters, projections, derived cameras, specs, random rigs."""

import cv2
import numpy as np
import pytest
import torch

from harvest_tasks.geometry.camera import Camera, CameraGroup, look_at_rotation, random_rig
from storage_schemas.camera import CameraSpec, RigSpec


@pytest.fixture(scope="module")
def camera() -> Camera:
    return Camera(
        name="cam01",
        size=(1920, 1080),
        matrix=np.array([[1100.0, 0, 950], [0, 1105.0, 545], [0, 0, 1]]),
        distortions=[-0.12, 0.04, 1e-3, -2e-3],
        rotation=[0.2, -1.1, 0.3],
        translation=[0.1, 1.2, 4.0],
    )


def scene_points(count=100, seed=0):
    return np.random.default_rng(seed).uniform([-0.7, -0.7, 0.0], [0.7, 0.7, 1.8], (count, 3))


def test_four_distortions_are_padded_and_arrays_frozen(camera):
    assert camera.distortions.shape == (5,)
    assert camera.distortions[4] == 0
    with pytest.raises(ValueError):
        camera.matrix[0, 0] = 1.0


def test_project_matches_opencv(camera):
    points = scene_points()
    theirs = cv2.projectPoints(points, camera.rotation, camera.translation, camera.matrix, camera.distortions)[0][:, 0]
    np.testing.assert_allclose(camera.project(points), theirs, atol=1e-8)
    assert camera.project(points.reshape(10, 10, 3)).shape == (10, 10, 2)


def test_center_depth_and_pinhole_projection(camera):
    center = camera.center
    np.testing.assert_allclose(camera.rotation_matrix @ center + camera.translation, 0, atol=1e-12)
    points = scene_points()
    homogeneous = np.column_stack([points, np.ones(len(points))])
    extrinsics = np.hstack([camera.rotation_matrix, camera.translation[:, None]])  # [R | t]
    in_camera = homogeneous @ extrinsics.T
    np.testing.assert_allclose(camera.depth(points), in_camera[:, 2], atol=1e-12)
    np.testing.assert_allclose(camera.to_camera(points), in_camera, atol=1e-12)
    pinhole = homogeneous @ (camera.matrix @ extrinsics).T
    undistorted = Camera(camera.name, camera.size, camera.matrix, np.zeros(5), camera.rotation, camera.translation)
    np.testing.assert_allclose(undistorted.project(points), pinhole[:, :2] / pinhole[:, 2:], atol=1e-9)


def test_rotation_matrix_input_is_converted(camera):
    same = Camera("x", camera.size, camera.matrix, camera.distortions, camera.rotation_matrix, camera.translation)
    np.testing.assert_allclose(same.rotation, camera.rotation, atol=1e-12)
    with pytest.raises(ValueError, match="not a rotation"):
        Camera("x", camera.size, camera.matrix, rotation=np.diag([1.0, 1.0, -1.0]))


@pytest.mark.parametrize("bad", [
    {"size": (0, 10)}, {"size": (10.5, 10)}, {"matrix": np.eye(2)}, {"distortions": [0.1, 0.2]},
    {"translation": [0, np.nan, 0]}, {"matrix": np.diag([-1.0, 1.0, 1.0])}, {"name": ""},
])
def test_invalid_cameras_raise(camera, bad):
    values = {"name": "x", "size": camera.size, "matrix": camera.matrix, "distortions": camera.distortions,
              "rotation": camera.rotation, "translation": camera.translation, **bad}
    with pytest.raises(ValueError):
        Camera(**values)


def test_spec_round_trip_is_exact(camera):
    spec = camera.to_spec()
    assert isinstance(spec, CameraSpec)
    assert len(spec.distortions) == 4  # k3 = 0 stays Pose2Sim-shaped
    again = Camera.from_spec(spec)
    for field in ("matrix", "distortions", "rotation", "translation"):
        np.testing.assert_array_equal(getattr(again, field), getattr(camera, field))
    with_k3 = Camera("k3", camera.size, camera.matrix, [0.1, 0, 0, 0, 0.02])
    assert len(with_k3.to_spec().distortions) == 5


def test_as_tensors_device_and_dtype(camera):
    tensors = camera.as_tensors(dtype=torch.float32)
    assert tensors.matrix.dtype == torch.float32
    assert tensors.distortions.shape == (5,)
    np.testing.assert_allclose(tensors.rotation_matrix.numpy(), camera.rotation_matrix, atol=1e-7)


def test_cropped(camera):
    points = scene_points()
    crop = camera.cropped(offset=(100, 40), size=(1280, 720))
    np.testing.assert_allclose(crop.project(points), camera.project(points) - [100, 40], atol=1e-9)


def test_resized_maps_pixel_edges(camera):
    half = camera.resized((960, 540))
    points = scene_points()
    # Pixel centre u in the full image is at (u + 0.5) / 2 - 0.5 in the half-size image.
    np.testing.assert_allclose(half.project(points), (camera.project(points) + 0.5) / 2 - 0.5, atol=1e-9)


@pytest.mark.parametrize("turns", [1, 2, 3, 4])
def test_rotated_image_is_exact(camera, turns):
    points = scene_points()
    rotated = camera.rotated_image(turns)
    expected = camera.project(points)
    width, height = camera.size
    for _ in range(turns % 4):
        expected = np.stack([height - 1 - expected[:, 1], expected[:, 0]], -1)
        width, height = height, width
    assert rotated.size == (width, height)
    np.testing.assert_allclose(rotated.project(points), expected, atol=1e-8)
    np.testing.assert_allclose(rotated.center, camera.center, atol=1e-12)


def test_group_access_subset_and_spec():
    group = random_rig(3, seed=2)
    assert group.names == ["cam01", "cam02", "cam03"]
    assert len(group) == 3
    assert group["cam02"] is group[1]
    assert group.index("cam03") == 2
    with pytest.raises(KeyError, match="cam09"):
        group["cam09"]
    sub = group.subset(["cam03", "cam01"])
    assert sub.names == ["cam03", "cam01"]
    spec = group.to_spec()
    assert isinstance(spec, RigSpec)
    assert spec.camera_names == group.names
    assert CameraGroup.from_spec(spec).to_spec() == spec
    with pytest.raises(ValueError, match="unique"):
        CameraGroup([group[0], group[0]])


def test_group_projection_shapes_and_values():
    group = random_rig(3, seed=2)
    points = scene_points(24).reshape(4, 6, 3)
    pixels, depth = group.project_with_depth(points)
    assert pixels.shape == (3, 4, 6, 2)
    assert depth.shape == (3, 4, 6)
    for c, camera in enumerate(group):
        np.testing.assert_allclose(pixels[c], camera.project(points), atol=1e-10)
        np.testing.assert_allclose(group.depth(points)[c], camera.depth(points), atol=1e-12)
    with pytest.raises(ValueError, match="camera-first"):
        group.triangulate(pixels[:2])


def test_look_at_rotation_is_upright_in_z_up_world():
    rotation = look_at_rotation(np.array([-4.0, 0, 1.5]), np.array([0.0, 0, 0]))
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    down_in_world = rotation[1]
    assert down_in_world[2] < 0  # image y points down in the world
    np.testing.assert_allclose(rotation[0], [0, -1, 0], atol=1e-12)  # looking along +x, right is -y


def test_random_rig_cameras_look_at_target():
    group = random_rig(5, radius=4.5, height=1.6, size=(1280, 720), focal=900.0, seed=7)
    assert len(group) == 5
    assert all(c.size == (1280, 720) for c in group)
    for camera in group:
        center = camera.center
        assert np.hypot(center[0], center[1]) == pytest.approx(4.5)
        assert center[2] == pytest.approx(1.6)
        u, v = camera.project(np.zeros((1, 3)))[0]
        assert abs(u - 639.5) < 0.02 * 1280
        assert abs(v - 359.5) < 0.02 * 720  # origin near the image centre
        assert camera.depth(np.zeros((1, 3)))[0] > 0
        assert camera.distortions[4] == 0
        assert 0.98 * 900 <= camera.matrix[0, 0] <= 1.02 * 900
    assert random_rig(5, seed=7).to_spec() == random_rig(5, seed=7).to_spec()
    # A standing person at the origin is in view of every camera.
    body = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.8], [0.5, 0.5, 1.0], [-0.5, -0.5, 1.0]])
    pixels = random_rig(4, radius=4.5, height=1.6, seed=0).project(body)
    assert ((pixels >= 0) & (pixels < [1920, 1080])).all()

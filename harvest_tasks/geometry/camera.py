"""Calibrated cameras with an aniposelib-like API: `Camera` and `CameraGroup` (numpy in, numpy out).

The maths is in the torch modules beside this one (projection, distortion, triangulation); these
classes hold parameters, convert arrays and stack cameras. Conventions are OpenCV's and the
Pose2Sim/Anipose TOML's: x_cam = R x_world + t with R from the Rodrigues vector `rotation`;
`matrix` is K in pixels; `distortions` are k1 k2 p1 p2 k3; pixel centres are at integers.
Computation runs in float64 on the CPU; torch users take `as_tensors(device, dtype)` instead.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from storage_schemas.camera import CameraSpec, RigSpec

if TYPE_CHECKING:
    import torch

    from harvest_tasks.geometry import projection, triangulation

DEFAULT_UNDISTORT_ITERATIONS = 20


class CameraTensors(NamedTuple):
    """Camera parameters as tensors; stacked (C, ...) when they come from a CameraGroup."""

    matrix: torch.Tensor  # (3, 3)
    distortions: torch.Tensor  # (5,)
    rotation_matrix: torch.Tensor  # (3, 3)
    translation: torch.Tensor  # (3,)


def _maths() -> tuple[projection, triangulation]:
    """The torch modules that do the maths, imported on first use: building and checking cameras
    needs none of them, and a run that finds its session finished must not pay torch's import."""
    from harvest_tasks.geometry import projection, triangulation

    return projection, triangulation


def _tensor(values) -> torch.Tensor:
    import torch

    array = np.asarray(values, dtype=np.float64)
    # torch refuses to share memory with read-only arrays (the camera's own parameters are).
    return torch.as_tensor(array if array.flags.writeable else array.copy())


def _frozen_array(values, shape: tuple[int, ...], what: str) -> np.ndarray:
    array = np.array(values, dtype=np.float64)
    if array.shape != shape:
        raise ValueError(f"{what} must have shape {shape}, got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{what} has a non-finite value: {array.tolist()}")
    array.setflags(write=False)
    return array


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated camera. `rotation` is a Rodrigues vector (a 3x3 matrix is converted)."""

    name: str
    size: tuple[int, int]  # (width, height) in pixels
    matrix: np.ndarray  # (3, 3) K
    distortions: np.ndarray = field(default_factory=lambda: np.zeros(5))  # (5,) k1 k2 p1 p2 k3
    rotation: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (3,) Rodrigues, world to camera
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (3,) world to camera

    def __post_init__(self) -> None:
        if not self.name:
            raise ValueError("camera name must not be empty")
        width, height = (int(v) for v in self.size)
        if (width, height) != tuple(self.size) or width <= 0 or height <= 0:
            raise ValueError(f"camera {self.name!r}: size must be two positive integers (width, height), got {self.size}")
        distortions = np.asarray(self.distortions, dtype=np.float64).ravel()
        if len(distortions) == 4:
            distortions = np.append(distortions, 0.0)
        rotation = np.asarray(self.rotation, dtype=np.float64)
        if rotation.shape == (3, 3):
            if not (np.isfinite(rotation).all() and np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6)
                    and np.linalg.det(rotation) > 0):
                raise ValueError(f"camera {self.name!r}: rotation matrix is not a rotation: {rotation.tolist()}")
            rotation = _maths()[0].matrix_to_rodrigues(_tensor(rotation)).numpy()
        values = {
            "size": (width, height),
            "matrix": _frozen_array(self.matrix, (3, 3), f"camera {self.name!r}: matrix"),
            "distortions": _frozen_array(distortions, (5,), f"camera {self.name!r}: distortions (k1 k2 p1 p2 [k3])"),
            "rotation": _frozen_array(rotation.ravel(), (3,), f"camera {self.name!r}: rotation"),
            "translation": _frozen_array(np.ravel(self.translation), (3,), f"camera {self.name!r}: translation"),
        }
        for key, value in values.items():
            object.__setattr__(self, key, value)
        if self.matrix[0, 0] <= 0 or self.matrix[1, 1] <= 0:
            raise ValueError(f"camera {self.name!r}: focal lengths must be positive, got {self.matrix[0, 0]}, {self.matrix[1, 1]}")

    def __repr__(self) -> str:
        fx, fy, cx, cy = self.matrix[0, 0], self.matrix[1, 1], self.matrix[0, 2], self.matrix[1, 2]
        return (f"Camera({self.name!r}, size={self.size}, f=({fx:.1f}, {fy:.1f}), c=({cx:.1f}, {cy:.1f}), "
                f"center={np.round(self.center, 3).tolist()})")

    # --- parameters ---------------------------------------------------------------------------

    @cached_property
    def rotation_matrix(self) -> np.ndarray:
        """(3, 3) world-to-camera rotation."""
        matrix = _maths()[0].rodrigues_to_matrix(_tensor(self.rotation)).numpy()
        matrix.setflags(write=False)
        return matrix

    @property
    def center(self) -> np.ndarray:
        """(3,) the camera's position in world coordinates, -R^T t."""
        return _maths()[0].camera_center(_tensor(self.rotation_matrix), _tensor(self.translation)).numpy()

    def as_tensors(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> CameraTensors:
        """The parameters as tensors (float64 unless `dtype`) for the functions of
        `harvest_tasks.geometry.projection`."""
        import torch

        dtype = torch.float64 if dtype is None else dtype
        return CameraTensors(
            *(torch.tensor(a, dtype=dtype, device=device)
              for a in (self.matrix, self.distortions, self.rotation_matrix, self.translation))
        )

    # --- maps ---------------------------------------------------------------------------------

    def to_camera(self, points) -> np.ndarray:
        """World points (..., 3) in this camera's frame (..., 3)."""
        return _maths()[0].world_to_camera(_tensor(points), _tensor(self.rotation_matrix),
                                           _tensor(self.translation)).numpy()

    def project_with_depth(self, points) -> tuple[np.ndarray, np.ndarray]:
        """World points (..., 3) -> distorted pixels (..., 2) and camera-frame depth (...)."""
        t = self.as_tensors()
        pixels, depth = _maths()[0].project_points(_tensor(points), t.matrix, t.distortions, t.rotation_matrix,
                                                   t.translation)
        return pixels.numpy(), depth.numpy()

    def project(self, points) -> np.ndarray:
        """World points (..., 3) -> distorted pixels (..., 2). Check `depth` before trusting them."""
        return self.project_with_depth(points)[0]

    def depth(self, points) -> np.ndarray:
        """World points (..., 3) -> z in the camera frame (...); <= 0 is at or behind the camera."""
        return self.to_camera(points)[..., 2]

    # --- derived cameras ----------------------------------------------------------------------

    def _replace(self, **changes) -> "Camera":
        values = {"name": self.name, "size": self.size, "matrix": self.matrix, "distortions": self.distortions,
                  "rotation": self.rotation, "translation": self.translation}
        values.update(changes)
        return Camera(**values)

    def with_name(self, name: str) -> "Camera":
        return self._replace(name=name)

    def cropped(self, offset: tuple[float, float], size: tuple[int, int]) -> "Camera":
        """The camera of a crop whose top-left pixel is `offset` (x, y) in this camera's image."""
        matrix = self.matrix.copy()
        matrix[0, 2] -= offset[0]
        matrix[1, 2] -= offset[1]
        return self._replace(matrix=matrix, size=tuple(size))

    def resized(self, size: tuple[int, int]) -> "Camera":
        """The camera of the whole image resampled to `size` (pixel centres stay at integers)."""
        scale_x, scale_y = size[0] / self.size[0], size[1] / self.size[1]
        matrix = self.matrix.copy()
        matrix[0, :2] *= scale_x
        matrix[1, 1] *= scale_y
        # Pixel i covers [i - 0.5, i + 0.5]: edges scale, centres do not.
        matrix[0, 2] = (matrix[0, 2] + 0.5) * scale_x - 0.5
        matrix[1, 2] = (matrix[1, 2] + 0.5) * scale_y - 0.5
        return self._replace(matrix=matrix, size=tuple(size))

    def rotated_image(self, quarter_turns: int) -> "Camera":
        """The camera of this camera's image rotated clockwise by `quarter_turns` x 90 degrees.

        A clockwise quarter turn sends pixel (u, v) to (h - 1 - v, u). It is exact in the model: the
        camera turns about its optical axis (x' = -y, y' = x), fx and fy swap, and the tangential
        coefficients follow as p1' = p2, p2' = -p1.
        """
        camera = self
        for _ in range(quarter_turns % 4):
            m, d = camera.matrix, camera.distortions
            if m[0, 1] != 0:
                raise ValueError(f"camera {self.name!r}: cannot rotate an image with a skewed matrix")
            width, height = camera.size
            matrix = np.array([[m[1, 1], 0.0, height - 1 - m[1, 2]], [0.0, m[0, 0], m[0, 2]], [0.0, 0.0, 1.0]])
            turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
            camera = camera._replace(
                size=(height, width),
                matrix=matrix,
                distortions=np.array([d[0], d[1], d[3], -d[2], d[4]]),
                rotation=turn @ camera.rotation_matrix,
                translation=turn @ camera.translation,
            )
        return camera

    # --- serialisation ------------------------------------------------------------------------

    @classmethod
    def from_spec(cls, spec: CameraSpec) -> "Camera":
        return cls(spec.name, spec.size, spec.matrix, spec.distortions, spec.rotation, spec.translation)

    def to_spec(self) -> CameraSpec:
        """Four distortions (Pose2Sim's k1 k2 p1 p2) unless k3 is used."""
        distortions = self.distortions if self.distortions[4] != 0 else self.distortions[:4]
        return CameraSpec(
            name=self.name,
            size=self.size,
            matrix=tuple(tuple(float(v) for v in row) for row in self.matrix),
            distortions=tuple(float(v) for v in distortions),
            rotation=tuple(float(v) for v in self.rotation),
            translation=tuple(float(v) for v in self.translation),
        )


class RansacResult(NamedTuple):
    points3d: np.ndarray  # (N, 3), NaN where fewer than min_views inliers
    inliers: np.ndarray  # (C, N) bool
    reprojection_error: np.ndarray  # (N,) mean pixels over the inliers


class CameraGroup:
    """An ordered set of uniquely named cameras; the order is the order of every `camera` axis."""

    def __init__(self, cameras: Sequence[Camera], metadata: Mapping[str, object] | None = None):
        self.cameras: tuple[Camera, ...] = tuple(cameras)
        if not self.cameras:
            raise ValueError("a camera group needs at least one camera")
        names = [c.name for c in self.cameras]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ValueError(f"camera names must be unique, repeated: {duplicates}")
        self.metadata: dict[str, object] = dict(metadata or {})

    def __repr__(self) -> str:
        return f"CameraGroup({self.names})"

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def __len__(self) -> int:
        return len(self.cameras)

    def __iter__(self) -> Iterator[Camera]:
        return iter(self.cameras)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no camera named {name!r}; cameras are {self.names}") from None

    def __getitem__(self, key: int | str) -> Camera:
        return self.cameras[self.index(key) if isinstance(key, str) else key]

    def subset(self, names: Sequence[str]) -> "CameraGroup":
        """The named cameras, in the order given."""
        return CameraGroup([self[name] for name in names], self.metadata)

    @classmethod
    def from_spec(cls, spec: RigSpec) -> "CameraGroup":
        return cls([Camera.from_spec(c) for c in spec.cameras], spec.metadata)

    def to_spec(self) -> RigSpec:
        return RigSpec(cameras=tuple(c.to_spec() for c in self.cameras), metadata=dict(self.metadata))

    def as_tensors(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> CameraTensors:
        """Parameters stacked camera-first: matrix (C, 3, 3), distortions (C, 5), ..."""
        per_camera = [c.as_tensors(device, dtype) for c in self.cameras]
        import torch

        return CameraTensors(*(torch.stack(parts) for parts in zip(*per_camera)))

    # --- projection ---------------------------------------------------------------------------

    def _per_camera(self, points2d) -> torch.Tensor:
        """Pixels (C, ..., 2) as a float64 tensor, checked against the number of cameras."""
        tensor = _tensor(points2d)
        if tensor.dim() < 2 or tensor.shape[0] != len(self) or tensor.shape[-1] != 2:
            raise ValueError(f"points2d must be camera-first (C={len(self)}, ..., 2), got shape {tuple(tensor.shape)}")
        return tensor

    def _broadcast(self, tensors: CameraTensors, batch_dims: int) -> CameraTensors:
        """Camera parameters (C, ...) reshaped to broadcast over `batch_dims` point dims."""
        ones = (1,) * batch_dims
        return CameraTensors(*(t.reshape(t.shape[:1] + ones + t.shape[1:]) for t in tensors))

    def project_with_depth(self, points) -> tuple[np.ndarray, np.ndarray]:
        """World points (..., 3) -> pixels (C, ..., 2) and depth (C, ...)."""
        points = _tensor(points)
        t = self._broadcast(self.as_tensors(), points.dim() - 1)
        pixels, depth = _maths()[0].project_points(points, t.matrix, t.distortions, t.rotation_matrix, t.translation)
        return pixels.numpy(), depth.numpy()

    def project(self, points) -> np.ndarray:
        """World points (..., 3) -> distorted pixels in every camera (C, ..., 2)."""
        return self.project_with_depth(points)[0]

    def depth(self, points) -> np.ndarray:
        """World points (..., 3) -> camera-frame depth in every camera (C, ...)."""
        return self.project_with_depth(points)[1]

    def reprojection_error(self, points3d, points2d) -> np.ndarray:
        """Pixel distance between projected points3d (..., 3) and observed points2d (C, ..., 2):
        (C, ...), NaN where either is missing."""
        observed = self._per_camera(points2d)
        projected = _tensor(self.project(points3d))
        return (projected - observed).norm(dim=-1).numpy()

    # --- triangulation ------------------------------------------------------------------------

    def triangulate(self, points2d, weights=None) -> np.ndarray:
        """Linear (DLT) triangulation on undistorted normalized coordinates.

        points2d (C, ..., 2) pixels, NaN for missing; weights (C, ...) optional per-observation
        confidences -> (..., 3), NaN where fewer than two cameras observe the point.
        """
        pixels = self._per_camera(points2d)
        batch_shape = pixels.shape[1:-1]
        t = self.as_tensors()
        projection, triangulation = _maths()
        normalized = projection.undistort_pixels(pixels.reshape(len(self), -1, 2), t.matrix[:, None],
                                                 t.distortions[:, None], DEFAULT_UNDISTORT_ITERATIONS)
        if weights is not None:
            weights = _tensor(weights).reshape(len(self), -1)
        points = triangulation.triangulate_dlt(normalized, triangulation.projection_matrices(t.rotation_matrix,
                                                                                             t.translation), weights)
        return points.reshape(*batch_shape, 3).numpy()

    def triangulate_ransac(self, points2d, scores=None, threshold_px: float = 10.0, min_views: int = 2) -> RansacResult:
        """Robust triangulation, exhaustive over camera pairs (see `triangulation.triangulate_ransac`).

        points2d (C, ..., 2) pixels, NaN for missing; scores (C, ...) confidences or None.
        Returns points3d (..., 3), inliers (C, ...) bool and mean inlier reprojection error (...)
        in pixels; points with fewer than `min_views` inliers are NaN with no inliers.
        A point behind a camera is never that camera's inlier.
        """
        pixels = self._per_camera(points2d)
        batch_shape = pixels.shape[1:-1]
        if scores is not None:
            scores = _tensor(scores).reshape(len(self), -1)
        t = self.as_tensors()
        result = _maths()[1].triangulate_ransac(
            pixels.reshape(len(self), -1, 2), scores, t.matrix, t.distortions, t.rotation_matrix, t.translation,
            threshold_px=threshold_px, min_views=min_views, undistort_iterations=DEFAULT_UNDISTORT_ITERATIONS,
        )
        return RansacResult(
            result.points.reshape(*batch_shape, 3).numpy(),
            result.inliers.reshape(len(self), *batch_shape).numpy(),
            result.reprojection_error.reshape(batch_shape).numpy(),
        )


def look_at_rotation(center: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """(3, 3) world-to-camera rotation of a camera at `center` looking at `target`, image upright
    (image y, pointing down, has a negative `up` component)."""
    forward = np.asarray(target, dtype=float) - np.asarray(center, dtype=float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    norm = np.linalg.norm(right)
    if norm < 1e-9:
        raise ValueError("the camera looks along the up direction: its roll is undefined")
    right /= norm
    down = np.cross(forward, right)
    return np.stack([right, down, forward])


def random_rig(
    num_cameras: int,
    radius: float = 4.0,
    height: float = 1.5,
    size: tuple[int, int] = (1920, 1080),
    focal: float = 1000.0,
    distortion_scale: float = 0.02,
    seed: int = 0,
    target: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> CameraGroup:
    """Cameras `cam01`, `cam02`, ... evenly spaced (with a little jitter) on a horizontal circle of
    `radius` at `height`, all looking at `target` (the origin) with the image upright.

    World frame: Z up, metres (as Pose2Sim and Qualisys). Intrinsics: `focal` +-2 %, principal
    point within 1 % of the image centre, k1 ~ N(0, distortion_scale), k2 ~ N(0, distortion_scale / 4),
    p1, p2 ~ N(0, distortion_scale / 20), k3 = 0 (so the rig survives a Pose2Sim TOML round trip).
    """
    rng = np.random.default_rng(seed)
    width, image_height = size
    phase = rng.uniform(0, 2 * math.pi)
    cameras = []
    for i in range(num_cameras):
        angle = phase + 2 * math.pi * i / num_cameras + rng.normal(0, 0.05)
        center = np.array([radius * math.cos(angle), radius * math.sin(angle), height])
        rotation_matrix = look_at_rotation(center, np.asarray(target, dtype=float))
        fx = focal * (1 + rng.uniform(-0.02, 0.02))
        fy = fx * (1 + rng.uniform(-0.002, 0.002))
        cx = (width - 1) / 2 + rng.uniform(-0.01, 0.01) * width
        cy = (image_height - 1) / 2 + rng.uniform(-0.01, 0.01) * image_height
        distortions = np.array([
            rng.normal(0, distortion_scale),
            rng.normal(0, distortion_scale / 4),
            rng.normal(0, distortion_scale / 20),
            rng.normal(0, distortion_scale / 20),
            0.0,
        ])
        cameras.append(Camera(
            name=f"cam{i + 1:02d}",
            size=(width, image_height),
            matrix=np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]),
            distortions=distortions,
            rotation=rotation_matrix,
            translation=-rotation_matrix @ center,
        ))
    return CameraGroup(cameras, {"adjusted": False, "error": 0.0})

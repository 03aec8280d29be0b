"""OpenCV's lens distortion model (k1 k2 p1 p2 k3) on normalized image coordinates.

Normalized coordinates are camera-frame (x/z, y/z). With r^2 = x^2 + y^2:
    x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)
    y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y
Distortion coefficients are (..., 4) or (..., 5) (k3 = 0 when absent) and broadcast against the
points' batch dims, so a (C, 1, 5) stack distorts (C, N, 2) points camera by camera.
"""

from __future__ import annotations

import torch


def pad_distortions(distortions: torch.Tensor) -> torch.Tensor:
    """k1 k2 p1 p2 [k3] -> k1 k2 p1 p2 k3 (k3 = 0 when absent).

    distortions (..., 4 or 5) -> (..., 5).
    """
    count = distortions.shape[-1]
    if count == 5:
        return distortions
    if count == 4:
        return torch.cat([distortions, torch.zeros_like(distortions[..., :1])], -1)
    raise ValueError(f"distortions must be k1 k2 p1 p2 [k3] (4 or 5 values), got {count}")


def distort_normalized(normalized: torch.Tensor, distortions: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Apply the distortion to ideal normalized coordinates.

    normalized (..., 2), distortions (..., 4 or 5) -> distorted normalized (..., 2); with `dim`,
    the coordinates along that axis instead, e.g. (2, N) with dim=-2: coordinate-major points,
    whose x and y are each contiguous (several times faster on a CPU for many points).
    """
    k1, k2, p1, p2, k3 = pad_distortions(distortions).unbind(-1)
    x, y = normalized.unbind(dim)
    xy = x * y
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    x_distorted = x * radial + 2 * p1 * xy + p2 * (r2 + 2 * x * x)
    y_distorted = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * xy
    return torch.stack([x_distorted, y_distorted], dim)


def normalized_to_pixels(normalized: torch.Tensor, matrix: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Distorted normalized coordinates -> pixels through K (skew included).

    normalized (..., 2), matrix (..., 3, 3) -> pixels (..., 2); `dim` as for distort_normalized.
    """
    x, y = normalized.unbind(dim)
    u = matrix[..., 0, 0] * x + matrix[..., 0, 1] * y + matrix[..., 0, 2]
    v = matrix[..., 1, 1] * y + matrix[..., 1, 2]
    return torch.stack([u, v], dim)


def pixels_to_normalized(pixels: torch.Tensor, matrix: torch.Tensor) -> torch.Tensor:
    """Inverse of `normalized_to_pixels`: pixels -> distorted normalized coordinates.

    pixels (..., 2), matrix (..., 3, 3) -> (..., 2).
    """
    u, v = pixels.unbind(-1)
    y = (v - matrix[..., 1, 2]) / matrix[..., 1, 1]
    x = (u - matrix[..., 0, 2] - matrix[..., 0, 1] * y) / matrix[..., 0, 0]
    return torch.stack([x, y], -1)


def undistort_normalized(
    distorted: torch.Tensor, distortions: torch.Tensor, iterations: int = 20
) -> torch.Tensor:
    """Invert `distort_normalized` by OpenCV's fixed-point iteration (cv2.undistortPoints).

    distorted (..., 2), distortions (..., 4 or 5) -> ideal normalized (..., 2). OpenCV runs 5
    iterations by default; more cost little and matter for strong distortion far off-axis.
    Where the model folds back (beyond its monotonic range) there is no unique inverse and the
    iteration may not converge; like OpenCV, a point whose radial factor turns negative is reset to
    its distorted coordinates and left there.
    """
    k1, k2, p1, p2, k3 = pad_distortions(distortions).unbind(-1)
    x0, y0 = distorted.unbind(-1)
    x, y = x0, y0
    running = torch.ones_like(x0, dtype=torch.bool)
    for _ in range(iterations):
        r2 = x * x + y * y
        inverse_radial = 1 / (1 + r2 * (k1 + r2 * (k2 + r2 * k3)))
        delta_x = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        delta_y = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        folded = running & (inverse_radial < 0)
        running = running & ~folded
        x = torch.where(running, (x0 - delta_x) * inverse_radial, torch.where(folded, x0, x))
        y = torch.where(running, (y0 - delta_y) * inverse_radial, torch.where(folded, y0, y))
    return torch.stack([x, y], -1)

"""The capture volume of a rig: the space at least two of its cameras see, where people can be
found in 3D. A rig whose cameras share no view (a wrong rotation, units or image size in the
calibration) has none, and nobody can be triangulated in it."""

from __future__ import annotations

import numpy as np

from harvest_tasks.geometry.camera import CameraGroup

SAMPLES_PER_AXIS = 24  # a coarse grid: the test is whether any of the space is shared, not how much


def capture_box(rig: CameraGroup, margin: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) world corners of a box holding the camera centres and the points where each two
    cameras' optical axes pass closest in front of both (where they look), widened by `margin`."""
    centres = np.stack([camera.center for camera in rig])
    axes = np.stack([camera.rotation_matrix[2] for camera in rig])  # optical axes in world
    points = [centres]
    for a in range(len(rig)):
        for b in range(a + 1, len(rig)):
            # Closest points of the lines centre_a + s axis_a and centre_b + t axis_b.
            w = centres[a] - centres[b]
            cosine = axes[a] @ axes[b]
            denominator = 1 - cosine**2
            if denominator < 1e-6:
                continue
            s = (cosine * (axes[b] @ w) - axes[a] @ w) / denominator
            t = ((axes[b] @ w) - cosine * (axes[a] @ w)) / denominator
            if s > 0 and t > 0:
                points.append(((centres[a] + s * axes[a] + centres[b] + t * axes[b]) / 2)[None])
    points = np.concatenate(points)
    return points.min(0) - margin, points.max(0) + margin


def shared_view_fraction(rig: CameraGroup, min_views: int = 2) -> float:
    """The share of a coarse grid over `capture_box` that at least `min_views` cameras see (in front
    of them, inside the image)."""
    low, high = capture_box(rig)
    axes = [np.linspace(low[i], high[i], SAMPLES_PER_AXIS) for i in range(3)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    pixels, depth = rig.project_with_depth(points)  # (C, N, 2), (C, N)
    sizes = np.array([camera.size for camera in rig], dtype=np.float64)[:, None]
    seen = (depth > 0) & np.isfinite(pixels).all(-1) & (pixels >= 0).all(-1) & (pixels <= sizes - 1).all(-1)
    return float((seen.sum(0) >= min_views).mean())

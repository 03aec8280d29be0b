"""Heatmap peaks in image pixels, the input of robust triangulation and cube placement."""

from __future__ import annotations

import numpy as np


_ORDERED_BITS = {np.dtype(np.float16): np.int16, np.dtype(np.float32): np.int32}


def ordered_bits(values: np.ndarray) -> np.ndarray | None:
    """float16 or float32 values (any shape) as their bits read as signed integers (a view where
    they are contiguous), which order like the floats for non-negative values, a negative float
    reading negative; None for other dtypes. Heatmaps are gigabytes of float16, which has no
    hardware comparison: the integers compare several times faster, and exactly."""
    integers = _ORDERED_BITS.get(values.dtype)
    return None if integers is None else np.ascontiguousarray(values).view(integers)


def invert_affine(affine: np.ndarray) -> np.ndarray:
    """(..., 2, 3) inverse of 2x3 affines [M | b]: x = M^-1 (u - b)."""
    linear = np.linalg.inv(affine[..., :2])
    offset = -np.einsum("...ij,...j->...i", linear, affine[..., 2])
    return np.concatenate([linear, offset[..., None]], axis=-1)


def apply_affine(affine: np.ndarray, points: np.ndarray) -> np.ndarray:
    """points (..., 2) through affines (..., 2, 3) that broadcast against them."""
    return np.einsum("...ij,...j->...i", affine[..., :2], points) + affine[..., 2]


def subpixel_offsets(maps: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Sub-pixel offsets of integer peaks: maps (N, H, W), the peak of map n at column u[n], row v[n]
    -> (N, 2) offsets (du, dv) in [-0.5, 0.5], each from a 1D parabola through the peak and its two
    neighbours on that axis (0 at a border or where the values do not curve down)."""
    height, width = maps.shape[-2:]
    rows = np.arange(len(maps))
    centre = maps[rows, v, u]

    def parabola_offset(minus: np.ndarray, plus: np.ndarray) -> np.ndarray:
        curvature = minus - 2 * centre + plus
        with np.errstate(divide="ignore", invalid="ignore"):
            offset = np.where(curvature < 0, 0.5 * (minus - plus) / curvature, 0.0)
        return np.clip(offset, -0.5, 0.5)

    uc, vc = np.clip(u, 1, width - 2), np.clip(v, 1, height - 2)
    du = np.where((u > 0) & (u < width - 1), parabola_offset(maps[rows, v, uc - 1], maps[rows, v, uc + 1]), 0.0)
    dv = np.where((v > 0) & (v < height - 1), parabola_offset(maps[rows, vc - 1, u], maps[rows, vc + 1, u]), 0.0)
    return np.stack([du, dv], axis=-1).astype(np.float32)


def heatmap_peaks(heatmaps: np.ndarray, rois: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel argmax of every heatmap, mapped back to image pixels.

    heatmaps (..., J, H, W), rois (..., 2, 3) image->heatmap affines.
    Returns pixels (..., J, 2) as (x, y) and scores (..., J), the heatmap value at the argmax.
    The peak is refined by a 1D parabola through the argmax and its neighbours on each axis
    (`subpixel_offsets`), which removes most of the half-pixel quantisation of a 64-pixel heatmap.
    """
    heatmaps = np.asarray(heatmaps, dtype=np.float32)
    *lead, height, width = heatmaps.shape
    flat = heatmaps.reshape(-1, height, width)
    index = flat.reshape(len(flat), -1).argmax(axis=1)
    v, u = np.divmod(index, width)
    scores = flat[np.arange(len(flat)), v, u]
    heatmap_uv = (np.stack([u, v], axis=-1) + subpixel_offsets(flat, u, v)).reshape(*lead, 2).astype(np.float64)
    image_from_heatmap = invert_affine(np.asarray(rois, dtype=np.float64))
    pixels = apply_affine(image_from_heatmap[..., None, :, :], heatmap_uv)
    return pixels, scores.reshape(lead)

"""Crops of the views the 2D model saw, rebuilt from the stored image -> heatmap ROIs.

A stored ROI A maps image pixels (x, y) to heatmap pixels u = A [x, y, 1], with heatmap cell u
covering normalised crop coordinate (u + offset) / H (`harvest_tasks.heatmaps.tracking.heatmap_affine`).
Crop pixel index i (centres at integers) has normalised coordinate (i + 0.5) / S, so

    i = (S / H) (u + offset) - 0.5,     image -> crop:  M = (S / H) A, translation + (S / H) offset - 0.5.

A *context* crop is a larger square (``context`` crop sides) at the same pixel density, centred on
the crop, so augmentation (rotation, zoom-out) samples real image content rather than a border.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

__all__ = [
    "crop_affine", "crop_to_heatmap", "heatmap_to_crop", "context_size", "warp", "read_context_crops",
]


def crop_affine(heatmap_roi: np.ndarray, input_size: int, heatmap_size: int, heatmap_offset: float) -> np.ndarray:
    """(..., 2, 3) image -> crop pixel-index affines from image -> heatmap ROIs (..., 2, 3)."""
    k = input_size / heatmap_size
    m = k * np.asarray(heatmap_roi, np.float64)
    m[..., 2] += k * heatmap_offset - 0.5
    return m


def crop_to_heatmap(points: np.ndarray, input_size: int, heatmap_size: int, heatmap_offset: float) -> np.ndarray:
    """Crop pixel indices (..., 2) -> heatmap pixel coordinates (..., 2)."""
    return (np.asarray(points, np.float64) + 0.5) * (heatmap_size / input_size) - heatmap_offset


def heatmap_to_crop(points: np.ndarray, input_size: int, heatmap_size: int, heatmap_offset: float) -> np.ndarray:
    return (np.asarray(points, np.float64) + heatmap_offset) * (input_size / heatmap_size) - 0.5


def context_size(input_size: int, context: float) -> int:
    """Side of the context crop: `context` crop sides, rounded so that it is centred exactly."""
    extra = int(round(input_size * (context - 1.0) / 2.0))
    return input_size + 2 * extra


def warp(image: np.ndarray, image_to_out: np.ndarray, size: int) -> np.ndarray:
    """Bilinear (size, size) sample of `image` through an image -> output affine (border replicated)."""
    return cv2.warpAffine(image, np.asarray(image_to_out, np.float64), (size, size), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE)


def read_context_crops(sources: Sequence, frames: Sequence[int], crop_affines: np.ndarray, input_size: int,
                       context: float = 2.0, batch_frames: int = 8, progress=None) -> np.ndarray:
    """RGB context crops (F, C, Sc, Sc, 3) uint8 of session `frames` from one frame source per camera.

    crop_affines (F, C, 2, 3): image -> crop index affines; the context crop of a view is centred on
    its crop, Sc = `context_size(input_size, context)`, so context index = crop index + (Sc - S) / 2.
    """
    frames = [int(f) for f in frames]
    size = context_size(input_size, context)
    shift = (size - input_size) / 2.0
    out = np.empty((len(frames), len(sources), size, size, 3), np.uint8)
    for start in range(0, len(frames), batch_frames):
        block = frames[start:start + batch_frames]
        for c, source in enumerate(sources):
            images = source.read(block, channels="bgr")
            for n, image in enumerate(images):
                m = crop_affines[start + n, c].copy()
                m[:, 2] += shift
                crop = warp(image, m, size)
                out[start + n, c] = cv2.cvtColor(crop, cv2.COLOR_BGR2RGB)
        if progress is not None:
            progress(min(start + batch_frames, len(frames)), len(frames))
    return out

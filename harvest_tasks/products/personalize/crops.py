"""Context crops of the views the 2D model saw, rebuilt from the image -> crop affines of the
stored ROIs (`harvest_tasks.geometry.crops.crop_affine`).

A *context* crop is a larger square (``context`` crop sides) at the same pixel density, centred on
the crop, so augmentation (rotation, zoom-out) samples real image content rather than a border.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from harvest_tasks.geometry.crops import warp

__all__ = ["context_size", "read_context_crops"]


def context_size(input_size: int, context: float) -> int:
    """Side of the context crop: `context` crop sides, rounded so that it is centred exactly."""
    extra = int(round(input_size * (context - 1.0) / 2.0))
    return input_size + 2 * extra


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

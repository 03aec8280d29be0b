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
    """RGB context crops (F, C, ..., Sc, Sc, 3) uint8 of session `frames` from one frame source per camera.

    crop_affines (F, C, ..., 2, 3): image -> crop index affines, any number of crops per view (one
    per person); the context crop is centred on its crop, Sc = `context_size(input_size, context)`,
    so context index = crop index + (Sc - S) / 2. A NaN affine (the person is not in that view)
    leaves its crop 0, and a view none of whose affines is finite is not read.
    """
    frames = [int(f) for f in frames]
    crop_affines = np.asarray(crop_affines, np.float64)
    size = context_size(input_size, context)
    shift = (size - input_size) / 2.0
    per_view = crop_affines.shape[2:-2]
    finite = np.isfinite(crop_affines).all((-1, -2))  # (F, C, ...)
    out = np.zeros((len(frames), len(sources), *per_view, size, size, 3), np.uint8)
    for start in range(0, len(frames), batch_frames):
        stop = min(start + batch_frames, len(frames))
        for c, source in enumerate(sources):
            wanted = [n for n in range(start, stop) if finite[n, c].any()]
            for n, image in zip(wanted, source.read([frames[n] for n in wanted], channels="bgr")):
                for index in np.ndindex(per_view):
                    if not finite[(n, c, *index)]:
                        continue
                    m = crop_affines[(n, c, *index)].copy()
                    m[:, 2] += shift
                    out[(n, c, *index)] = cv2.cvtColor(warp(image, m, size), cv2.COLOR_BGR2RGB)
        if progress is not None:
            progress(stop, len(frames))
    return out

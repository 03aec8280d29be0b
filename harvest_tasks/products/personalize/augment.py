"""Augmentation (docs/method.md, Personalisation): rotation +-30 degrees, scale +-0.25, left-right
flip with the skeleton's joint swap. Every transform is one affine of crop pixel indices, applied to
the image (sampled out of the sample's context crop) and to the joint coordinates alike."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from harvest_tasks.geometry.crops import warp

__all__ = ["augmentation_affine", "augment_sample"]


def augmentation_affine(input_size: int, rotation_deg: float = 0.0, scale: float = 1.0, flip: bool = False) -> np.ndarray:
    """(2, 3) crop index -> augmented crop index: rotate by `rotation_deg` and scale by `scale` about
    the crop centre, then mirror left-right when `flip`."""
    centre = (input_size - 1) / 2.0
    a = math.radians(rotation_deg)
    c, s = math.cos(a) * scale, math.sin(a) * scale
    linear = np.array([[c, -s], [s, c]])
    if flip:
        linear = np.array([[-1.0, 0.0], [0.0, 1.0]]) @ linear
    offset = np.array([centre, centre]) - linear @ np.array([centre, centre])
    return np.hstack([linear, offset[:, None]])


def augment_sample(context_image: np.ndarray, input_size: int, points: np.ndarray, weight: np.ndarray,
                   affine: np.ndarray, flip: bool, flip_permutation: Sequence[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One augmented crop (S, S, 3), its joints (J, 2) in augmented crop indices and their weights
    (J,) (a copy, of the dtype given: a bool mask or float weights), permuted with the joints.

    context_image: the sample's context crop (Sc, Sc, 3), centred on the crop (context index = crop
    index + (Sc - S) / 2). points: (J, 2) crop indices. `affine` from `augmentation_affine`; `flip`
    says whether it mirrors, in which case channel j takes joint flip_permutation[j] (left <-> right).
    """
    shift = (context_image.shape[0] - input_size) / 2.0
    # augmented index a = T (ctx - shift)  =>  image -> output affine on context indices
    context_to_out = affine.copy()
    context_to_out[:, 2] -= affine[:, :2] @ np.array([shift, shift])
    image = warp(context_image, context_to_out, input_size)
    moved = np.asarray(points, np.float64) @ affine[:, :2].T + affine[:, 2]
    weight = np.array(weight)
    if flip:
        perm = np.asarray(flip_permutation)
        moved, weight = moved[perm], weight[perm]
    return image, moved, weight


def draw_augmentation(rng, rotation_deg: float, scale: float, flip: bool) -> tuple[float, float, bool]:
    """(angle in degrees, scale factor, flip) drawn uniformly; the identity when `rng` is None."""
    if rng is None:
        return 0.0, 1.0, False
    return (float(rng.uniform(-rotation_deg, rotation_deg)), float(rng.uniform(1.0 - scale, 1.0 + scale)),
            bool(flip and rng.random() < 0.5))

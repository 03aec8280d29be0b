"""Square crops of an image: the ROI, where to place one (around image points, or the whole image),
the affines between image, crop and heatmap pixels, the crop.

Pixel indices follow OpenCV (pixel i covers the continuous coordinates i .. i + 1, its centre is
i + 0.5). A `Roi` is a square of `side` image pixels centred on (x_center, y_center) (continuous
coordinates), turned by `rotation` radians. Normalised crop coordinate n in [0, 1]^2 is the image
point centre + side R(rotation) (n - 0.5); in an S x S crop, crop pixel index i has n = (i + 0.5) / S;
in an H x H heatmap with offset o, heatmap pixel u has n = (u + o) / H. Hence

    crop index -> image index:     x = centre + (side / S) R (i + 0.5 - S / 2) - 0.5
    image index -> heatmap pixel:  u = (H / side) R^T (x + 0.5 - centre) + H / 2 - o
    heatmap pixel -> crop index:   i = (S / H) (u + o) - 0.5

A stored ROI of the 2D model is the (2, 3) image -> heatmap affine; `crop_affine` turns it back into
the image -> crop affine of the crop the model saw.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch

__all__ = [
    "Roi", "roi_from_points", "image_roi", "heatmap_affine", "crop_affine", "crop_to_heatmap", "heatmap_to_crop",
    "project_to_image", "warp", "crop_roi", "crop_images",
]

_BORDERS = {"replicate": cv2.BORDER_REPLICATE, "zero": cv2.BORDER_CONSTANT}


@dataclass(frozen=True)
class Roi:
    """Rotated square crop in *image pixels* (centre, side, rotation in radians).

    Same geometry as MediaPipe's ``NormalizedRect`` after ``square_long``.
    """

    x_center: float
    y_center: float
    side: float
    rotation: float = 0.0

    def crop_to_image_matrix(self, size: int) -> np.ndarray:
        """(2, 3) affine from crop pixel indices of a `size` crop to image pixel indices."""
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        k = self.side / size
        lin = np.array([[c * k, -s * k], [s * k, c * k]])
        off = np.array([self.x_center, self.y_center]) - lin @ np.array([size / 2, size / 2]) + lin @ [0.5, 0.5] - 0.5
        return np.hstack([lin, off[:, None]])


def roi_from_points(points: np.ndarray, margin: float, up: tuple[np.ndarray, np.ndarray] | None = None,
                    min_side: float = 32.0) -> Roi | None:
    """Square crop around image points (N, 2) (pixel indices; NaN ignored) with `margin` of the
    box's larger side added on every side. `up` = (lower, upper) image points (e.g. mid-hip,
    mid-shoulder) turns the crop so that lower -> upper points up in the crop. None: no point."""
    points = np.asarray(points, np.float64)
    points = points[np.isfinite(points).all(-1)]
    if len(points) == 0:
        return None
    rotation = 0.0
    if up is not None and np.isfinite(up[0]).all() and np.isfinite(up[1]).all():
        dx, dy = np.asarray(up[1]) - np.asarray(up[0])
        if math.hypot(dx, dy) > 1e-6:
            rotation = math.pi / 2 - math.atan2(-dy, dx)
            rotation -= 2 * math.pi * math.floor((rotation + math.pi) / (2 * math.pi))
    c, s = math.cos(rotation), math.sin(rotation)
    rot = np.array([[c, -s], [s, c]])
    anchor = points.mean(0)
    local = (points - anchor) @ rot  # R^T (p - anchor), as rows
    lo, hi = local.min(0), local.max(0)
    side = max(float((hi - lo).max()) * (1.0 + 2.0 * margin), min_side)
    centre = anchor + rot @ ((lo + hi) / 2)
    return Roi(float(centre[0] + 0.5), float(centre[1] + 0.5), side, float(rotation))


def image_roi(size: tuple[int, int]) -> Roi:
    """The whole (width, height) image, letterboxed into a square."""
    width, height = size
    return Roi(width / 2.0, height / 2.0, float(max(width, height)), 0.0)


def heatmap_affine(roi: Roi, heatmap_size: int, heatmap_offset: float) -> np.ndarray:
    """(2, 3) image pixel index -> heatmap pixel affine of `roi` (the stored ROI of a view)."""
    c, s = math.cos(roi.rotation), math.sin(roi.rotation)
    rt = np.array([[c, s], [-s, c]])  # R^T
    k = heatmap_size / roi.side
    linear = k * rt
    offset = linear @ (np.array([0.5, 0.5]) - np.array([roi.x_center, roi.y_center])) + heatmap_size * 0.5 - heatmap_offset
    return np.hstack([linear, offset[:, None]])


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
    """Heatmap pixel coordinates (..., 2) -> crop pixel indices (..., 2)."""
    return (np.asarray(points, np.float64) + heatmap_offset) * (input_size / heatmap_size) - 0.5


def project_to_image(xy: np.ndarray | torch.Tensor, roi: Roi, size: int) -> np.ndarray:
    """Continuous crop coordinates (..., 2+) of a `size` crop (as the network outputs them) ->
    continuous image coordinates (..., 2)."""
    xy = np.asarray(xy.detach().cpu() if isinstance(xy, torch.Tensor) else xy, dtype=np.float64)
    c, s = math.cos(roi.rotation), math.sin(roi.rotation)
    rel = xy[..., :2] / size - 0.5
    x = (c * rel[..., 0] - s * rel[..., 1]) * roi.side + roi.x_center
    y = (s * rel[..., 0] + c * rel[..., 1]) * roi.side + roi.y_center
    return np.stack([x, y], -1)


def warp(image: np.ndarray, affine: np.ndarray, size: int, *, inverse: bool = False, border: str = "replicate",
         dst: np.ndarray | None = None) -> np.ndarray:
    """Bilinear (size, size) sample of `image` through a (2, 3) affine of pixel indices: image ->
    output, or output -> image when `inverse`. Outside the image the border is replicated, or zero
    (`border="zero"`). Writes into `dst` when given."""
    flags = cv2.INTER_LINEAR | (cv2.WARP_INVERSE_MAP if inverse else 0)
    return cv2.warpAffine(image, np.asarray(affine, np.float64), (size, size), dst=dst, flags=flags,
                          borderMode=_BORDERS[border], borderValue=0)


def crop_roi(image: np.ndarray, roi: Roi, size: int, border: str = "replicate",
             dst: np.ndarray | None = None) -> np.ndarray:
    """The (size, size, ...) crop of `roi` out of an image (bilinear; see `warp` for border and dst)."""
    return warp(image, roi.crop_to_image_matrix(size), size, inverse=True, border=border, dst=dst)


def crop_images(images: Sequence[np.ndarray], rois: Sequence[Roi], input_size: int,
                swap_red_blue: bool = False) -> np.ndarray:
    """Bilinear crops (B, S, S, 3) uint8 of `rois` out of `images` (border replicated);
    `swap_red_blue` turns BGR images into RGB crops (cheaper than converting whole frames)."""
    out = np.empty((len(rois), input_size, input_size, 3), np.uint8)
    for i, (image, roi) in enumerate(zip(images, rois)):
        crop_roi(image, roi, input_size, dst=out[i])
        if swap_red_blue:
            cv2.cvtColor(out[i], cv2.COLOR_BGR2RGB, dst=out[i])
    return out

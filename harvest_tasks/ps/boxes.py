"""Axis-aligned voxel boxes and windows (a box plus the tensor living in it).

Boxes are half-open [lo, hi) per axis in grid index coordinates. The windowed fast path keeps every
belief, message and marginal in such a box instead of on the whole grid.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import NamedTuple

import torch

Triple = tuple[int, int, int]


class Box(NamedTuple):
    lo: Triple
    hi: Triple

    @property
    def shape(self) -> Triple:
        return tuple(max(h - l, 0) for l, h in zip(self.lo, self.hi))  # type: ignore[return-value]

    @property
    def is_empty(self) -> bool:
        return any(h <= l for l, h in zip(self.lo, self.hi))

    @property
    def num_voxels(self) -> int:
        x, y, z = self.shape
        return x * y * z


class Window(NamedTuple):
    """values (A, B, C) placed with values[0, 0, 0] at grid index `origin`."""

    origin: Triple
    values: torch.Tensor

    @property
    def box(self) -> Box:
        return Box(self.origin, tuple(o + n for o, n in zip(self.origin, self.values.shape)))  # type: ignore[arg-type]


def grid_box(grid_shape: Iterable[int]) -> Box:
    shape = tuple(int(n) for n in grid_shape)
    return Box((0, 0, 0), shape)  # type: ignore[arg-type]


def intersect_boxes(*boxes: Box) -> Box:
    lo = tuple(max(b.lo[a] for b in boxes) for a in range(3))
    hi = tuple(min(b.hi[a] for b in boxes) for a in range(3))
    return Box(lo, hi)  # type: ignore[arg-type]


def dilate_box(box: Box, radius: int) -> Box:
    return Box(tuple(l - radius for l in box.lo), tuple(h + radius for h in box.hi))  # type: ignore[arg-type]


def relative_box(box: Box, origin: Triple) -> Box:
    """`box` in coordinates whose [0, 0, 0] is grid index `origin`."""
    return Box(
        tuple(l - o for l, o in zip(box.lo, origin)),  # type: ignore[arg-type]
        tuple(h - o for h, o in zip(box.hi, origin)),  # type: ignore[arg-type]
    )


def crop_window(window: Window, box: Box) -> torch.Tensor:
    """Values of `window` on `box`, which must lie inside window.box. Returns box.shape (a view)."""
    local = relative_box(box, window.origin)
    return window.values[tuple(slice(l, h) for l, h in zip(local.lo, local.hi))]


def support_box_and_peak(values: torch.Tensor, relative_threshold: float) -> tuple[Box, torch.Tensor]:
    """Bounding box (relative to values' [0,0,0]) of voxels >= relative_threshold * max(values),
    and that max (0-dim tensor). values: (A, B, C) non-negative. A threshold <= 0 keeps every
    voxel > 0. Empty box if nothing qualifies (e.g. all zero)."""
    # Per-axis slab maxima: float reductions are much faster than boolean any() over a volume,
    # and a slab holds a voxel above the cut iff its maximum is above it.
    max_xy = values.amax(dim=2)
    projections = (max_xy.amax(dim=1), max_xy.amax(dim=0), values.amax(dim=(0, 1)))
    peak = projections[0].max()
    cut = peak * relative_threshold
    bounds = []
    for projection in projections:
        present = torch.nonzero(projection > 0 if relative_threshold <= 0 else projection >= cut).flatten()
        if present.numel() == 0:
            return Box((0, 0, 0), (0, 0, 0)), peak
        bounds.append((int(present[0]), int(present[-1]) + 1))
    return Box(tuple(b[0] for b in bounds), tuple(b[1] for b in bounds)), peak  # type: ignore[arg-type]


def windows_to_dense(windows: Iterable[Window], grid_shape: Triple) -> torch.Tensor:
    """Stack windows (one per joint) into dense (J, X, Y, Z), zeros outside each window."""
    windows = list(windows)
    dense = windows[0].values.new_zeros((len(windows), *grid_shape))
    for joint, window in enumerate(windows):
        box = window.box
        dense[(joint, *(slice(l, h) for l, h in zip(box.lo, box.hi)))] = window.values
    return dense

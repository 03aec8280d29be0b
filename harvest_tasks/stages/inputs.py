"""Checks of a round's heatmaps and ROIs. The session's own heatmaps.zarr is checked before a
run writes anything (HarvestContext.begin_all), so bad input leaves the store as it was; heatmaps
and ROIs from the 2D model are checked chunk by chunk before they are stored."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
import zarr

from harvest_tasks.errors import HarvestError
from harvest_tasks.store.layout import ChunkPlan, read_array

# An image -> heatmap affine this ill-conditioned maps the image onto (nearly) a line: no point of
# the heatmap can be located in the image. A person crop is a similarity, condition number 1.
MAX_ROI_CONDITION = 1e6
MIN_HEATMAP_SIDE = 2  # bilinear sampling needs two pixel centres per axis
INPUT_HINT = "the session's heatmaps.zarr is damaged: restore it or write it again"


class HeatmapError(HarvestError):
    """Heatmaps that cannot be fused (NaN, negative, wrong shape); names frame, camera and joint."""


def check_heatmap_size(where: str, shape: Sequence[int]) -> None:
    """Refuse heatmaps (..., H, W) of fewer than MIN_HEATMAP_SIDE pixels per side (their dtype is
    checked when the session is loaded)."""
    height, width = shape[-2:]
    if min(height, width) < MIN_HEATMAP_SIDE:
        raise HeatmapError(f"{where}: heatmaps are {height}x{width} pixels, fusion needs at least "
                           f"{MIN_HEATMAP_SIDE}x{MIN_HEATMAP_SIDE}")


def check_heatmap_values(heatmaps: np.ndarray, first_frame: int, camera_names: Sequence[str],
                         joint_names: Sequence[str]) -> None:
    """heatmaps (F, C, J, H, W) of session frames first_frame..: finite and non-negative."""
    bad = ~np.isfinite(heatmaps) | (heatmaps < 0)
    if bad.any():
        f, c, j = np.argwhere(bad)[0][:3]
        raise HeatmapError(f"heatmaps of frame {first_frame + f}, camera {camera_names[c]}, joint {joint_names[j]} "
                           "have NaN, infinite or negative values")


def check_rois(rois: np.ndarray, first_frame: int, camera_names: Sequence[str]) -> None:
    """rois (F, C, 2, 3) image -> heatmap affines of session frames first_frame..: finite and
    invertible (condition number at most MAX_ROI_CONDITION)."""
    finite = np.isfinite(rois).all(axis=(-1, -2))
    condition = np.full(finite.shape, np.inf)
    if finite.any():
        condition[finite] = np.linalg.cond(rois[finite][:, :, :2])
    for bad, problem in ((~finite, "has NaN or infinite values"),
                         (~(condition <= MAX_ROI_CONDITION), "is singular (maps the image onto a line or a point)")):
        if bad.any():
            f, c = np.argwhere(bad)[0]
            raise HeatmapError(f"ROI of frame {first_frame + f}, camera {camera_names[c]} {problem}: "
                               f"{np.array2string(rois[f, c], separator=',').replace(chr(10), '')}")


def check_external_heatmaps(source: zarr.Group, where: str, plan: ChunkPlan, chunks: Iterable[int],
                            cameras: Sequence[int], camera_names: Sequence[str], joints: Sequence[int],
                            joint_names: Sequence[str]) -> None:
    """Every check of a session's own heatmaps and ROIs over the frames of `chunks` of `plan`,
    the channels of `cameras` and `joints` (their indices in the source): type and size first,
    then the values chunk by chunk (an unreadable input chunk is named too)."""
    check_heatmap_size(where, source["heatmaps"].shape)
    for chunk in chunks:
        local = plan.chunk(chunk)
        block, block_rois = read_external_chunk(source, plan, local, cameras, joints)
        check_heatmap_values(block, plan.start + local.start, camera_names, joint_names)
        check_rois(block_rois, plan.start + local.start, camera_names)


def read_external_chunk(source: zarr.Group, plan: ChunkPlan, local: slice, cameras: Sequence[int],
                        joints: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Heatmaps (F, C, J, H, W) and rois (F, C, 2, 3) of the store-local frames `local` of `plan`,
    read from a session's own heatmaps.zarr with its channels `cameras` and `joints` (their
    indices in the source) in the round's order; an unreadable input chunk is a ChunkError."""
    frames = slice(plan.start + local.start, plan.start + local.stop)
    block = read_array(source["heatmaps"], frames, INPUT_HINT)[:, cameras][:, :, joints]
    return block, read_array(source["rois"], frames, INPUT_HINT)[:, cameras]

"""Checks of a round's heatmaps and ROIs. The session's own heatmaps.zarr is checked before a
run writes anything (HarvestContext.begin_all), so bad input leaves the store as it was; heatmaps
and ROIs from the 2D model are checked chunk by chunk before they are stored."""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
import zarr

from storage_schemas.errors import HarvestError
from harvest_tasks.chunk_plan import ChunkPlan
from harvest_tasks.fusion.peaks import ordered_bits
from harvest_tasks.store.reads import read_array

# An image -> heatmap affine this ill-conditioned maps the image onto (nearly) a line: no point of
# the heatmap can be located in the image. A person crop is a similarity, condition number 1.
MAX_ROI_CONDITION = 1e6
MIN_HEATMAP_SIDE = 2  # bilinear sampling needs two pixel centres per axis
# A confident heatmap peak (at least this share of the block's largest value) that its ROI maps
# farther outside the image than this share of the image's side: the ROI was made for heatmaps of
# another size. A crop at the image's border, or a joint it predicts beyond the border, stays within.
CONFIDENT_PEAK = 0.5
PEAK_OUTSIDE_IMAGE = 0.5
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
    if _all_finite_non_negative(heatmaps):
        return
    bad = ~np.isfinite(heatmaps) | (heatmaps < 0)
    if bad.any():
        f, c, j = np.argwhere(bad)[0][:3]
        raise HeatmapError(f"heatmaps of frame {first_frame + f}, camera {camera_names[c]}, joint {joint_names[j]} "
                           "have NaN, infinite or negative values")


# A float16 or float32 is finite and not negative when its bits, read as an unsigned integer, are at
# most those of the largest finite float, or are those of -0.0 (the sign bit alone).
_LARGEST_FINITE_BITS = {np.dtype(np.float16): (np.uint16, 0x7BFF, 0x8000),
                        np.dtype(np.float32): (np.uint32, 0x7F7FFFFF, 0x80000000)}


def _all_finite_non_negative(heatmaps: np.ndarray) -> bool:
    """Whether every value is finite and >= 0, from the floats' bits where they are float16 or
    float32: one integer maximum, not a float comparison per value (float16 has none in hardware,
    and a session's maps are gigabytes of it)."""
    bits = _LARGEST_FINITE_BITS.get(heatmaps.dtype)
    if bits is None or not heatmaps.size:
        return bool(np.isfinite(heatmaps).all() and (heatmaps >= 0).all())
    unsigned, largest, negative_zero = bits
    view = np.ascontiguousarray(heatmaps).view(unsigned)
    return int(view.max()) <= largest or bool(((view <= largest) | (view == negative_zero)).all())


def non_negative_argmax(values: np.ndarray) -> np.ndarray:
    """values (..., N) all >= 0 (checked: check_heatmap_values) -> (...,) the index of each row's
    maximum, its first where tied, as `argmax` gives it. float16 and float32 rows are compared as
    their bits read as signed integers, which order like the floats for non-negative values (-0.0
    reads as the smallest, and only ties with +0.0 at a row's maximum of zero: `ordered_bits`)."""
    bits = ordered_bits(values)
    return values.argmax(-1) if bits is None else bits.argmax(-1)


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
                            joint_names: Sequence[str], image_sizes: Sequence[tuple[int, int]]) -> None:
    """Every check of a session's own heatmaps and ROIs over the frames of `chunks` of `plan`,
    the channels of `cameras` and `joints` (their indices in the source): type and size first,
    then the values chunk by chunk (an unreadable input chunk is named too), then whether the ROIs
    fit heatmaps of this size (the calibration's `image_sizes`, (width, height) per camera)."""
    check_heatmap_size(where, source["heatmaps"].shape)
    for chunk in chunks:
        local = plan.chunk(chunk)
        block, block_rois = read_external_chunk(source, plan, local, cameras, joints)
        check_heatmap_values(block, plan.start + local.start, camera_names, joint_names)
        check_rois(block_rois, plan.start + local.start, camera_names)
        check_rois_fit_heatmaps(block, block_rois, image_sizes, plan.start + local.start, camera_names, joint_names)


def check_rois_fit_heatmaps(heatmaps: np.ndarray, rois: np.ndarray, image_sizes: Sequence[tuple[int, int]],
                            first_frame: int, camera_names: Sequence[str], joint_names: Sequence[str]) -> None:
    """heatmaps (F, C, J, H, W) and their rois (F, C, 2, 3) of session frames first_frame.., each
    camera's image (width, height): every confident peak maps back into (or near) its image."""
    num_frames, num_cameras, num_joints, height, width = heatmaps.shape
    flat = heatmaps.reshape(num_frames, num_cameras, num_joints, -1)
    best = non_negative_argmax(flat)
    value = np.take_along_axis(flat, best[..., None], -1)[..., 0].astype(np.float64)
    confident = value >= CONFIDENT_PEAK * value.max() if value.size and value.max() > 0 else np.zeros_like(value, bool)
    cells = np.stack([best % width, best // width, np.ones_like(best)], -1).astype(np.float64)  # (F, C, J, 3)
    square = np.concatenate([rois, np.broadcast_to([0.0, 0.0, 1.0], (*rois.shape[:2], 1, 3))], axis=-2)
    pixels = np.einsum("fcij,fckj->fcki", np.linalg.inv(square)[..., :2, :], cells)  # (F, C, J, 2)
    sizes = np.asarray(image_sizes, np.float64)[None, :, None]  # (1, C, 1, 2)
    outside = confident & ((pixels < -PEAK_OUTSIDE_IMAGE * sizes) | (pixels > (1 + PEAK_OUTSIDE_IMAGE) * sizes)).any(-1)
    if outside.any():
        f, c, j = np.argwhere(outside)[0]
        x, y = pixels[f, c, j]
        raise HeatmapError(
            f"heatmaps of frame {first_frame + f}, camera {camera_names[c]}: the {height}x{width} heatmaps and "
            f"their ROI disagree: the peak of joint {joint_names[j]} maps to image pixel ({x:.0f}, {y:.0f}), "
            f"far outside the {int(sizes[0, c, 0, 0])}x{int(sizes[0, c, 0, 1])} image: are the rois made for "
            "heatmaps of another size?")


def read_external_chunk(source: zarr.Group, plan: ChunkPlan, local: slice, cameras: Sequence[int],
                        joints: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Heatmaps (F, C, J, H, W) and rois (F, C, 2, 3) of the store-local frames `local` of `plan`,
    read from a session's own heatmaps.zarr with its channels `cameras` and `joints` (their
    indices in the source) in the round's order; an unreadable input chunk is a ChunkError."""
    frames = slice(plan.start + local.start, plan.start + local.stop)
    block = read_array(source["heatmaps"], frames, INPUT_HINT)
    rois = read_array(source["rois"], frames, INPUT_HINT)
    # The source's own order (the usual case) needs no copy of the block: a fancy index would make two.
    if list(cameras) != list(range(block.shape[1])):
        block, rois = block[:, cameras], rois[:, cameras]
    if list(joints) != list(range(block.shape[2])):
        block = block[:, :, joints]
    return block, rois

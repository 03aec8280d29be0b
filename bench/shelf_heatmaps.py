"""The Shelf candidates as a bottom-up detector without part affinity fields would give them:
full-frame heatmaps, one map per coco17 joint holding every candidate of that joint in the view.

Each candidate is a Gaussian of `sigma` heatmap cells with its OpenPose score as amplitude, on a
square map of one cell per `stride` image pixels of the longer side (the image letterboxed, as
docs/formats.md's full-frame convention), the maps holding the maximum over candidates. The store
is written a block of frames at a time, so the 2.6-3.4 GB of float16 maps never sit in memory.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr

from bench.shelf_data import ShelfData
from harvest_tasks.session.keypoints import KEYPOINT_LAYOUTS, render_keypoint_heatmaps
from harvest_tasks.synthetic.multiperson import full_frame_roi
from storage_schemas.skeleton import load_skeleton

STRIDE = 4  # image pixels per heatmap cell, as OpenPose's and most bottom-up models' output
SIGMA = 1.5  # heatmap cells
BLOCK_FRAMES = 16


def candidate_rows(joints: tuple[np.ndarray, ...], layout_joints: list[int]) -> np.ndarray:
    """(N, J, 3) the candidates of the joints `layout_joints` (indices into `joints`, one (n, 3)
    array per BODY_25 joint) packed row by row, NaN past each joint's own count: render_keypoint_heatmaps
    draws each joint's map on its own, so the rows need not be people."""
    most = max((len(joints[j]) for j in layout_joints), default=0)
    rows = np.full((max(most, 1), len(layout_joints), 3), np.nan)
    for column, joint in enumerate(layout_joints):
        rows[:len(joints[joint]), column] = joints[joint]
    return rows


def write_shelf_heatmaps(shelf: ShelfData, path: str | Path, stride: int = STRIDE, sigma: float = SIGMA,
                         num_frames: int | None = None) -> Path:
    """A session's heatmaps.zarr (docs/formats.md, Heatmap convention) of the Shelf candidates of
    the first `num_frames` frames (all by default)."""
    skeleton = load_skeleton("coco17")
    body25 = list(KEYPOINT_LAYOUTS["body_25"])
    layout_joints = [body25.index(name) for name in skeleton.joint_names]
    names = shelf.cameras.names
    size = -(-max(max(camera.size) for camera in shelf.cameras) // stride)
    rois = np.stack([full_frame_roi(camera.size, size) for camera in shelf.cameras])
    num_frames = len(shelf.groundtruth) if num_frames is None else min(num_frames, len(shelf.groundtruth))
    group = zarr.open_group(str(path), mode="w")
    heatmaps = group.create_array("heatmaps", shape=(num_frames, len(names), len(layout_joints), size, size),
                                  dtype=np.float16, chunks=(BLOCK_FRAMES, 1, len(layout_joints), size, size),
                                  fill_value=0)
    group.create_array("rois", data=np.broadcast_to(rois, (num_frames, *rois.shape)).astype(np.float64))
    for start in range(0, num_frames, BLOCK_FRAMES):
        frames = range(start, min(start + BLOCK_FRAMES, num_frames))
        block = np.zeros((len(frames), len(names), len(layout_joints), size, size), np.float16)
        for i, frame in enumerate(frames):
            for c, name in enumerate(names):
                rows = candidate_rows(shelf.candidates[name][frame].joints, layout_joints)
                block[i, c] = render_keypoint_heatmaps(rows, rois[c], size, sigma)
        heatmaps[frames.start:frames.stop] = block
    group.attrs.update({"joint_names": list(skeleton.joint_names), "camera_names": list(names)})
    return Path(path)

"""Changes to the 2D evidence of a synthetic session of several people (`multiperson.py`), to test
who is who through the cameras: a camera that delivers nothing for a while, and a tiny nudge of
every keypoint or of every heatmap logit, which must leave the ids as they were.

    session = make_multiperson_session(path, num_frames=120, cameras=4)
    session = blank_camera(session, camera=1, frames=range(40, 80))      # its JSON files: nobody
    nudged = nudged_keypoints(load_session(session.path).keypoints, 2e-4, rng)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import zarr
from scipy.special import expit, logit

from harvest_tasks.session.keypoints import write_pose_folders
from harvest_tasks.synthetic.multiperson import MultiPersonSession
from harvest_tasks.synthetic.scenes import write_heatmap_store


def blank_camera(session: MultiPersonSession, camera: int, frames: range) -> MultiPersonSession:
    """The written session with camera `camera` delivering nothing in `frames`: its keypoint JSON
    files of those frames hold no person ("keypoints" form), or its heatmaps are zero there
    ("heatmaps" form). -> the session with `visible` (F, C, P) false there."""
    if session.form == "keypoints":
        nobody = [[np.zeros((0, 0, 3))] for _ in frames]
        write_pose_folders(session.path / "pose", nobody, [session.rig.names[camera]], first_frame=frames.start)
    else:
        maps = zarr.open_group(str(session.path / "heatmaps.zarr"), mode="r+")["heatmaps"]
        maps[frames.start:frames.stop, camera] = 0
    visible = session.visible.copy()
    visible[frames.start:frames.stop, camera] = False
    return dataclasses.replace(session, visible=visible)


def nudged_keypoints(keypoints: np.ndarray, amount: float, rng: np.random.Generator) -> np.ndarray:
    """Every 2D keypoint of keypoints (..., 3) (x, y image px, score; NaN rows stay NaN) nudged:
    x and y by up to `amount` pixels, the score by up to `amount` of itself (so a joint not found,
    score 0, stays not found), each uniformly and independently. -> the same shape and dtype."""
    values = np.asarray(keypoints, dtype=np.float64)
    change = rng.uniform(-amount, amount, values.shape)
    nudged = np.concatenate([values[..., :2] + change[..., :2], values[..., 2:] * (1.0 + change[..., 2:])], axis=-1)
    return nudged.astype(np.asarray(keypoints).dtype)


def nudged_logits(heatmaps: np.ndarray, amount: float, rng: np.random.Generator) -> np.ndarray:
    """heatmaps (...) of scores in [0, 1], read as the sigmoid of a network's logits (docs/formats.md,
    Heatmap convention), with every logit nudged by up to `amount`, uniformly and independently:
    sigmoid(logit(h) + u). 0 and 1 (logits of -inf and inf) stay as they are. -> float32."""
    values = np.asarray(heatmaps, dtype=np.float64)
    with np.errstate(divide="ignore"):
        return expit(logit(values) + rng.uniform(-amount, amount, values.shape)).astype(np.float32)


def rewrite_heatmaps(session: MultiPersonSession, change: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
    """The session's heatmaps.zarr written again as float32 (float16, as written, holds no change
    under about 5e-4 of a score near 1), every map `change`d: (F, C, J, H, W) float64 -> the same
    shape; None: unchanged."""
    group = zarr.open_group(str(session.path / "heatmaps.zarr"), mode="r")
    heatmaps, rois = group["heatmaps"][:].astype(np.float64), group["rois"][:]
    heatmaps = (heatmaps if change is None else change(heatmaps)).astype(np.float32)
    write_heatmap_store(session.path / "heatmaps.zarr", heatmaps, rois, list(group.attrs["joint_names"]),
                        list(group.attrs["camera_names"]))

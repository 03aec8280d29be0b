"""Where each identity's joints are predicted in a frame from its own path in the frames around it,
for the temporal prior of its PS (harvest_tasks/fusion/temporal_prior.py).

The prediction of frame t is the median, over d = 1..frames_each_side with both t - d and t + d
known, of the midpoint of the joint's triangulated positions there: exact for motion at a
constant velocity, and robust to a wrong triangulation in a minority of the pairs. Frame t's own
evidence is never used (the PS counts it once, in its unaries), nor is any frame's PS result: the
PS of each frame stays independent of every other frame's, so chunks still run in parallel and a
resumed run solves exactly what an uninterrupted one does.
"""

from __future__ import annotations

import numpy as np


def predicted_joints(triangulated: np.ndarray, frames_each_side: int) -> np.ndarray:
    """triangulated (F, P, J, 3) world, NaN where unknown (the person axis the identities) ->
    (F, P, J, 3), NaN where no frame pair around t knows the joint."""
    triangulated = np.asarray(triangulated, dtype=np.float64)
    num_frames = len(triangulated)
    midpoints = np.full((frames_each_side, *triangulated.shape), np.nan)
    for d in range(1, frames_each_side + 1):
        if 2 * d < num_frames:
            midpoints[d - 1, d:num_frames - d] = (triangulated[:num_frames - 2 * d] + triangulated[2 * d:]) / 2
    known = np.isfinite(midpoints).all(-1)  # (D, F, P, J)
    out = np.full(triangulated.shape, np.nan)
    anywhere = known.any(0)
    if anywhere.any():
        with np.errstate(invalid="ignore"):
            median = np.nanmedian(np.where(known[..., None], midpoints, np.nan)[:, anywhere], axis=0)
        out[anywhere] = median
    return out


def predicted_frames(triangulated: np.ndarray, first: int, frames: np.ndarray, frames_each_side: int) -> np.ndarray:
    """predicted_joints at `frames` (store-local indices) from `triangulated` (F', P, J, 3), the
    rows of frames first..first + F' - 1, which must reach frames_each_side beyond them (or the
    round's edge): (len(frames), P, J, 3)."""
    return predicted_joints(triangulated, frames_each_side)[np.asarray(frames) - first]

"""Confident tracklets: the 3D people of consecutive frames chained where the chaining is sure.

Each frame, every tracklet seen in the frame before predicts its pose (its last pose moved by its
end velocity) and the frame's detections are assigned to those predictions by the Hungarian
algorithm on the mean joint distance, gated at `gate_distance`. An assignment stands only where it
is unambiguous: no other detection near the tracklet, and no other tracklet near the detection,
within `ambiguity_margin` of its distance. Otherwise the tracklet ends there rather than guess, and
the detection starts a tracklet of its own. A frame without the person ends its tracklet too:
gaps, crossings and ambiguities are for the linking over the whole session (`linking.py`), which
sees both sides of them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from harvest_tasks.identity.poses import mean_shift, pose_distances
from storage_schemas.configs import TrackingConfig

UNASSIGNABLE = 1e6  # the Hungarian cost of a pair beyond the gate


@dataclass(frozen=True)
class Tracklet:
    """One person's detections in consecutive frames start .. start + len(detections) - 1."""

    start: int
    detections: np.ndarray  # (L,) int: the detection of each frame, an index into that frame's poses
    poses: np.ndarray  # (L, J, 3)

    @property
    def last(self) -> int:
        return self.start + len(self.detections) - 1

    @property
    def length(self) -> int:
        return len(self.detections)


def end_velocity(poses: np.ndarray, frames: int) -> np.ndarray:
    """(3,) world units per frame: the mean move of the joints over the last `frames` frames of
    poses (L, J, 3), 0 for a single pose or where they share no joint."""
    span = min(frames, len(poses) - 1)
    if span < 1:
        return np.zeros(3)
    shift = mean_shift(poses[-1 - span], poses[-1]) / span
    return np.where(np.isfinite(shift), shift, 0.0)


def start_velocity(poses: np.ndarray, frames: int) -> np.ndarray:
    """(3,) world units per frame, as `end_velocity` over the first `frames` frames."""
    return end_velocity(poses[::-1], frames) * -1.0


def unambiguous(cost: np.ndarray, row: int, column: int, margin: float) -> bool:
    """Whether pair (row, column) of cost (A, D) is clear of every rival by `margin`: every other
    detection of the row and every other tracklet of the column costs at least margin more."""
    rivals = np.concatenate([np.delete(cost[row], column), np.delete(cost[:, column], row)])
    return bool(np.all(rivals >= cost[row, column] + margin))


def build_tracklets(frames: Sequence[np.ndarray], usable: Sequence[np.ndarray] | None = None,
                    config: TrackingConfig = TrackingConfig()) -> tuple[list[Tracklet], int]:
    """The tracklets of frames (per frame, the 3D people found as (P_f, J, 3), NaN where a joint
    is unknown); usable (per frame, (P_f,) bool: default all) leaves detections out (a double
    merged into another). -> the tracklets in order of their start (then of their detection), and
    how many tracklets ended on an ambiguity."""
    finished: list[Tracklet] = []
    active: list[tuple[int, list[int], list[np.ndarray]]] = []  # (start, detections, poses)
    ambiguity_ends = 0
    for frame, poses in enumerate(frames):
        poses = np.asarray(poses, dtype=np.float64)
        keep = np.ones(len(poses), bool) if usable is None else np.asarray(usable[frame], bool)
        candidates = np.flatnonzero(keep)
        continued: dict[int, int] = {}  # active index -> detection
        if active and len(candidates):
            predicted = np.stack([track_poses[-1] + end_velocity(np.stack(track_poses[-1 - config.velocity_frames:]),
                                                                 config.velocity_frames)
                                  for _, _, track_poses in active])
            cost = pose_distances(predicted, poses[candidates])
            rows, columns = linear_sum_assignment(np.where(cost < config.gate_distance, cost, UNASSIGNABLE))
            for row, column in zip(rows, columns):
                if cost[row, column] >= config.gate_distance:
                    continue
                if unambiguous(cost, row, column, config.ambiguity_margin):
                    continued[row] = int(candidates[column])
                else:
                    ambiguity_ends += 1
        next_active = []
        for row, (start, detections, track_poses) in enumerate(active):
            if row in continued:
                detections.append(continued[row])
                track_poses.append(poses[continued[row]])
                next_active.append((start, detections, track_poses))
            else:
                finished.append(Tracklet(start, np.array(detections), np.stack(track_poses)))
        taken = set(continued.values())
        next_active.extend((frame, [int(d)], [poses[d]]) for d in candidates if int(d) not in taken)
        active = next_active
    finished.extend(Tracklet(start, np.array(detections), np.stack(track_poses))
                    for start, detections, track_poses in active)
    finished.sort(key=lambda t: (t.start, int(t.detections[0])))
    return finished, ambiguity_ends

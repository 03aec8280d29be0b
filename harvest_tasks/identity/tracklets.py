"""Confident tracklets: the 3D people of consecutive frames chained where the chaining is sure.

Each frame, every tracklet seen in the frame before predicts its pose (its last pose moved by its
end velocity) and the frame's detections are assigned to those predictions by the Hungarian
algorithm on the mean joint distance, gated at `gate_distance`. An assignment stands only where it
is unambiguous: no other detection near the tracklet, and no other tracklet near the detection,
within `ambiguity_margin` of its distance. Otherwise the tracklet ends there rather than guess, and
the detection starts a tracklet of its own. A frame without the person ends its tracklet too:
gaps, crossings and ambiguities are for the linking over the whole session (`linking.py`), which
sees both sides of them. A missed person is not forgotten at once: for `velocity_horizon_s`,
until a tracklet starts where they were predicted, their ended tracklet stays a rival for the
detections near its prediction, so that no other tracklet goes on with them unopposed.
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


def unambiguous(cost: np.ndarray, row: int, column: int, margin: float,
                claims: np.ndarray | None = None) -> bool:
    """Whether pair (row, column) of cost (A, D) is clear of every rival by `margin`: every other
    detection of the row, every other tracklet of the column and every claim (M, D) on the column
    (the missed tracklets', `build_tracklets`) costs at least margin more."""
    rivals = [np.delete(cost[row], column), np.delete(cost[:, column], row)]
    if claims is not None:
        rivals.append(claims[:, column])
    return bool(np.all(np.concatenate(rivals) >= cost[row, column] + margin))


def predicted_pose(poses: Sequence[np.ndarray], frames_ahead: int,
                   config: TrackingConfig = TrackingConfig()) -> np.ndarray:
    """(J, 3) a tracklet's pose `frames_ahead` frames after its last of poses (L of (J, 3)): the
    last moved by its end velocity."""
    recent = np.stack(poses[-1 - config.velocity_frames:])
    return recent[-1] + frames_ahead * end_velocity(recent, config.velocity_frames)


def found_again(distances: np.ndarray, starting: np.ndarray, gate: float) -> np.ndarray:
    """(M,) bool: whether each of M tracklets' nearest detection, distances (M, D) to a frame's
    detections, is within `gate` and starts a tracklet of its own, starting (D,) bool."""
    if not distances.size:
        return np.zeros(len(distances), bool)
    nearest = distances.argmin(1)
    return (distances[np.arange(len(distances)), nearest] < gate) & starting[nearest]


def build_tracklets(frames: Sequence[np.ndarray], usable: Sequence[np.ndarray] | None = None,
                    config: TrackingConfig = TrackingConfig(), fps: float | None = None) -> tuple[list[Tracklet], int]:
    """The tracklets of frames (per frame, the 3D people found as (P_f, J, 3), NaN where a joint
    is unknown); usable (per frame, (P_f,) bool: default all) leaves detections out (a double
    merged into another); fps: the session's frames per second (None: `config.assumed_fps`). ->
    the tracklets in order of their start (then of their detection), and how many tracklets ended
    on an ambiguity.

    A person missed in a frame is still near where their tracklet predicts them: for
    `velocity_horizon_s` after the miss, until a new tracklet starts at the detection nearest that
    prediction (the person found again), the missed tracklet claims the detections near it, as a
    rival of every other tracklet's match. Otherwise, where two people cross and each is missed in
    turn, the tracklet of the one missed second goes on with the other, whom nothing else claims."""
    horizon = config.velocity_horizon_s * (fps or config.assumed_fps)
    finished: list[Tracklet] = []
    active: list[tuple[int, list[int], list[np.ndarray]]] = []  # (start, detections, poses)
    missed: list[tuple[int, list[np.ndarray]]] = []  # (last frame, poses) of the tracklets ended on a miss
    ambiguity_ends = 0
    for frame, poses in enumerate(frames):
        poses = np.asarray(poses, dtype=np.float64)
        keep = np.ones(len(poses), bool) if usable is None else np.asarray(usable[frame], bool)
        candidates = np.flatnonzero(keep)
        missed = [(last, track_poses) for last, track_poses in missed if frame - last <= horizon]
        claims = np.zeros((len(missed), len(candidates)))  # (M, D)
        if missed and len(candidates):
            claims = pose_distances(np.stack([predicted_pose(track_poses, frame - last, config)
                                              for last, track_poses in missed]), poses[candidates])
        continued: dict[int, int] = {}  # active index -> detection
        refused: set[int] = set()  # active indices that ended on an ambiguity
        if active and len(candidates):
            predicted = np.stack([predicted_pose(track_poses, 1, config) for _, _, track_poses in active])
            cost = pose_distances(predicted, poses[candidates])
            rows, columns = linear_sum_assignment(np.where(cost < config.gate_distance, cost, UNASSIGNABLE))
            for row, column in zip(rows, columns):
                if cost[row, column] >= config.gate_distance:
                    continue
                if unambiguous(cost, row, column, config.ambiguity_margin, claims):
                    continued[row] = int(candidates[column])
                else:
                    refused.add(int(row))
                    ambiguity_ends += 1
        next_active = []
        taken = set(continued.values())
        starting = np.array([int(d) not in taken for d in candidates], bool)  # (D,) over candidates
        missed = [m for m, again in zip(missed, found_again(claims, starting, config.gate_distance)) if not again]
        for row, (start, detections, track_poses) in enumerate(active):
            if row in continued:
                detections.append(continued[row])
                track_poses.append(poses[continued[row]])
                next_active.append((start, detections, track_poses))
            else:
                finished.append(Tracklet(start, np.array(detections), np.stack(track_poses)))
                if row not in refused:
                    missed.append((frame - 1, track_poses))
        next_active.extend((frame, [int(d)], [poses[d]]) for d in candidates[starting])
        active = next_active
    finished.extend(Tracklet(start, np.array(detections), np.stack(track_poses))
                    for start, detections, track_poses in active)
    finished.sort(key=lambda t: (t.start, int(t.detections[0])))
    return finished, ambiguity_ends

"""Identities over time: the 3D people of each frame linked into tracks.

Each frame, every live track predicts its pose (its last pose moved by its last velocity over the
frames since), and detections are assigned to tracks by the Hungarian algorithm on the mean joint
distance to the prediction, gated at `gate_distance`. A detection no track takes starts a track
(a birth); a track missing for more than `max_gap` frames ends and never comes back. The distance is
over all the joints two poses share, not the roots alone, and the prediction carries each person on
along its own path, so two people passing close keep their ids.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from harvest_tasks.multiperson.association import pose_distances
from storage_schemas.configs import TrackingConfig


@dataclass(frozen=True)
class TrackSummary:
    """One row of the persons table."""

    id: int
    first: int  # first frame present
    last: int  # last frame present
    frames: int  # frames present
    joints_seen: int  # known joints summed over its frames: how complete the track is


@dataclass(frozen=True)
class Tracks:
    ids: tuple[np.ndarray, ...]  # per frame, (P_f,) int: the person id of each detection, -1 if dropped
    persons: tuple[TrackSummary, ...]  # by id


@dataclass
class _Track:
    id: int
    pose: np.ndarray  # (J, 3) last pose seen
    frame: int  # frame of that pose
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))  # world units per frame

    def predicted(self, frame: int) -> np.ndarray:
        return self.pose + self.velocity * (frame - self.frame)

    def update(self, pose: np.ndarray, frame: int) -> None:
        shift = _mean_shift(self.pose, pose)
        if shift is not None:
            self.velocity = shift / (frame - self.frame)
        self.pose, self.frame = pose, frame


def _mean_shift(before: np.ndarray, after: np.ndarray) -> np.ndarray | None:
    """(3,) mean displacement over the joints both (J, 3) poses know, None when they share none."""
    common = np.isfinite(before).all(-1) & np.isfinite(after).all(-1)
    return (after[common] - before[common]).mean(0) if common.any() else None


def _as_poses(detections) -> np.ndarray:
    poses = np.asarray(detections, dtype=np.float64)
    return poses if poses.size else poses.reshape(0, 0, 3)


def track_people(frames: Sequence[np.ndarray], config: TrackingConfig = TrackingConfig()) -> Tracks:
    """Person ids for the detections of every frame.

    frames: per frame, the 3D people found as a (P_f, J, 3) array (or a list of (J, 3)), NaN where
    a joint is unknown -> Tracks: an id per detection and the persons table, ids from 0 in order
    of birth.
    """
    live: list[_Track] = []
    ids: list[np.ndarray] = []
    first: dict[int, int] = {}
    last: dict[int, int] = {}
    present: dict[int, int] = {}
    seen: dict[int, int] = {}
    for frame, detections in enumerate(frames):
        poses = _as_poses(detections)
        live = [track for track in live if frame - track.frame <= config.max_gap + 1]
        frame_ids = np.full(len(poses), -1, dtype=np.int64)
        if live and len(poses):
            cost = pose_distances(np.stack([track.predicted(frame) for track in live]), poses)
            gated = np.where(cost < config.gate_distance, cost, 1e6)
            for t, d in zip(*linear_sum_assignment(gated)):
                if cost[t, d] < config.gate_distance:
                    live[t].update(poses[d], frame)
                    frame_ids[d] = live[t].id
        for d in np.flatnonzero(frame_ids < 0):
            track = _Track(len(first), poses[d], frame)
            live.append(track)
            frame_ids[d] = track.id
            first[track.id] = frame
        for d, person in enumerate(frame_ids):
            last[person] = frame
            present[person] = present.get(person, 0) + 1
            seen[person] = seen.get(person, 0) + int(np.isfinite(poses[d]).all(-1).sum())
        ids.append(frame_ids)
    persons = tuple(TrackSummary(p, first[p], last[p], present[p], seen[p]) for p in sorted(first))
    return Tracks(tuple(ids), persons)


def keep_longest(tracks: Tracks, count: int) -> Tracks:
    """The `count` tracks present in most frames (then with most joints seen, then the oldest); the
    detections of the others get id -1. Ids are kept as they were."""
    ranked = sorted(tracks.persons, key=lambda p: (-p.frames, -p.joints_seen, p.id))
    kept = {p.id for p in ranked[:max(count, 0)]}
    ids = tuple(np.where(np.isin(frame_ids, list(kept)), frame_ids, -1) for frame_ids in tracks.ids)
    return Tracks(ids, tuple(p for p in tracks.persons if p.id in kept))

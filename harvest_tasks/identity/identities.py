"""Who is who over the whole session, from each frame's 3D people: doubles merged
(`doubles.py`), confident tracklets (`tracklets.py`), their exact linking (`link_costs.py`,
`linking.py`). Ids run 0..P-1 in order of first appearance (people first seen in the same frame
ordered by where they stand, x then y then z, which no tiny change of the input reorders); the
same inputs give the same ids; how each identity was made is returned with them (`Lineage`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from harvest_tasks.identity.doubles import merge_doubles
from harvest_tasks.identity.link_costs import link_costs
from harvest_tasks.identity.linking import Link, link_tracklets
from harvest_tasks.identity.poses import known_joints
from harvest_tasks.identity.tracklets import build_tracklets
from storage_schemas.configs import TrackingConfig


@dataclass(frozen=True)
class IdentitySummary:
    """One row of the persons table."""

    id: int
    first: int  # first frame present
    last: int  # last frame present
    frames: int  # frames present
    joints_seen: int  # known joints summed over its frames: how complete the identity is


@dataclass(frozen=True)
class TrackletRecord:
    start: int  # first frame
    last: int  # last frame
    identity: int  # -1: in no identity (a tentative birth nobody confirmed)


@dataclass(frozen=True)
class Lineage:
    """How the identities were made."""

    tracklets: tuple[TrackletRecord, ...]  # in order of their start
    identities: tuple[tuple[int, ...], ...]  # by id: its tracklets in time order
    links: tuple[Link, ...]  # the links made, with their costs
    doubles_merged: int  # detections merged into another of their frame
    ambiguity_ends: int  # tracklets that ended on an ambiguity
    speed_vetoes: int  # pairs of tracklets no link may join: too fast


@dataclass(frozen=True)
class Identities:
    ids: tuple[np.ndarray, ...]  # per frame (P_f,) int: each detection's identity, -1 for none
    merged_into: tuple[np.ndarray, ...]  # per frame (P_f,) int: the detection a double was merged into, -1
    persons: tuple[IdentitySummary, ...]  # by id
    lineage: Lineage


def _as_poses(detections, num_joints: int) -> np.ndarray:
    poses = np.asarray(detections, dtype=np.float64)
    return poses if poses.size else np.zeros((0, num_joints, 3))


def identify_people(frames: Sequence[np.ndarray], edges: Sequence[tuple[int, int]], fps: float | None = None,
                    capacity: int | None = None, support: Sequence[np.ndarray] | None = None,
                    config: TrackingConfig = TrackingConfig()) -> Identities:
    """The identities of the detections of every frame.

    frames: per frame, the 3D people found, (P_f, J, 3) world coordinates, NaN where a joint is
    unknown (a frame with nobody: (0, J, 3) or an empty list); edges: the skeleton's limbs as
    (parent, child) joint indices; fps: the session's frames per second (None:
    `config.assumed_fps`); capacity: at most this many identities (`persons = N`; None: as many
    as the evidence makes); support: per frame (P_f,), how well each detection is seen (e.g. its
    views), which decides the one of a double kept.
    """
    num_joints = next((np.shape(f)[1] for f in frames if np.size(f)), 0)
    poses = [_as_poses(f, num_joints) for f in frames]
    merged = [merge_doubles(p, None if support is None else support[f], config) for f, p in enumerate(poses)]
    tracklets, ambiguity_ends = build_tracklets(poses, [m < 0 for m in merged], config, fps)
    costs = link_costs(tracklets, edges, fps or config.assumed_fps, config)
    paths, links = link_tracklets(tracklets, costs, len(poses), capacity, config)

    def appearance(path: list[int]) -> tuple:
        first = tracklets[path[0]]
        with np.errstate(invalid="ignore"):
            centre = np.nanmean(first.poses[0], axis=0)
        return (first.start, *np.nan_to_num(centre).tolist())

    paths = sorted(paths, key=appearance)
    ids = [np.full(len(p), -1, dtype=np.int64) for p in poses]
    identity_of = np.full(len(tracklets), -1, dtype=np.int64)
    persons = []
    for identity, path in enumerate(paths):
        identity_of[path] = identity
        held: dict[int, int] = {}  # frame -> the identity's detection there
        joints_seen = 0
        for index in path:
            tracklet = tracklets[index]
            for offset, detection in enumerate(tracklet.detections):
                frame = tracklet.start + offset
                if frame in held:  # a frame it shares with the tracklet before: the same body again
                    merged[frame][detection] = held[frame]
                    continue
                held[frame] = int(detection)
                ids[frame][detection] = identity
                joints_seen += int(known_joints(tracklet.poses[offset]).sum())
        members = [tracklets[i] for i in path]
        persons.append(IdentitySummary(identity, members[0].start, members[-1].last, len(held), joints_seen))
    lineage = Lineage(
        tracklets=tuple(TrackletRecord(t.start, t.last, int(identity_of[i])) for i, t in enumerate(tracklets)),
        identities=tuple(tuple(path) for path in paths),
        links=tuple(links),
        doubles_merged=int(sum((m >= 0).sum() for m in merged)),
        ambiguity_ends=ambiguity_ends,
        speed_vetoes=costs.vetoed,
    )
    return Identities(tuple(ids), tuple(merged), tuple(persons), lineage)

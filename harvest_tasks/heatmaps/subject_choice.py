"""Which of every view's person detections are the subject, at a bootstrap (`choose_subject`).

Each detection gives its mid-hip and mid-shoulder (`detection_points`); each pair of detections
in two views proposes those two points in 3D, every view votes with its detection closest to the
proposal's projection (within `consistency` torso lengths), and the voters of a proposal are
refitted until they stop changing: the agreeing people.

Without a previous subject (the first frame, a chunk started afresh) the subject is the strongest
agreeing person: the most views, then the highest summed detection scores. At a re-bootstrap with
a known previous subject (`SubjectPath`: its mid-hip and mid-shoulder in the frames it was last
tracked in, and the gap since), the identity model decides which agreeing person continues it
(`harvest_tasks.identity.continue_identity`: the path's prediction across the gap, no move faster
than a person's `max_speed`, the gate and the ambiguity margin of the tracklets), so neither a
bystander off the subject's path (however near its last place) nor one who could not have got
there in the gap is taken over it. Two proposals sharing a view's detection are two readings of
it, not two people, and do not make the choice ambiguous. Where every person is vetoed, or
another is within the margin of the chosen one, the strongest is taken, as without a previous
subject; `SubjectChoice` says which happened.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations
from typing import TYPE_CHECKING, Sequence

import numpy as np

from harvest_tasks.geometry.camera import CameraGroup
from harvest_tasks.identity.continuation import Continuation, continue_identity
from storage_schemas.configs import TrackingConfig

if TYPE_CHECKING:
    from harvest_tasks.heatmaps.models.blazepose_detector import PoseDetection

__all__ = ["detection_points", "choose_subject", "SubjectChoice", "SubjectPath"]


@dataclass(frozen=True)
class SubjectPath:
    """The subject tracked before a bootstrap: its (mid-hip, mid-shoulder) in the consecutive
    frames it was last tracked in, the last of them `gap` (>= 1) frames before the bootstrap's."""

    torso: np.ndarray  # (L, 2, 3) world units, NaN where unknown
    gap: int


@dataclass(frozen=True)
class SubjectChoice:
    """One detection per agreeing view of the chosen person (empty where no two views agree), and
    the identity model's decision where a previous subject was known (None otherwise)."""

    detections: dict[int, "PoseDetection"]
    continuation: Continuation | None = None

    @property
    def vetoed(self) -> bool:
        """A previous subject was known and no agreeing person could continue it."""
        return self.continuation is not None and self.continuation.chosen is None

    @property
    def ambiguous(self) -> bool:
        """A previous subject was known and two agreeing people were within the margin of it."""
        return self.continuation is not None and self.continuation.ambiguous


def detection_points(d: "PoseDetection", size: tuple[int, int]) -> np.ndarray:
    """(2, 2) mid-hip and mid-shoulder in pixel indices."""
    return d.keypoints[[0, 2]] * np.asarray(size, np.float64) - 0.5


def _vote(points: list[list[np.ndarray]], projected: np.ndarray, depth: np.ndarray,
          consistency: float) -> dict[int, tuple[int, float]]:
    """Per view the detection closest to a projected (mid-hip, mid-shoulder) pair (C, 2, 2), if
    within `consistency` torso lengths: {view: (detection, error)}."""
    votes: dict[int, tuple[int, float]] = {}
    for c in range(len(projected)):
        if not (depth[c] > 0).all() or not np.isfinite(projected[c]).all():
            continue
        for k, pts in enumerate(points[c]):
            torso = max(float(np.linalg.norm(pts[1] - pts[0])), 1.0)
            error = float(np.linalg.norm(projected[c] - pts, axis=-1).mean()) / torso
            if error < consistency and (c not in votes or error < votes[c][1]):
                votes[c] = (k, error)
    return votes


def _triangulate_votes(rig: CameraGroup, points, votes) -> np.ndarray:
    observed = np.full((len(rig), 2, 2), np.nan)
    for c, (k, _) in votes.items():
        observed[c] = points[c][k]
    return rig.triangulate(observed)


def choose_subject(rig: CameraGroup, sizes: Sequence[tuple[int, int]], detections: list[list["PoseDetection"]],
                   consistency: float, previous: SubjectPath | None = None, fps: float | None = None,
                   identity: TrackingConfig = TrackingConfig()) -> SubjectChoice:
    """One detection per agreeing view of the subject: the agreeing person who continues
    `previous` by the identity model (`identity` its thresholds, `fps` the video's frames per
    second), or the strongest where there is no previous subject, where every person is vetoed
    and where the continuation is ambiguous (module doc). Empty when no two views agree.

    Every pair of detections in two views proposes (mid-hip, mid-shoulder) in 3D; each view
    votes with its closest detection; a proposal's voters are refitted and re-vote until
    stable, so a proposal mixing two people converges to one of them."""
    num_cameras = len(rig)
    points = [[detection_points(d, sizes[c]) for d in dets] for c, dets in enumerate(detections)]
    proposals = [(a, i, b, j) for a, b in combinations(range(num_cameras), 2)
                 for i in range(len(points[a])) for j in range(len(points[b]))]
    if not proposals:
        return SubjectChoice({})
    observed = np.full((num_cameras, len(proposals), 2, 2), np.nan)
    for n, (a, i, b, j) in enumerate(proposals):
        observed[a, n], observed[b, n] = points[a][i], points[b][j]
    hyp = rig.triangulate(observed)  # (N, 2, 3)
    projected, depth = rig.project_with_depth(np.nan_to_num(hyp))
    seeds: set[tuple] = set()
    for n, (a, i, b, j) in enumerate(proposals):
        if not np.isfinite(hyp[n]).all():
            continue
        votes = _vote(points, projected[:, n], depth[:, n], consistency)
        if votes.get(a, (None,))[0] == i and votes.get(b, (None,))[0] == j:  # the pair itself agrees
            seeds.add(tuple(sorted((c, k) for c, (k, _) in votes.items())))
    people: dict[tuple, tuple[np.ndarray, dict]] = {}
    for seed in seeds:
        votes = {c: (k, 0.0) for c, k in seed}
        for _ in range(4):
            if len(votes) < 2:
                break
            x = _triangulate_votes(rig, points, votes)
            if not np.isfinite(x).all():
                votes = {}
                break
            pix, dep = rig.project_with_depth(x)
            new = _vote(points, pix, dep, consistency)
            same = {c: k for c, (k, _) in new.items()} == {c: k for c, (k, _) in votes.items()}
            votes = new
            if same:
                break
        if len(votes) >= 2:
            key = tuple(sorted((c, k) for c, (k, _) in votes.items()))
            people[key] = (_triangulate_votes(rig, points, votes), votes)
    if not people:
        return SubjectChoice({})

    def strength(item) -> tuple:
        _, votes = item
        total = sum(detections[c][k].score for c, (k, _) in votes.items())
        return (len(votes), total, -sum(e for _, e in votes.values()))

    def chosen_detections(votes: dict) -> dict[int, "PoseDetection"]:
        return {c: detections[c][k] for c, (k, _) in votes.items()}

    items = list(people.values())
    _, strongest = max(items, key=strength)
    if previous is None:
        return SubjectChoice(chosen_detections(strongest))
    # Two proposals that share a view's detection are two readings of it, not two people: only
    # proposals with no detection in common can make the continuation ambiguous.
    voters = [{(c, k) for c, (k, _) in votes.items()} for _, votes in items]
    distinct = np.array([[not (a & b) for b in voters] for a in voters])
    decision = continue_identity(previous.torso, previous.gap, np.stack([x for x, _ in items]), fps, identity,
                                 distinct)
    if decision.chosen is None or decision.ambiguous:
        return SubjectChoice(chosen_detections(strongest), decision)
    return SubjectChoice(chosen_detections(items[decision.chosen][1]), decision)

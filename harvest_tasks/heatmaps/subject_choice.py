"""Which of every view's person detections are the subject, at a bootstrap: the detections of
the one person that most views agree on in 3D (`choose_subject`).

Each detection gives its mid-hip and mid-shoulder (`detection_points`); each pair of detections
in two views proposes those two points in 3D, every view votes with its detection closest to the
proposal's projection (within `consistency` torso lengths), and the voters of a proposal are
refitted until they stop changing. The subject is the person with the most votes or, when a
previous pose is known, the agreeing person nearest to it: bystanders are never preferred over
the person tracked so far.
"""

from __future__ import annotations

from itertools import combinations
from typing import TYPE_CHECKING, Sequence

import numpy as np

from harvest_tasks.geometry.camera import CameraGroup

if TYPE_CHECKING:
    from harvest_tasks.heatmaps.models.blazepose_detector import PoseDetection

__all__ = ["detection_points", "choose_subject"]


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
                   prior: np.ndarray | None, consistency: float) -> dict[int, "PoseDetection"]:
    """One detection per agreeing view: the cross-view consistent person (closest to `prior`
    (3,), the previous mid-torso point, when given). Empty when no two views agree.

    Every pair of detections in two views proposes (mid-hip, mid-shoulder) in 3D; each view
    votes with its closest detection; a proposal's voters are refitted and re-vote until
    stable, so a proposal mixing two people converges to one of them."""
    num_cameras = len(rig)
    points = [[detection_points(d, sizes[c]) for d in dets] for c, dets in enumerate(detections)]
    proposals = [(a, i, b, j) for a, b in combinations(range(num_cameras), 2)
                 for i in range(len(points[a])) for j in range(len(points[b]))]
    if not proposals:
        return {}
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
        return {}

    def strength(item) -> tuple:
        _, votes = item
        total = sum(detections[c][k].score for c, (k, _) in votes.items())
        return (len(votes), total, -sum(e for _, e in votes.values()))

    items = list(people.values())
    if prior is not None and np.isfinite(prior).all():
        def key(item):
            x, votes = item
            distance = float(np.linalg.norm(x.mean(0) - prior))
            return (distance + 0.25 * (num_cameras - len(votes)),) + tuple(-v for v in strength(item))
        _, chosen = min(items, key=key)
    else:
        _, chosen = max(items, key=strength)
    return {c: detections[c][k] for c, (k, _) in chosen.items()}

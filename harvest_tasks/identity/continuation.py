"""Which of a frame's candidate detections continues a known identity after a gap, by the rules
the tracklets and the links follow (`tracklets.py`, `link_costs.py`), for a caller that must
decide at once rather than leave it to the linking: the one-subject video tracker, at a
re-bootstrap (`harvest_tasks/heatmaps/subject_choice.py`).

* Prediction: the identity's last pose moved by its end velocity (over `velocity_frames`),
  carried at most `velocity_horizon_s` (`tracklets.predicted_pose`).
* Speed veto: a candidate that moved further from the last pose than a person can in the gap
  (`max_speed`, beyond twice `motion_sigma` of noise: `link_costs.within_speed`) cannot be them,
  however near the prediction it lies.
* Gate and ambiguity: a candidate's miss (its mean joint distance to the prediction) is measured
  in the terms of one frame, divided by how much the expected miss has grown over the gap
  (`link_costs.motion_sigma` of the gap over that of one frame), so that `gate_distance` and
  `ambiguity_margin`, the tracklets' thresholds from one frame to the next, hold across any gap
  (and are exactly theirs after one frame). The nearest candidate within the gate continues the
  identity; the choice is ambiguous where another candidate the speed veto allows is within
  `ambiguity_margin` of it. In the tracklets every detection of a frame is another person; a
  caller whose candidates are alternative readings of the same 2D detections (the tracker's
  cross-view proposals, two of which may share a view's detection) says which pairs could be two
  people (`distinct`): only those rival each other.

Poses may be partial (NaN where a point is unknown, as in `poses.py`): every measure uses only the
points both poses know, and a candidate sharing none with the last pose is vetoed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from harvest_tasks.identity.link_costs import motion_sigma, within_speed
from harvest_tasks.identity.poses import mean_shift, pose_distances
from harvest_tasks.identity.tracklets import predicted_pose
from storage_schemas.configs import TrackingConfig


@dataclass(frozen=True)
class Continuation:
    """The decision among D candidates: `chosen` (an index, or None where no candidate is both
    within the speed limit and within the gate), whether a rival is within `ambiguity_margin` of
    it, each candidate's miss from the prediction (world units; inf where it shares no point with
    it) and whether the speed veto refused it (as it refuses one sharing no point with the last
    pose: no move can be measured)."""

    chosen: int | None
    ambiguous: bool
    misses: np.ndarray  # (D,)
    too_fast: np.ndarray  # (D,) bool


def continue_identity(path: np.ndarray, gap: int, candidates: np.ndarray, fps: float | None = None,
                      config: TrackingConfig = TrackingConfig(), distinct: np.ndarray | None = None) -> Continuation:
    """Which of candidates (D, J, 3) continues the identity whose poses in its last consecutive
    frames are path (L, J, 3), the last of them `gap` (>= 1) frames before the candidates' frame;
    fps: frames per second (None: `config.assumed_fps`); distinct (D, D) bool: which candidates
    could be two people, rivals of each other (None: every pair)."""
    if gap < 1:
        raise ValueError(f"a continuation needs a gap of at least one frame, not {gap}")
    path = np.asarray(path, dtype=np.float64)
    candidates = np.asarray(candidates, dtype=np.float64).reshape(-1, *path.shape[1:])
    fps = fps or config.assumed_fps
    seconds = gap / fps
    prediction = predicted_pose(path, min(gap, config.velocity_horizon_s * fps), config)
    misses = pose_distances(prediction[None], candidates)[0]  # (D,)
    allowed = within_speed(np.linalg.norm(mean_shift(path[-1], candidates), axis=-1), seconds, config)
    one_frame = misses * (motion_sigma(1.0 / fps, config) / motion_sigma(seconds, config))
    feasible = allowed & (one_frame < config.gate_distance)
    if not feasible.any():
        return Continuation(None, False, misses, ~allowed)
    chosen = int(np.flatnonzero(feasible)[np.argmin(one_frame[feasible])])
    rivals = allowed & (True if distinct is None else np.asarray(distinct, bool)[chosen])
    rivals[chosen] = False
    ambiguous = bool((one_frame[rivals] < one_frame[chosen] + config.ambiguity_margin).any())
    return Continuation(chosen, ambiguous, misses, ~allowed)

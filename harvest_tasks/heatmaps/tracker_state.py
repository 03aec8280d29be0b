"""The 3D tracker's thresholds (`TrackingParams`) and its state between frames and chunks
(`TrackerState`): the subject's latest 3D poses, its velocity, and which views see it. A chunk
resumes the tracking from the state the previous one left (`harvest_tasks/heatmaps/tracking.py`),
or from one rebuilt from stored heatmaps (`heatmap_triangulation.tracker_state_from_heatmaps`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from storage_schemas.errors import HarvestError

__all__ = ["TrackingParams", "TrackerState"]


@dataclass(frozen=True)
class TrackingParams:
    """Tracking thresholds. Distances are in world units (metres for Pose2Sim/Qualisys rigs)."""

    peak_threshold: float = 0.3  # heatmap peaks below this score are not triangulated
    ransac_threshold_hm: float = 2.5  # RANSAC inlier threshold in heatmap pixels (converted per frame)
    min_joints: int = 6  # triangulated joints for a 3D pose
    min_view_joints: int = 5  # inlier joints for a view to keep the subject
    max_jump: float = 0.5  # largest plausible median joint move per frame
    min_visible: float = 0.3  # share of a view's projected box inside the image for the view to see the subject
    detection_score: float = 0.5  # detector score threshold
    max_detections: int = 5  # per view, best first
    consistency: float = 0.4  # bootstrap: reprojection error / torso length for a detection to agree
    redetect_interval: int = 5  # frames between re-detections in a view that stays lost
    upright_crops: bool = True  # turn crops so that the body is upright (False: rotation 0)



@dataclass
class TrackerState:
    """The subject's latest 3D pose and which views see it.

    `frame`: frame of `joints3d` (-1: none yet). `path`: the poses of the consecutive frames
    frame - L + 1 .. frame it was tracked in since its last bootstrap (the last is `joints3d`),
    None where only `joints3d` is known (a state rebuilt from a stored frame): what a re-bootstrap
    predicts the subject from (`recent_poses`). `lost`: frames since the last accepted pose.
    `view_ok[c]`: view c had the subject in its last frame. `detected[c]`: last frame a
    re-detection ran in view c.
    """

    num_cameras: int
    frame: int = -1
    joints3d: np.ndarray | None = None  # (J, 3), NaN where unknown
    path: np.ndarray | None = None  # (L, J, 3)
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))  # world units per frame
    view_ok: np.ndarray | None = None  # (C,) bool
    detected: np.ndarray | None = None  # (C,) int
    lost: int = 0

    def __post_init__(self) -> None:
        c = self.num_cameras
        self.view_ok = np.zeros(c, bool) if self.view_ok is None else np.asarray(self.view_ok, bool).reshape(c)
        self.detected = (np.full(c, -(10**9), np.int64) if self.detected is None
                         else np.asarray(self.detected, np.int64).reshape(c))
        self.velocity = np.asarray(self.velocity, np.float64).reshape(3)
        if self.joints3d is not None:
            self.joints3d = np.asarray(self.joints3d, np.float64).reshape(-1, 3)
        if self.path is not None:
            self.path = np.asarray(self.path, np.float64).reshape(-1, *self.joints3d.shape)

    @property
    def has_pose(self) -> bool:
        return self.joints3d is not None and bool(np.isfinite(self.joints3d).all(-1).any())

    @property
    def recent_poses(self) -> np.ndarray:
        """(L, J, 3) the subject's poses in its last L consecutive tracked frames, ending at
        `frame`; (1, J, 3) `joints3d` alone where no path was kept."""
        return self.path if self.path is not None else self.joints3d[None]

    @property
    def tracking(self) -> bool:
        """A current pose seen by at least two views: the next frames need no bootstrap."""
        return self.has_pose and self.lost == 0 and int(self.view_ok.sum()) >= min(2, self.num_cameras)

    def predicted(self, frame: int) -> np.ndarray:
        """joints3d extrapolated to `frame` with the velocity."""
        steps = max(frame - self.frame, 0) if self.lost == 0 else 0
        return self.joints3d + self.velocity * steps

    @classmethod
    def coerce(cls, state: "TrackerState | None", num_cameras: int) -> "TrackerState":
        """A copy of `state` (a fresh state when None) for a rig of `num_cameras`."""
        if state is None:
            return cls(num_cameras)
        if state.num_cameras != num_cameras:
            raise HarvestError(f"tracker state is for {state.num_cameras} cameras, the rig has {num_cameras}")
        return replace(state, joints3d=None if state.joints3d is None else state.joints3d.copy(),
                       path=None if state.path is None else state.path.copy(),
                       view_ok=state.view_ok.copy(), detected=state.detected.copy())


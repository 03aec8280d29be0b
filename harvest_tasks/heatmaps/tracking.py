"""Where the subject is in every view: detector bootstrap, then 3D-guided crops.

* Bootstrap (first frame, or when the subject is lost): the BlazePose detector runs on every view;
  each pair of views proposes 3D points (mid-hip, mid-shoulder) from a pair of detections, every
  view votes with its closest detection, and the subject is the proposal most views agree on
  (then the stronger detections) -- or, at a re-bootstrap with a previous 3D estimate, the
  agreeing proposal the identity model says continues the subject's recent path across the gap
  (`harvest_tasks.identity.continue_identity`: its prediction, no move faster than `max_speed`,
  the gate and the ambiguity margin), the strongest again where every proposal is vetoed or the
  choice is ambiguous (counted as `rebootstrap_vetoed`, `rebootstrap_ambiguous`;
  `subject_choice.py`). The heatmap model then runs on the chosen detections' crops and robust
  triangulation of their peaks (`heatmap_triangulation.py`) gives the first 3D pose.
* Tracking: the crops of the next frames come from the current 3D pose (extrapolated with its
  velocity) projected into every view: a square around the projected joints' box with
  `crop_margin` of its size added on every side, turned so the body is upright (hips below
  shoulders, as BlazePose expects). Each frame's heatmap peaks are triangulated
  (`CameraGroup.triangulate_ransac`) into the new 3D pose.
* A view that loses the subject (too few inlier peaks, its projected box outside the image) is
  re-detected (its crop is taken from a detection consistent with the 3D pose, when one is); when
  fewer than two views keep the subject, when too few joints triangulate, or when the pose jumps by
  more than `max_jump` world units per frame (median over joints), the next frame bootstraps again,
  from the subject's poses in the consecutive frames it was last tracked in (`TrackerState.path`).

ROIs follow docs/formats.md, Heatmap convention: a 2x3 affine A with [u, v] = A @ [x, y, 1] from
image pixels (OpenCV, pixel centres at integers) to heatmap pixels; the crops themselves are
`harvest_tasks.geometry.crops`. A later chunk resumes where the previous one stopped from its
`TrackerState` (`tracker_state.py`), or from one rebuilt from the stored heatmaps of its last frame
(`heatmap_triangulation.tracker_state_from_heatmaps`).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Sequence

import cv2
import numpy as np
import torch

from harvest_tasks.geometry.camera import CameraGroup
from harvest_tasks.geometry.crops import Roi, crop_images, heatmap_affine, image_roi, roi_from_points
from harvest_tasks.heatmaps.heatmap_triangulation import FrameEstimate, triangulate_heatmaps
from harvest_tasks.heatmaps.shared_models import load_detector
from harvest_tasks.heatmaps.subject_choice import SubjectChoice, SubjectPath, choose_subject, detection_points
from harvest_tasks.heatmaps.tracker_state import TrackerState, TrackingParams
from storage_schemas.configs import TrackingConfig

if TYPE_CHECKING:
    from harvest_tasks.heatmaps.heatmap_model import HeatmapModel
    from harvest_tasks.heatmaps.models.blazepose_detector import BlazePoseDetector, PoseDetection

__all__ = ["Tracker"]


# --------------------------------------------------------------------------- visibility

def _visible_share(points: np.ndarray, size: tuple[int, int]) -> float:
    """Share of the box around image points (N, 2) that lies inside a (width, height) image."""
    points = points[np.isfinite(points).all(-1)]
    if len(points) == 0:
        return 0.0
    (x0, y0), (x1, y1) = points.min(0) - 0.5, points.max(0) + 0.5
    ix = max(0.0, min(x1, size[0] - 0.5) - max(x0, -0.5))
    iy = max(0.0, min(y1, size[1] - 0.5) - max(y0, -0.5))
    return float(ix * iy / ((x1 - x0) * (y1 - y0)))


def _joint_index(joint_names: Sequence[str], names: Sequence[str]) -> list[int]:
    return [joint_names.index(n) for n in names if n in joint_names]


# --------------------------------------------------------------------------- the tracker

class Tracker:
    """3D-guided person localisation over a rig; the state lives in `TrackerState`.

    fps: the video's frames per second (None: `identity.assumed_fps`), and `identity` the identity
    model's thresholds, for a re-bootstrap's choice of who continues the subject. They are the
    defaults, not the session's `persons.tracking`: that setting keys the persons stage, not the
    heatmaps this tracker crops."""

    def __init__(self, rig: CameraGroup, model: "HeatmapModel", image_sizes: Sequence[tuple[int, int]],
                 crop_margin: float = 0.25, params: TrackingParams | None = None,
                 detector: "BlazePoseDetector | None" = None, images_bgr: bool = False,
                 fps: float | None = None, identity: TrackingConfig = TrackingConfig()):
        self.rig = rig
        self.model = model
        self.sizes = [tuple(int(v) for v in s) for s in image_sizes]
        if len(self.sizes) != len(rig):
            raise ValueError(f"{len(self.sizes)} image sizes for {len(rig)} cameras")
        self.margin = float(crop_margin)
        self.params = params or TrackingParams()
        self._detector = detector
        self.images_bgr = images_bgr  # the images handed to bootstrap / redetect are OpenCV BGR
        self.fps = fps
        self.identity = identity
        names = list(model.joint_names)
        self.hips = _joint_index(names, ("left_hip", "right_hip"))
        self.shoulders = _joint_index(names, ("left_shoulder", "right_shoulder"))
        self.stats = {"bootstraps": 0, "bootstrap_failures": 0, "redetections": 0, "rejected_jumps": 0,
                      "lost_frames": 0, "rebootstrap_vetoed": 0, "rebootstrap_ambiguous": 0,
                      "detector_runs": 0, "detect_s": 0.0}

    @property
    def num_cameras(self) -> int:
        return len(self.rig)

    @property
    def detector(self) -> "BlazePoseDetector":
        if self._detector is None:
            self._detector = load_detector(str(self.model.device))
        return self._detector

    # ---- crops from a 3D pose

    def _mid(self, joints: np.ndarray, index: list[int]) -> np.ndarray:
        if not index:
            return np.full(joints.shape[:-2] + (joints.shape[-1],), np.nan)
        with np.errstate(invalid="ignore"):
            return np.nanmean(joints[..., index, :], axis=-2) if np.isfinite(joints[..., index, :]).any() \
                else np.full(joints.shape[:-2] + (joints.shape[-1],), np.nan)

    def project_pose(self, joints3d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(J, 3) -> pixels (C, J, 2), NaN behind a camera; and visible share (C,)."""
        pixels, depth = self.rig.project_with_depth(np.nan_to_num(joints3d, nan=0.0))
        pixels = np.where(((depth > 0) & np.isfinite(joints3d).all(-1)[None])[..., None], pixels, np.nan)
        visible = np.array([_visible_share(pixels[c], self.sizes[c]) for c in range(self.num_cameras)])
        return pixels, visible

    def rois_from_pose(self, joints3d: np.ndarray) -> tuple[list[Roi | None], np.ndarray]:
        """Per view the crop around the projected pose (None where nothing projects) and the visible share."""
        pixels, visible = self.project_pose(joints3d)
        rois = []
        for c in range(self.num_cameras):
            up = None
            if self.params.upright_crops and self.hips and self.shoulders:
                up = (self._mid(pixels[c], self.hips), self._mid(pixels[c], self.shoulders))
            rois.append(roi_from_points(pixels[c], self.margin, up))
        return rois, visible

    def plan(self, state: TrackerState, frames: Sequence[int]) -> list[list[Roi]]:
        """Crops for `frames` from the state's pose (extrapolated); the whole image where none."""
        out = []
        for f in frames:
            rois = [None] * self.num_cameras
            if state.has_pose:
                rois, _ = self.rois_from_pose(state.predicted(f))
            out.append([r if r is not None else image_roi(self.sizes[c]) for c, r in enumerate(rois)])
        return out

    # ---- model on crops

    def run_model(self, images: Sequence[np.ndarray], rois: Sequence[Roi]) -> tuple[np.ndarray, np.ndarray]:
        """Heatmaps (B, J, H, W) float32 and rois (B, 2, 3) for one crop per (image, roi)."""
        m = self.model
        crops = crop_images(images, rois, m.input_size, swap_red_blue=self.images_bgr)
        x = torch.from_numpy(crops).permute(0, 3, 1, 2).float().div_(255.0)
        heatmaps = m.heatmaps(x).float().cpu().numpy()
        affines = np.stack([heatmap_affine(r, m.heatmap_size, m.heatmap_offset) for r in rois])
        return heatmaps, affines

    # ---- updates

    def _estimate_ok(self, estimate: FrameEstimate) -> bool:
        return estimate.num_joints >= min(self.params.min_joints, estimate.points3d.shape[0])

    def update(self, state: TrackerState, frame: int, heatmaps: np.ndarray, rois: np.ndarray) -> tuple[TrackerState, bool]:
        """Fold one frame's heatmaps (C, J, H, W) / rois (C, 2, 3) into the state.

        Returns (new state, replan): replan is True when the crops planned from the old state for
        later frames should not be used (subject lost somewhere, or a rejected jump)."""
        p = self.params
        estimate = triangulate_heatmaps(self.rig, heatmaps, rois, p)
        new = TrackerState.coerce(state, self.num_cameras)
        if not self._estimate_ok(estimate):
            return self._lose(new, frame), True
        points = estimate.points3d
        found = np.isfinite(points).all(-1)
        if state.has_pose:
            prior = state.predicted(frame)
            both = found & np.isfinite(prior).all(-1)
            if both.any():
                move = float(np.median(np.linalg.norm(points[both] - prior[both], axis=-1)))
                steps = max(frame - state.frame, 1)
                if move > p.max_jump * steps:
                    self.stats["rejected_jumps"] += 1
                    return self._lose(new, frame), True
            shift = np.nanmedian(points[both] - prior[both], axis=0) if both.any() else np.zeros(3)
            filled = np.where(found[:, None], points, prior + shift)
            if state.frame >= 0 and state.lost == 0 and frame > state.frame:
                old_centre = np.nanmean(state.joints3d[both], axis=0) if both.any() else None
                if old_centre is not None:
                    velocity = (np.nanmean(points[both], axis=0) - old_centre) / (frame - state.frame)
                    velocity = 0.5 * velocity + 0.5 * state.velocity
                    speed = float(np.linalg.norm(velocity))
                    new.velocity = velocity * min(1.0, p.max_jump / speed) if speed > 0 else velocity
            else:
                new.velocity = np.zeros(3)
        else:
            filled = points
            new.velocity = np.zeros(3)
        _, visible = self.project_pose(filled)
        was_ok = state.view_ok.copy()
        consecutive = state.has_pose and state.lost == 0 and frame == state.frame + 1
        # velocity_frames + 1 poses: all a re-bootstrap's prediction reads of the path.
        new.path = (np.concatenate([state.recent_poses[-self.identity.velocity_frames:], filled[None]])
                    if consecutive else filled[None])
        new.joints3d = filled
        new.frame = frame
        new.lost = 0
        new.view_ok = (estimate.view_joints >= p.min_view_joints) & (visible >= p.min_visible)
        newly_lost = was_ok & ~new.view_ok & (visible >= p.min_visible)
        few_views = int(new.view_ok.sum()) < min(2, self.num_cameras)
        return new, bool(newly_lost.any() or few_views)

    def _lose(self, state: TrackerState, frame: int) -> TrackerState:
        """No pose accepted at `frame`: keep the old pose as a prior, bootstrap next."""
        self.stats["lost_frames"] += 1
        state.lost += 1
        state.view_ok = np.zeros(self.num_cameras, bool)
        return state

    # ---- detection

    def _detect(self, image: np.ndarray) -> list["PoseDetection"]:
        started = time.perf_counter()
        self.stats["detector_runs"] += 1
        if self.images_bgr:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        detections = self.detector.detect(image, min_score=self.params.detection_score,
                                          max_detections=self.params.max_detections)
        self.stats["detect_s"] += time.perf_counter() - started  # the detector's first load included
        return detections

    def redetect(self, state: TrackerState, frame: int, images: Sequence[np.ndarray]) -> dict[int, Roi]:
        """Crops from detections for views that lost the subject but should see it (and were not
        re-detected in the last `redetect_interval` frames): detections consistent with the pose."""
        if not state.has_pose:
            return {}
        prior = state.predicted(frame)
        pixels, visible = self.project_pose(prior)
        overrides: dict[int, Roi] = {}
        for c in range(self.num_cameras):
            if state.view_ok[c] or visible[c] < self.params.min_visible:
                continue
            if frame - state.detected[c] < self.params.redetect_interval:
                continue
            state.detected[c] = frame
            self.stats["redetections"] += 1
            expected = np.stack([self._mid(pixels[c], self.hips), self._mid(pixels[c], self.shoulders)])
            if not np.isfinite(expected).all():
                continue
            torso = max(float(np.linalg.norm(expected[1] - expected[0])), 1.0)
            best, best_error = None, self.params.consistency
            for d in self._detect(images[c]):
                error = float(np.linalg.norm(detection_points(d, self.sizes[c]) - expected, axis=-1).mean()) / torso
                if error < best_error:
                    best, best_error = d, error
            if best is not None:
                overrides[c] = best.to_roi(*self.sizes[c])
        return overrides

    def subject_path(self, state: TrackerState, frame: int) -> SubjectPath | None:
        """What a bootstrap at `frame` knows of the subject tracked before it: the (mid-hip,
        mid-shoulder) of its recent poses, the points the detections give; None without a pose,
        or where the model has no hips or shoulders."""
        if not (state.has_pose and self.hips and self.shoulders):
            return None
        torso = np.stack([np.stack([self._mid(pose, self.hips), self._mid(pose, self.shoulders)])
                          for pose in state.recent_poses])
        return SubjectPath(torso, max(frame - state.frame, 1))

    def choose_subject(self, detections: list[list["PoseDetection"]], previous: SubjectPath | None) -> SubjectChoice:
        """One detection per agreeing view, by this tracker's rig, image sizes, `consistency`, fps
        and identity thresholds (`subject_choice.choose_subject`). Empty when no two views agree."""
        return choose_subject(self.rig, self.sizes, detections, self.params.consistency, previous, self.fps,
                              self.identity)

    def bootstrap(self, state: TrackerState, frame: int, images: Sequence[np.ndarray]) -> tuple[TrackerState, list[Roi] | None]:
        """Find the subject at `frame` from detections in every view.

        Returns (state, fallback): on success a state with a pose at `frame` and fallback None; on
        failure the state unchanged (but for `lost`) and crops to use for this frame anyway
        (around the previous pose, or the best detection, or the whole image)."""
        self.stats["bootstraps"] += 1
        detections = [self._detect(image) for image in images]
        state.detected[:] = frame
        choice = self.choose_subject(detections, self.subject_path(state, frame))
        self.stats["rebootstrap_vetoed"] += choice.vetoed
        self.stats["rebootstrap_ambiguous"] += choice.ambiguous
        chosen = choice.detections
        if chosen:
            views = sorted(chosen)
            rois = [chosen[c].to_roi(*self.sizes[c]) for c in views]
            heatmaps, affines = self.run_model([images[c] for c in views], rois)
            full_hm = np.zeros((self.num_cameras,) + heatmaps.shape[1:], np.float32)
            full_rois = np.tile(np.array([[1.0, 0, 0], [0, 1.0, 0]]), (self.num_cameras, 1, 1))
            full_hm[views], full_rois[views] = heatmaps, affines
            mask = np.zeros(self.num_cameras, bool)
            mask[views] = True
            estimate = triangulate_heatmaps(self.rig, full_hm, full_rois, self.params, views=mask)
            if self._estimate_ok(estimate):
                new = TrackerState.coerce(state, self.num_cameras)
                new.joints3d, new.frame, new.lost = estimate.points3d, frame, 0
                new.path = None  # a new path starts here, as the velocity does
                new.velocity = np.zeros(3)
                new.view_ok = mask & (estimate.view_joints >= self.params.min_view_joints)
                return new, None
        self.stats["bootstrap_failures"] += 1
        if state.has_pose:
            fallback = self.plan(state, [frame])[0]
        else:
            fallback = []
            for c, dets in enumerate(detections):
                fallback.append(dets[0].to_roi(*self.sizes[c]) if dets else image_roi(self.sizes[c]))
        return state, fallback

"""Fine-tuning targets: where each joint is in each view's heatmap, and whether it counts.

* `ps-sel` (the paper): the 3D joints (PS marginal means) projected into every view, through
  the lens and the stored ROI, into heatmap pixels, each weighed by its selection weight (the
  soft cut around the selected fraction, docs/method.md, Selection); joints of weight 0 are
  masked. The fine-tuning passes the weights re-ranked over its own frames (`training_weights`):
  the round's stored ones rank each joint type over every frame, held-out ones included.
* `ps`: every PS joint projected (no selection).
* `hm`: each view's own heatmap maxima (the 2D model's argmax, sub-pixel), every joint.
* `hm-sel`: heatmap maxima, per joint type the `hm_fraction` of (frame, view) maxima with the
  largest heatmap value.

In every arm a joint that is behind the camera or projects outside the heatmap is masked; a
joint not masked weighs 1 in every arm but `ps-sel`.
Targets are Gaussians with std `sigma` heatmap pixels centred on those points (peak 1).

Every person of the round is annotated: one row per (frame, person) where the person is present,
in the heatmaps of that person's own crops (its round's adapter's `person_rois`); a view the person is not in has no
target. A one-subject round has one row per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import zarr

from storage_schemas.errors import HarvestError
from harvest_tasks.fusion.peaks import apply_affine
from harvest_tasks.geometry.camera import CameraGroup
from harvest_tasks.products.personalize.config import ARMS
from harvest_tasks.selection.rules import select_most_confident, select_per_person, selection_weights_per_person
from harvest_tasks.store.reads import read_array
from harvest_tasks.evidence import round_evidence
from harvest_tasks.products.rounds import RoundData
from storage_schemas.configs import SelectionConfig

__all__ = ["ViewAnnotations", "every_person_rois", "gaussian_heatmaps", "person_rows", "project_to_heatmaps",
           "training_selection", "training_weights", "view_annotations"]


def gaussian_heatmaps(points: np.ndarray, size: int, sigma: float = 1.0) -> np.ndarray:
    """Gaussian heatmaps (..., size, size) float32, peak 1 at `points` (..., 2) heatmap (u, v)
    (column, row; cell centres at integers). Non-finite points give all-zero heatmaps."""
    points = np.asarray(points, np.float64)
    finite = np.isfinite(points).all(-1)
    p = np.where(finite[..., None], points, 0.0)
    grid = np.arange(size, dtype=np.float64)
    gu = np.exp(-((grid - p[..., 0:1]) ** 2) / (2 * sigma ** 2))  # (..., W)
    gv = np.exp(-((grid - p[..., 1:2]) ** 2) / (2 * sigma ** 2))  # (..., H)
    out = gv[..., :, None] * gu[..., None, :]
    out[~finite] = 0.0
    return out.astype(np.float32)


def project_to_heatmaps(rig: CameraGroup, points: np.ndarray, rois: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (F, J, 3) -> heatmap (u, v) (F, C, J, 2) through rois (F, C, 2, 3), and
    in front of the camera (F, C, J) (NaN points: NaN and False)."""
    points = np.asarray(points, np.float64)
    finite = np.isfinite(points).all(-1)
    safe = np.where(finite[..., None], points, 0.0)
    pixels, depth = rig.project_with_depth(safe)  # (C, F, J, 2), (C, F, J)
    pixels, depth = np.moveaxis(pixels, 0, 1), np.moveaxis(depth, 0, 1)
    uv = apply_affine(np.asarray(rois, np.float64)[:, :, None], pixels)
    ok = finite[:, None] & (depth > 0) & np.isfinite(uv).all(-1)
    return np.where(ok[..., None], uv, np.nan), ok


def present_rows(round_group: zarr.Group, frames: np.ndarray) -> np.ndarray:
    """(len(frames), P) bool: whether each person is present in store-local `frames` (a round
    without `present`, written by hand, is one subject in every frame)."""
    frames = np.asarray(frames, np.int64)
    if "present" in round_group:
        return np.asarray(read_array(round_group["present"], frames), bool)
    return np.ones((len(frames), RoundData.num_persons(round_group)), bool)


def person_rows(round_group: zarr.Group, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (frame, person) pairs of store-local `frames` where the person is present, frame by frame:
    (N,) indices into `frames` and (N,) indices along the person axis."""
    return np.nonzero(present_rows(round_group, frames))


def every_person_rois(round_group: zarr.Group, frames: np.ndarray) -> np.ndarray:
    """(F, P, C, 2, 3) image -> heatmap affines of each person's crops (its round's adapter's
    `person_rois`) on store-local `frames`, NaN in a view the person is not in; a round without
    image crops (keypoints) is refused."""
    frames = np.asarray(frames, np.int64)
    evidence = round_evidence(round_group)
    rois = [evidence.person_rois(round_group, p, frames) for p in range(RoundData.num_persons(round_group))]
    if rois[0] is None:
        raise HarvestError(f"round {round_group.path} has no crops (rois): it was harvested from keypoints")
    return np.stack(rois, axis=1)


def training_selection(round_group: zarr.Group, frames: np.ndarray, config: SelectionConfig) -> np.ndarray:
    """(len(frames), P, J) bool: the selection stage's rule (`config`) ranked over store-local
    `frames` only, per person over those of them it is present in; an empty joint (NaN
    covariance) is never selected.

    The stored `selected` ranks each joint type over every frame of the round, so held-out frames
    would move the cut between the training frames' selected and unselected joints; ranking here
    keeps them out of the training targets without changing what a harvest stores."""
    return select_per_person(config.rule, config.fraction, *_selection_inputs(round_group, frames, config))


def training_weights(round_group: zarr.Group, frames: np.ndarray, config: SelectionConfig) -> np.ndarray:
    """(len(frames), P, J) float: the selection weights of the stage's rule (`config`, its
    soft_band) ranked over store-local `frames` only, as `training_selection`; 0 where a person is
    absent or a joint empty."""
    return selection_weights_per_person(config.rule, config.fraction, config.soft_band,
                                        *_selection_inputs(round_group, frames, config))


def _selection_inputs(round_group: zarr.Group, frames: np.ndarray,
                      config: SelectionConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The covariances (F, P, J, 3, 3), presence (F, P) and, for heatmap_max, peaks of `frames`."""
    frames = np.asarray(frames, np.int64)
    covariance = np.asarray(read_array(round_group["cov"], frames), np.float64)
    present = present_rows(round_group, frames)
    peaks = read_array(round_group["peaks"], frames) if config.rule == "heatmap_max" else None
    return covariance, present, peaks


@dataclass
class ViewAnnotations:
    """Per row (a present person in a frame, module doc), view and joint: heatmap (u, v) of the
    target in that person's crop, whether it counts and its weight (> 0 exactly where it counts)."""

    frames: np.ndarray  # (N,) store-local frame of each row
    persons: np.ndarray  # (N,) index along the round's person axis
    rois: np.ndarray  # (N, C, 2, 3) image -> heatmap affines of the person's crops (NaN: not in the view)
    uv: np.ndarray  # (N, C, J, 2) heatmap pixels of those crops
    mask: np.ndarray  # (N, C, J) bool
    weight: np.ndarray  # (N, C, J) float32 in [0, 1]: the term's factor in the fine-tuning loss

    @property
    def count(self) -> int:
        return int(self.mask.sum())


def view_annotations(round_group: zarr.Group, rig: CameraGroup, frames: np.ndarray, arm: str,
                     heatmap_size: int, hm_fraction: float = 0.7,
                     weights: np.ndarray | None = None) -> ViewAnnotations:
    """The targets of one arm (module doc) for every present person on store-local `frames` of a
    harvested round. `weights` (len(frames), P, J): the ps-sel selection weights
    (`training_weights`; a bool selection is the hard cut's); None: the round's stored ones."""
    if arm not in ARMS:
        raise ValueError(f"unknown personalisation arm {arm!r}; choose from {', '.join(ARMS)}")
    frames = np.asarray(frames, dtype=np.int64)
    rows, persons = person_rows(round_group, frames)
    rois = every_person_rois(round_group, frames)[rows, persons]

    def of_rows(name: str, dtype) -> np.ndarray:
        return np.asarray(read_array(round_group[name], frames), dtype)[rows, persons]

    joint_weight = None  # (N, J): the ps-sel selection weights, 1 for every other arm
    if arm in ("ps-sel", "ps"):
        uv, mask = project_to_heatmaps(rig, of_rows("mean", np.float64), rois)
        if arm == "ps-sel":
            joint_weight = of_rows("selection_weight", np.float32) if weights is None \
                else np.asarray(weights, np.float32)[rows, persons]
            mask &= joint_weight[:, None] > 0
    else:
        peaks = of_rows("peaks", np.float64)  # (N, C, J, 3)
        uv = apply_affine(rois[:, :, None], peaks[..., :2])
        scores = peaks[..., 2]
        mask = np.isfinite(uv).all(-1) & np.isfinite(scores)
        if arm == "hm-sel":
            num_rows, num_cameras, num_joints = scores.shape
            flat = select_most_confident(-scores.reshape(-1, num_joints), hm_fraction, mask.reshape(-1, num_joints))
            mask &= flat.reshape(num_rows, num_cameras, num_joints)
    inside = (uv >= -0.5).all(-1) & (uv <= heatmap_size - 0.5).all(-1)
    mask &= inside
    weight = mask.astype(np.float32) if joint_weight is None else np.where(mask, joint_weight[:, None], 0.0)
    return ViewAnnotations(frames=frames[rows], persons=persons, rois=rois,
                           uv=np.where(mask[..., None], uv, np.nan), mask=mask, weight=weight.astype(np.float32))

"""Every person in one frame of a multi-camera video: per view, the people of the previous frame
projected from their 3D estimate, and the detector's people where those crops cannot serve (a
view nobody projects into, or one that lost a person projecting into it: `views_to_detect`), the
2D model on each one's crop, its heatmaps and their peaks, one 2D person per crop. People are grouped per
view only, like the 2D keypoints a user brings; the `persons` stage associates them across views
and tracks them (docs/method.md, Several people). A one-subject video session follows its subject
with the 3D tracker instead (tracking.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from harvest_tasks.fusion.peaks import heatmap_peaks
from harvest_tasks.geometry.crops import Roi, heatmap_affine
from harvest_tasks.geometry.crops import crop_images, roi_from_points

CROP_MARGIN = 0.25  # of a projected person's extent on each side, as the one-subject tracker's crops
MIN_PROJECTED_JOINTS = 6  # inside the image, for a projected person to get a crop
# The detector sees the whole image at 224 px: a person far from the camera is a few pixels tall
# to it. Overlapping tiles of this share of the image's shorter side, searched on some frames,
# find them; once associated in 3D, the projected crops follow them in between.
SEARCH_TILE = 0.6
SAME_PERSON = 0.25


def _covered(points: np.ndarray, rois: Sequence[Roi]) -> bool:
    """Whether one of `rois` is centred inside the box of the image points (J, 2)."""
    low, high = np.nanmin(points, axis=0), np.nanmax(points, axis=0)
    return any(low[0] <= roi.x_center <= high[0] and low[1] <= roi.y_center <= high[1] for roi in rois)


def _inside(points: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(..., J) bool: which image points (..., J, 2) (NaN: behind the camera or unknown) lie in a
    (width, height) image."""
    width, height = size
    with np.errstate(invalid="ignore"):
        return np.isfinite(points).all(-1) & (points[..., 0] >= 0) & (points[..., 0] < width) \
            & (points[..., 1] >= 0) & (points[..., 1] < height)


def views_to_detect(expected: Sequence[np.ndarray], seen: Sequence[np.ndarray],
                    sizes: Sequence[tuple[int, int]]) -> np.ndarray:
    """(C,) bool: the views whose projected crops cannot serve, so the detector runs there: no
    expected person projects into the view (MIN_PROJECTED_JOINTS inside its image: no crop to
    make, or no 3D people yet), or one that does was not among the view's 2D people of the previous
    frame (its crop lost it there, as a one-subject tracker's view re-detects). Elsewhere the
    projected crops follow everyone already found, and the tile search finds newcomers.

    expected: per view (P, J, 2) the previous frame's 3D people projected into it; seen: per view
    (P,) bool, whether each person had one of that view's 2D people; sizes: per view (width, height).
    """
    detect = []
    for points, was_seen, size in zip(expected, seen, sizes):
        projects = _inside(points, size).sum(-1) >= MIN_PROJECTED_JOINTS  # (P,)
        detect.append(not projects.any() or bool((projects & ~np.asarray(was_seen, bool)).any()))
    return np.array(detect, bool)


def projected_rois(expected: np.ndarray, size: tuple[int, int], found: Sequence[Roi], up_joints) -> list[Roi]:
    """Crops for the expected people of one view that no detection in `found` covers; each gets
    its own, also where two overlap (one behind the other in this view: two people).

    expected (P, J, 2): people's joints projected into the view (NaN: behind it or unknown); size
    (width, height); up_joints: (lower, upper) joint index lists whose means point up in a crop.
    """
    rois = []
    for points in expected:
        inside = _inside(points, size)
        if inside.sum() < MIN_PROJECTED_JOINTS or _covered(points[inside], found):
            continue
        up = None
        if all(len(index) for index in up_joints) and np.isfinite(points[[*up_joints[0], *up_joints[1]]]).all():
            up = tuple(points[list(index)].mean(axis=0) for index in up_joints)
        roi = roi_from_points(points, CROP_MARGIN, up)
        if roi is not None:
            rois.append(roi)
    return rois


@dataclass
class ViewPeople:
    """One frame's 2D people, per view: one crop each."""

    points: list[np.ndarray]  # per view (K_v, J, 3): x, y image px and heatmap score at each joint's peak
    heatmaps: list[np.ndarray]  # per view (K_v, J, H, W) float32: the 2D model's heatmaps of each crop
    rois: list[np.ndarray]  # per view (K_v, 2, 3): each crop's image -> heatmap affine


def _same_person(roi: Roi, others: Sequence[Roi]) -> bool:
    """Whether `roi` is centred within SAME_PERSON of the larger side from one of `others`' centres.
    The detector's box is the whole body it infers, also from a tile that shows part of it, so a
    person seen whole and in a tile gets two boxes about one centre; a person beside it does not."""
    return any(np.hypot(roi.x_center - other.x_center, roi.y_center - other.y_center)
               < SAME_PERSON * max(roi.side, other.side) for other in others)


def tile_detections(image_rgb: np.ndarray, detector, min_score: float, found: Sequence[Roi]) -> list[Roi]:
    """People the whole-image detections `found` miss: the detector on overlapping square tiles
    (SEARCH_TILE of the shorter side, half a tile apart), best first, none about the centre of
    another or of one of `found` (`_same_person`)."""
    height, width = image_rgb.shape[:2]
    side = int(round(SEARCH_TILE * min(width, height)))
    step = side / 2
    starts = [np.linspace(0, extent - side, int(np.ceil((extent - side) / step)) + 1).round().astype(int)
              for extent in (width, height)]
    corners = [(x0, y0) for y0 in starts[1] for x0 in starts[0]]
    tiles = [np.ascontiguousarray(image_rgb[y0:y0 + side, x0:x0 + side]) for x0, y0 in corners]
    candidates = []
    for (x0, y0), detections in zip(corners, detector.detect_many(tiles, min_score=min_score)):
        for detection in detections:
            roi = detection.to_roi(side, side)
            candidates.append((float(detection.score), Roi(roi.x_center + x0, roi.y_center + y0, roi.side,
                                                           roi.rotation)))
    kept: list[Roi] = []
    for _, roi in sorted(candidates, key=lambda c: -c[0]):
        if not _same_person(roi, [*found, *kept]):
            kept.append(roi)
    return kept


def frame_people(images_bgr: Sequence[np.ndarray], detector, model, joints: Sequence[int], max_people: int,
                 min_score: float = 0.5, expected: Sequence[np.ndarray] | None = None,
                 up_joints: tuple[Sequence[int], Sequence[int]] = ((), ()), search: bool = False,
                 detect: Sequence[bool] | None = None) -> ViewPeople:
    """Per view, the 2D people of one frame, one crop each (the model's channels `joints`, in that
    order), at most `max_people` per view: the detections, best first, in the views of `detect`
    ((C,) bool; None: every view), then crops of the `expected` people (per view (P, J, 2)
    projections of the previous frame's 3D people, in skeleton joint order) that no detection
    covers; with `search`, then people only the detector on tiles of the image finds
    (`tile_detections`), in every view.

    images_bgr: one OpenCV BGR image per view; detector: a `BlazePoseDetector`; model: a
    `HeatmapModel`. The detecting views' images go through the detector in one batch, and all
    views' crops through the model in one batch.
    """
    detect = np.ones(len(images_bgr), bool) if detect is None else np.asarray(detect, bool)
    images_rgb = [cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if detect[view] or search else None
                  for view, image in enumerate(images_bgr)]
    detected = iter(detector.detect_many([images_rgb[view] for view in np.flatnonzero(detect)],
                                         min_score=min_score, max_detections=max_people))
    rois, owners = [], []
    for view, (image, image_rgb) in enumerate(zip(images_bgr, images_rgb)):
        height, width = image.shape[:2]
        found = [detection.to_roi(width, height) for detection in next(detected)] if detect[view] else []
        if expected is not None and len(expected[view]):
            found += projected_rois(expected[view], (width, height), found, up_joints)
        if search and len(found) < max_people:
            found += tile_detections(image_rgb, detector, min_score, found)
        rois += found[:max_people]
        owners += [view] * len(found[:max_people])
    size = model.heatmap_size
    if not rois:
        return ViewPeople([np.zeros((0, len(joints), 3)) for _ in images_bgr],
                          [np.zeros((0, len(joints), size, size), np.float32) for _ in images_bgr],
                          [np.zeros((0, 2, 3)) for _ in images_bgr])
    crops = crop_images([images_bgr[v] for v in owners], rois, model.input_size, swap_red_blue=True)
    heatmaps = model.heatmaps(torch.from_numpy(crops).permute(0, 3, 1, 2).float().div_(255.0))
    heatmaps = heatmaps.float().cpu().numpy()[:, list(joints)]
    affines = np.stack([heatmap_affine(roi, model.heatmap_size, model.heatmap_offset) for roi in rois])
    pixels, scores = heatmap_peaks(heatmaps, affines)
    found_people = np.concatenate([pixels, scores[..., None]], axis=-1)
    owners = np.asarray(owners)
    views = range(len(images_bgr))
    return ViewPeople([found_people[owners == view] for view in views], [heatmaps[owners == view] for view in views],
                      [affines[owners == view] for view in views])

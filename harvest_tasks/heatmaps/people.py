"""Every person in one frame of a multi-camera video: per view, the detector's people, the 2D model
on each one's crop and its heatmap peaks, one 2D person per detection. People are grouped per
view only, like the 2D keypoints a user brings; the `persons` stage associates them across views
(docs/method.md, Several people). A one-subject video session follows its subject with the 3D
tracker instead (tracking.py).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
import torch

from harvest_tasks.fusion.peaks import heatmap_peaks
from harvest_tasks.geometry.crops import heatmap_affine
from harvest_tasks.heatmaps.tracking import crop_images


def frame_people(images_bgr: Sequence[np.ndarray], detector, model, joints: Sequence[int], max_people: int,
                 min_score: float = 0.5) -> list[np.ndarray]:
    """Per view, the (K_v, J, 3) 2D people of one frame: x, y image pixels and the heatmap score of
    the model's channels `joints` (in that order), at most `max_people` per view, best detection first.

    images_bgr: one OpenCV BGR image per view; detector: a `BlazePoseDetector`; model: a
    `HeatmapModel`. All views' crops go through the model in one batch.
    """
    rois, owners = [], []
    for view, image in enumerate(images_bgr):
        height, width = image.shape[:2]
        for detection in detector.detect(cv2.cvtColor(image, cv2.COLOR_BGR2RGB), min_score=min_score,
                                         max_detections=max_people):
            rois.append(detection.to_roi(width, height))
            owners.append(view)
    people = [np.zeros((0, len(joints), 3)) for _ in images_bgr]
    if not rois:
        return people
    crops = crop_images([images_bgr[v] for v in owners], rois, model.input_size, swap_red_blue=True)
    heatmaps = model.heatmaps(torch.from_numpy(crops).permute(0, 3, 1, 2).float().div_(255.0))
    heatmaps = heatmaps.float().cpu().numpy()[:, list(joints)]
    affines = np.stack([heatmap_affine(roi, model.heatmap_size, model.heatmap_offset) for roi in rois])
    pixels, scores = heatmap_peaks(heatmaps, affines)
    found = np.concatenate([pixels, scores[..., None]], axis=-1)
    owners = np.asarray(owners)
    return [found[owners == view] for view in range(len(images_bgr))]

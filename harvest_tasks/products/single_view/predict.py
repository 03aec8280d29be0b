"""Single-image prediction: find the person (BlazePose detector, or a given ROI), crop, predict."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from storage_schemas.errors import HarvestError
from harvest_tasks.geometry.crops import Roi
from harvest_tasks.products.single_view.train import load_single_view

__all__ = ["parse_roi", "predict_image_file"]


def parse_roi(text: str) -> Roi:
    """'X,Y,SIDE[,ROTATION_RAD]' (image pixels: the crop's centre and side); finite numbers, SIDE > 0
    (a NaN would reach the crop's affine warp, an infinity the JSON as `Infinity`)."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) not in (3, 4):
        raise HarvestError(f"--roi {text}: expected X,Y,SIDE[,ROTATION] (numbers, SIDE > 0)")
    for name, value in zip(("X", "Y", "SIDE", "ROTATION"), values):
        if not math.isfinite(value):
            raise HarvestError(f"--roi {text}: {name} must be a finite number, got {value}")
    if values[2] <= 0:
        raise HarvestError(f"--roi {text}: SIDE must be positive, got {values[2]:g}")
    return Roi(*values)


def predict_image_file(image_path: str | Path, model_path: str | Path, roi: Roi | None = None) -> dict:
    """Joints of the person in one image: {"joint_names", "roi", "joints": (J, 3) x, y image pixels,
    z depth relative to the root in world units}."""
    predictor = load_single_view(model_path)
    image = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
    if image is None:
        raise HarvestError(f"cannot read image {image_path}")
    rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if roi is None:
        from harvest_tasks.heatmaps.shared_models import load_detector

        detections = load_detector().detect(rgb)
        if not detections:
            raise HarvestError(f"no person detected in {image_path}; give the crop with --roi X,Y,SIDE")
        height, width = rgb.shape[:2]
        roi = detections[0].to_roi(width, height)
    joints = predictor.predict_image(rgb, roi)
    return {"image": str(image_path), "joint_names": list(predictor.joint_names),
            "roi": [roi.x_center, roi.y_center, roi.side, roi.rotation],
            "joints": np.round(joints, 4).tolist()}

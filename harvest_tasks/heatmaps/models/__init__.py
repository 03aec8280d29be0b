"""Pretrained 2D pose networks (MediaPipe BlazePose converted from TFLite to PyTorch).

Quick start::

    from harvest_tasks.heatmaps.models import BlazePoseLandmark, BlazePoseDetector, coco17_heatmaps

    det = BlazePoseDetector.from_pretrained().eval()      # fetches mediapipe==0.10.21 once
    net = BlazePoseLandmark.from_pretrained().eval()
    d = det.detect(image_rgb)[0]                           # normalised image coords
    roi = d.to_roi(w, h)
    out = net(to_input_tensor(crop_roi(image_rgb, roi, INPUT_SIZE)))   # (B,3,256,256) RGB in [0,1]
    hm17 = coco17_heatmaps(out["heatmap_logits"])          # (B,17,64,64) logits

Files live in ``$HARVEST_CACHE`` (default ``~/.cache/harvest``); see :mod:`.fetch`.
"""

from harvest_tasks.geometry.crops import Roi, crop_roi, project_to_image

from .blazepose import (
    BLAZEPOSE_LANDMARK_NAMES,
    COCO17_FROM_BLAZEPOSE,
    COCO17_NAMES,
    INPUT_SIZE,
    BlazePoseLandmark,
    coco17_heatmaps,
    coco17_landmarks,
    heatmap_argmax,
    to_input_tensor,
)
from .blazepose_detector import BlazePoseDetector, PoseDetection, letterbox, ssd_anchors, weighted_nms
from harvest_tasks.cache_dir import cache_root

from .cache import FetchError, IntegrityError, ModelError
from .fetch import ModelFiles, load_spec, load_state_dict, pull_demo_video, pull_models
from .tflite_torch import TFLiteModule

__all__ = [
    "BLAZEPOSE_LANDMARK_NAMES", "COCO17_FROM_BLAZEPOSE", "COCO17_NAMES", "INPUT_SIZE",
    "BlazePoseLandmark", "BlazePoseDetector", "PoseDetection", "Roi", "TFLiteModule",
    "coco17_heatmaps", "coco17_landmarks", "crop_roi", "heatmap_argmax", "project_to_image",
    "to_input_tensor", "letterbox", "ssd_anchors", "weighted_nms",
    "ModelError", "FetchError", "IntegrityError", "ModelFiles", "cache_root",
    "pull_models", "pull_demo_video", "load_spec", "load_state_dict",
]

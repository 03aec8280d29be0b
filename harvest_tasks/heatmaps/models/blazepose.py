"""BlazePose (MediaPipe ``pose_landmark_{lite,full,heavy}``) as a fine-tunable PyTorch module.

The three variants (:data:`BLAZEPOSE_VARIANTS`) are one family at three sizes with the same
input, outputs and output tensor names; only the converted graph and its weights differ.

The network is the original TFLite graph executed by
:class:`~harvest_tasks.heatmaps.models.tflite_torch.TFLiteModule` (weights converted
to trainable parameters), so outputs match TFLite/OpenCV to float precision.

Input: ``(B, 3, 256, 256)`` RGB float in ``[0, 1]`` -- a person crop (MediaPipe
feeds a rotated square ROI, 1.25x the detector's body box; see
:func:`harvest_tasks.geometry.crops.crop_roi` / :mod:`harvest_tasks.heatmaps.models.blazepose_detector`).

Outputs of :meth:`BlazePoseLandmark.forward` (dict):

* ``landmarks`` ``(B, 39, 5)``: x, y (crop pixels, 0..256), z (same scale,
  relative to hips), visibility logit, presence logit.  The first 33 are the
  BlazePose body landmarks, the last 6 auxiliary ROI points.
* ``heatmap_logits`` ``(B, 39, 64, 64)`` NCHW, one channel per landmark.
* ``segmentation_logits`` ``(B, 1, 256, 256)``.
* ``world_landmarks`` ``(B, 39, 3)`` metres, hip-centred.
* ``pose_presence`` ``(B,)`` probability (already through a sigmoid in the graph).

:class:`BlazePoseHeatmaps` is the same network returning only its COCO-17 heatmap logits
``(B, 17, 64, 64)``: the heatmap model the pipeline runs (``blazepose-full`` by default).
"""

from __future__ import annotations

from typing import Iterable, Mapping

import numpy as np
import torch

from .tflite_torch import TFLiteModule

__all__ = [
    "BLAZEPOSE_LANDMARK_NAMES",
    "BLAZEPOSE_VARIANTS",
    "COCO17_FROM_BLAZEPOSE",
    "COCO17_NAMES",
    "NUM_LANDMARKS",
    "NUM_BODY_LANDMARKS",
    "INPUT_SIZE",
    "HEATMAP_SIZE",
    "BlazePoseLandmark",
    "BlazePoseHeatmaps",
    "coco17_heatmaps",
    "coco17_landmarks",
    "heatmap_argmax",
    "to_input_tensor",
]

INPUT_SIZE = 256
HEATMAP_SIZE = 64
NUM_LANDMARKS = 39  # 33 body + 6 auxiliary
NUM_BODY_LANDMARKS = 33

BLAZEPOSE_LANDMARK_NAMES = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye",
    "right_eye_outer", "left_ear", "right_ear", "mouth_left", "mouth_right", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_pinky",
    "right_pinky", "left_index", "right_index", "left_thumb", "right_thumb", "left_hip",
    "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle", "left_heel",
    "right_heel", "left_foot_index", "right_foot_index",
)
COCO17_NAMES = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip",
    "left_knee", "right_knee", "left_ankle", "right_ankle",
)
# BlazePose landmark index of each COCO-17 keypoint (COCO order)
COCO17_FROM_BLAZEPOSE = (0, 2, 5, 7, 8, 11, 12, 13, 14, 15, 16, 23, 24, 25, 26, 27, 28)

# Registry spec -> its converted landmark model in the cache (a key of fetch.MODEL_MEMBERS).
# Lite 2.8 MB, full 6.4 MB, heavy 27.7 MB of .tflite; see docs/method.md for their cost per crop.
BLAZEPOSE_VARIANTS = {
    "blazepose-lite": "pose_landmark_lite",
    "blazepose-full": "pose_landmark_full",
    "blazepose-heavy": "pose_landmark_heavy",
}

# friendly name -> TFLite output tensor name, the same in every variant's .tflite
_OUTPUTS = {
    "landmarks": "Identity",
    "pose_presence": "Identity_1",
    "segmentation_logits": "Identity_2",
    "heatmap_logits": "Identity_3",
    "world_landmarks": "Identity_4",
}


class BlazePoseLandmark(TFLiteModule):
    """A BlazePose landmark network (full unless built from another variant's files, see
    ``from_pretrained``); its state dict is the converted ``.pt`` as is."""

    cached_name = "pose_landmark_full"

    def __init__(self, spec: Mapping, state_dict: Mapping[str, torch.Tensor] | None = None):
        super().__init__(spec, state_dict)
        missing = set(_OUTPUTS.values()) - set(self.output_names)
        if missing:
            raise ValueError(f"spec is not a BlazePose landmark graph (missing outputs {sorted(missing)})")

    def forward(self, x: torch.Tensor, outputs: Iterable[str] | None = None) -> dict[str, torch.Tensor]:  # type: ignore[override]
        if x.dim() != 4 or x.shape[1] != 3 or x.shape[2:] != (INPUT_SIZE, INPUT_SIZE):
            raise ValueError(f"expected (B, 3, {INPUT_SIZE}, {INPUT_SIZE}) RGB in [0, 1], got {tuple(x.shape)}")
        names = list(_OUTPUTS) if outputs is None else list(outputs)
        unknown = [n for n in names if n not in _OUTPUTS]
        if unknown:
            raise KeyError(f"unknown outputs {unknown}; choose from {list(_OUTPUTS)}")
        raw = super().forward(x, outputs=[_OUTPUTS[n] for n in names])
        b = x.shape[0]
        out: dict[str, torch.Tensor] = {}
        for n in names:
            v = raw[_OUTPUTS[n]]
            if n == "landmarks":
                v = v.reshape(b, NUM_LANDMARKS, 5)
            elif n == "world_landmarks":
                v = v.reshape(b, NUM_LANDMARKS, 3)
            elif n == "pose_presence":
                v = v.reshape(b)
            out[n] = v
        return out


class BlazePoseHeatmaps(BlazePoseLandmark):
    """A BlazePose landmark network whose forward returns its COCO-17 heatmap logits (B, 17, 64, 64).

    Same parameters (and state-dict keys) as `BlazePoseLandmark`, so fine-tuned weights saved from
    either load into the other."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        return coco17_heatmaps(super().forward(x, outputs=["heatmap_logits"])["heatmap_logits"])


def coco17_heatmaps(heatmap_logits: torch.Tensor) -> torch.Tensor:
    """``(B, 39, H, W)`` BlazePose heatmaps -> ``(B, 17, H, W)`` in COCO-17 order."""
    idx = torch.as_tensor(COCO17_FROM_BLAZEPOSE, device=heatmap_logits.device)
    return heatmap_logits.index_select(1, idx)


def coco17_landmarks(landmarks: torch.Tensor) -> torch.Tensor:
    """``(B, 39, C)`` BlazePose landmarks -> ``(B, 17, C)`` in COCO-17 order."""
    idx = torch.as_tensor(COCO17_FROM_BLAZEPOSE, device=landmarks.device)
    return landmarks.index_select(1, idx)


def heatmap_argmax(heatmaps: torch.Tensor, input_size: int = INPUT_SIZE) -> torch.Tensor:
    """Per-channel argmax ``(B, K, 2)`` as (x, y) in input-crop pixels (cell centres)."""
    b, k, h, w = heatmaps.shape
    flat = heatmaps.reshape(b, k, h * w).argmax(-1)
    ys, xs = flat // w, flat % w
    return torch.stack(((xs + 0.5) * (input_size / w), (ys + 0.5) * (input_size / h)), -1)


def to_input_tensor(crops_rgb: np.ndarray) -> torch.Tensor:
    """``(B, H, W, 3)`` or ``(H, W, 3)`` uint8 RGB crops -> ``(B, 3, H, W)`` float in [0, 1]."""
    a = np.asarray(crops_rgb)
    if a.ndim == 3:
        a = a[None]
    if a.dtype == np.uint8:
        a = a.astype(np.float32) / 255.0
    return torch.from_numpy(np.ascontiguousarray(a.transpose(0, 3, 1, 2), dtype=np.float32))

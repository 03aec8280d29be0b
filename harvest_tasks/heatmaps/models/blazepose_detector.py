"""BlazePose person detector (MediaPipe ``pose_detection.tflite``) in PyTorch.

Pipeline, as MediaPipe's ``pose_detection_cpu.pbtxt`` (mediapipe 0.10.x):

1. letterbox the image into 224x224 (square ROI of side ``max(W, H)`` centred
   on the image, zero border), RGB scaled to ``[-1, 1]``  -- :func:`letterbox`;
2. the network -> 2254 raw box regressors ``(x, y, w, h, 4 keypoints x/y)`` in
   224-pixel units relative to SSD anchors, plus one score logit per anchor;
3. decode against the SSD anchors (:func:`ssd_anchors`; 5 layers, strides
   8/16/32/32/32, fixed anchor size), sigmoid scores (clipped at +-100),
   keep scores >= ``min_score``  -- :func:`decode_detections`;
4. weighted non-max suppression, IoU > 0.3  -- :func:`weighted_nms`;
5. remove the letterbox  -- coordinates normalised to the original image.

Keypoints of each detection: 0 mid-hip centre, 1 full-body size/rotation
point, 2 mid-shoulder centre, 3 upper-body size/rotation point.
:meth:`PoseDetection.to_roi` gives the rotated square crop for
:class:`~harvest_tasks.heatmaps.models.blazepose.BlazePoseLandmark` (MediaPipe's
``pose_detection_to_roi``: keypoints 0 -> 1, target angle 90 deg, scale 1.25).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import torch

from harvest_tasks.geometry.crops import Roi, crop_roi

from .tflite_torch import TFLiteModule

__all__ = [
    "DETECTOR_INPUT_SIZE",
    "NUM_ANCHORS",
    "BlazePoseDetector",
    "PoseDetection",
    "ssd_anchors",
    "decode_detections",
    "weighted_nms",
    "letterbox",
]

DETECTOR_INPUT_SIZE = 224
NUM_ANCHORS = 2254
NUM_DET_KEYPOINTS = 4


def ssd_anchors(
    input_size: int = DETECTOR_INPUT_SIZE,
    strides: Sequence[int] = (8, 16, 32, 32, 32),
    min_scale: float = 0.1484375,
    max_scale: float = 0.75,
    anchor_offset: float = 0.5,
    aspect_ratios: Sequence[float] = (1.0,),
    interpolated_scale_aspect_ratio: float = 1.0,
    fixed_anchor_size: bool = True,
) -> np.ndarray:
    """MediaPipe ``SsdAnchorsCalculator`` -> ``(N, 4)`` float32 (x_center, y_center, w, h), normalised."""
    n = len(strides)

    def scale_of(i: int) -> float:
        return (min_scale + max_scale) * 0.5 if n == 1 else min_scale + (max_scale - min_scale) * i / (n - 1.0)

    anchors = []
    layer = 0
    while layer < n:
        ratios, scales = [], []
        last = layer
        while last < n and strides[last] == strides[layer]:  # same-stride layers share a grid
            s = scale_of(last)
            for r in aspect_ratios:
                ratios.append(r)
                scales.append(s)
            if interpolated_scale_aspect_ratio > 0:
                s_next = 1.0 if last == n - 1 else scale_of(last + 1)
                scales.append(math.sqrt(s * s_next))
                ratios.append(interpolated_scale_aspect_ratio)
            last += 1
        hs = [s / math.sqrt(r) for s, r in zip(scales, ratios)]
        ws = [s * math.sqrt(r) for s, r in zip(scales, ratios)]
        fm = math.ceil(input_size / strides[layer])
        for y in range(fm):
            for x in range(fm):
                for a in range(len(hs)):
                    cx, cy = (x + anchor_offset) / fm, (y + anchor_offset) / fm
                    w, h = (1.0, 1.0) if fixed_anchor_size else (ws[a], hs[a])
                    anchors.append((cx, cy, w, h))
        layer = last
    return np.asarray(anchors, np.float32)


def decode_boxes(raw: torch.Tensor, anchors: torch.Tensor, scale: float = DETECTOR_INPUT_SIZE) -> tuple[torch.Tensor, torch.Tensor]:
    """Raw ``(..., N, 12)`` regressors -> boxes ``(..., N, 4)`` (xmin, ymin, xmax, ymax) and keypoints ``(..., N, 4, 2)``.

    Differentiable (plain tensor arithmetic); coordinates normalised to the 224x224 input.
    """
    ax, ay, aw, ah = anchors.unbind(-1)
    xc = raw[..., 0] / scale * aw + ax
    yc = raw[..., 1] / scale * ah + ay
    w = raw[..., 2] / scale * aw
    h = raw[..., 3] / scale * ah
    boxes = torch.stack((xc - w / 2, yc - h / 2, xc + w / 2, yc + h / 2), -1)
    kp = raw[..., 4:4 + 2 * NUM_DET_KEYPOINTS].reshape(*raw.shape[:-1], NUM_DET_KEYPOINTS, 2)
    kx = kp[..., 0] / scale * aw[..., None] + ax[..., None]
    ky = kp[..., 1] / scale * ah[..., None] + ay[..., None]
    return boxes, torch.stack((kx, ky), -1)


@dataclass(frozen=True)
class PoseDetection:
    score: float
    box: np.ndarray  # (4,) xmin, ymin, xmax, ymax -- normalised image coordinates
    keypoints: np.ndarray  # (4, 2) x, y -- normalised image coordinates

    def to_roi(self, image_width: int, image_height: int, scale: float = 1.25,
               start: int = 0, end: int = 1, target_angle: float = math.pi / 2) -> Roi:
        """Rotated square body ROI in image pixels (MediaPipe ``PoseDetectionToRoi``)."""
        x0, y0 = self.keypoints[start] * (image_width, image_height)
        x1, y1 = self.keypoints[end] * (image_width, image_height)
        side = 2.0 * math.hypot(x1 - x0, y1 - y0) * scale
        rot = target_angle - math.atan2(-(y1 - y0), x1 - x0)
        rot = rot - 2 * math.pi * math.floor((rot + math.pi) / (2 * math.pi))  # to [-pi, pi)
        return Roi(float(x0), float(y0), float(side), float(rot))


def decode_detections(raw_boxes: np.ndarray | torch.Tensor, score_logits: np.ndarray | torch.Tensor,
                      anchors: np.ndarray | None = None, min_score: float = 0.5,
                      score_clip: float = 100.0) -> list[PoseDetection]:
    """One image's ``(N, 12)`` regressors + ``(N,)`` logits -> detections above ``min_score``
    (normalised to the 224x224 network input; no NMS)."""
    raw = torch.as_tensor(np.asarray(raw_boxes.detach().cpu() if isinstance(raw_boxes, torch.Tensor) else raw_boxes),
                          dtype=torch.float32)
    logits = torch.as_tensor(np.asarray(score_logits.detach().cpu() if isinstance(score_logits, torch.Tensor)
                                        else score_logits), dtype=torch.float32).reshape(-1)
    anc = torch.from_numpy(ssd_anchors() if anchors is None else anchors)
    boxes, kps = decode_boxes(raw, anc)
    scores = torch.sigmoid(logits.clamp(-score_clip, score_clip))
    w, h = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
    keep = (scores >= min_score) & (w >= 0) & (h >= 0)  # NaN compares false
    idx = torch.nonzero(keep).reshape(-1).tolist()
    return [PoseDetection(float(scores[i]), boxes[i].numpy().astype(np.float64), kps[i].numpy().astype(np.float64))
            for i in idx]


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    if a[0] > b[2] or b[0] > a[2] or a[1] > b[3] or b[1] > a[3]:
        return 0.0
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def weighted_nms(dets: Sequence[PoseDetection], iou_threshold: float = 0.3,
                 max_detections: int | None = None) -> list[PoseDetection]:
    """MediaPipe ``NonMaxSuppressionCalculator`` with ``algorithm: WEIGHTED``.

    Each cluster (IoU > threshold with the best remaining detection, itself
    included) is replaced by the score-weighted mean of its boxes and
    keypoints; the cluster keeps the best score.
    """
    remaining = sorted(dets, key=lambda d: -d.score)
    out: list[PoseDetection] = []
    while remaining and (max_detections is None or len(out) < max_detections):
        best = remaining[0]
        cand, rest = [], []
        for d in remaining:
            (cand if _iou(d.box, best.box) > iou_threshold else rest).append(d)
        if cand:
            w = np.array([d.score for d in cand])
            box = (np.stack([d.box for d in cand]) * w[:, None]).sum(0) / w.sum()
            kps = (np.stack([d.keypoints for d in cand]) * w[:, None, None]).sum(0) / w.sum()
            out.append(PoseDetection(best.score, box, kps))
        else:
            out.append(best)
        if len(rest) == len(remaining):
            break
        remaining = rest
    return out


def letterbox(image_rgb: np.ndarray, size: int = DETECTOR_INPUT_SIZE) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """``HxWx3`` uint8 RGB -> ``(size, size, 3)`` uint8 letterboxed + padding (left, top, right, bottom), normalised."""
    h, w = image_rgb.shape[:2]
    side = max(w, h)
    img = crop_roi(image_rgb, Roi(w / 2.0, h / 2.0, float(side)), size=size, border="zero")
    px = (1.0 - w / side) / 2.0
    py = (1.0 - h / side) / 2.0
    return img, (px, py, px, py)


def _remove_letterbox(d: PoseDetection, pad: tuple[float, float, float, float]) -> PoseDetection:
    l, t, r, b = pad
    sx, sy = 1.0 - l - r, 1.0 - t - b
    box = np.array([(d.box[0] - l) / sx, (d.box[1] - t) / sy, (d.box[2] - l) / sx, (d.box[3] - t) / sy])
    kps = np.stack([(d.keypoints[:, 0] - l) / sx, (d.keypoints[:, 1] - t) / sy], -1)
    return PoseDetection(d.score, box, kps)


class BlazePoseDetector(TFLiteModule):
    """Converted ``pose_detection.tflite``; its state dict is the cached ``.pt`` as is.

    ``forward(x)`` with ``x`` ``(B, 3, 224, 224)`` RGB in ``[-1, 1]`` returns
    ``{"raw_boxes": (B, 2254, 12), "score_logits": (B, 2254)}``;
    :meth:`detect` runs the full MediaPipe pipeline on an RGB image.
    """

    cached_name = "pose_detection"

    def __init__(self, spec: Mapping, state_dict: Mapping[str, torch.Tensor] | None = None):
        super().__init__(spec, state_dict)
        if set(self.output_names) != {"Identity", "Identity_1"}:
            raise ValueError(f"spec is not the BlazePose detector (outputs {self.output_names})")
        self.register_buffer("anchors", torch.from_numpy(ssd_anchors()), persistent=False)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:  # type: ignore[override]
        if x.dim() != 4 or x.shape[1] != 3 or x.shape[2:] != (DETECTOR_INPUT_SIZE, DETECTOR_INPUT_SIZE):
            raise ValueError(f"expected (B, 3, 224, 224) RGB in [-1, 1], got {tuple(x.shape)}")
        raw = super().forward(x)
        return {"raw_boxes": raw["Identity"], "score_logits": raw["Identity_1"].reshape(x.shape[0], -1)}

    @staticmethod
    def preprocess(image_rgb: np.ndarray) -> tuple[torch.Tensor, tuple[float, float, float, float]]:
        """uint8 RGB image -> ``(1, 3, 224, 224)`` tensor in [-1, 1] + letterbox padding."""
        img, pad = letterbox(image_rgb)
        x = torch.from_numpy(img.astype(np.float32) / 127.5 - 1.0).permute(2, 0, 1)[None].contiguous()
        return x, pad

    @torch.no_grad()
    def detect(self, image_rgb: np.ndarray, min_score: float = 0.5, iou_threshold: float = 0.3,
               max_detections: int | None = None) -> list[PoseDetection]:
        """Detections in normalised coordinates of ``image_rgb``, best first.

        ``min_score`` 0.5 is MediaPipe Pose's default ``min_detection_confidence``
        (the bare ``pose_detection_cpu`` graph decodes at 0.2).
        """
        return self.detect_many([image_rgb], min_score, iou_threshold, max_detections)[0]

    @torch.no_grad()
    def detect_many(self, images_rgb: Sequence[np.ndarray], min_score: float = 0.5, iou_threshold: float = 0.3,
                    max_detections: int | None = None) -> list[list[PoseDetection]]:
        """`detect` of several RGB images, through the network in one batch."""
        if not len(images_rgb):
            return []
        inputs, pads = zip(*(self.preprocess(image) for image in images_rgb))
        p = next(self.parameters())
        out = self(torch.cat(inputs).to(p.device, p.dtype))
        anchors = self.anchors.cpu().numpy()
        found = []
        for index, pad in enumerate(pads):
            dets = decode_detections(out["raw_boxes"][index], out["score_logits"][index], anchors, min_score=min_score)
            found.append([_remove_letterbox(d, pad) for d in weighted_nms(dets, iou_threshold, max_detections)])
        return found

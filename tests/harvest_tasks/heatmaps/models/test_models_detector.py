"""BlazePose detector: network parity with LiteRT, SSD anchors, decoding, weighted NMS."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from tests.conftest import skip_or_fail
from harvest_tasks.geometry.crops import crop_roi, project_to_image
from harvest_tasks.heatmaps.models.blazepose import INPUT_SIZE, BlazePoseLandmark, to_input_tensor
from harvest_tasks.heatmaps.models.blazepose_detector import (
    NUM_ANCHORS,
    BlazePoseDetector,
    PoseDetection,
    decode_boxes,
    decode_detections,
    ssd_anchors,
    weighted_nms,
)
from harvest_tasks.heatmaps.models.cache import FetchError
from harvest_tasks.heatmaps.models.fetch import pull_demo_video, pull_models

# ai-edge-litert 2.3.0 (XNNPACK) on BlazePoseDetector.preprocess(cam01 frame 0):
# the six best anchors, their score logits and raw regressors.
LITERT_TOP = [361, 1664, 363, 417, 1636, 305]
LITERT_LOGITS = [2.7198, 2.3284, 1.4141, 0.9039, 0.7978, 0.5724]
LITERT_BOXES = [
    [1.477, 0.327, 44.753, 44.753, -2.341, 34.87, 3.765, -15.299, 1.591, 5.201, 7.17, -34.407],
    [-2.802, -3.921, 44.867, 44.836, -6.973, 30.137, 0.067, -19.706, -2.61, 0.774, 2.721, -38.1],
    [-6.517, 0.554, 44.762, 44.762, -10.798, 34.887, -4.27, -14.954, -6.584, 5.377, -0.472, -34.715],
    [1.434, -6.72, 44.73, 44.73, -2.315, 27.216, 4.312, -23.254, 1.442, -2.207, 7.209, -41.276],
    [-2.279, 10.509, 44.87, 44.839, -6.509, 46.385, -0.591, -4.617, -2.549, 16.23, 2.593, -25.104],
    [1.19, 7.076, 44.758, 44.758, -2.607, 42.42, 3.352, -7.94, 1.239, 12.392, 6.557, -27.483],
]


@pytest.fixture(scope="module")
def files():
    try:
        return pull_models()
    except FetchError as exc:
        skip_or_fail(f"cannot download mediapipe wheel: {exc}")


@pytest.fixture(scope="module")
def detector(files):
    f = files["pose_detection"]
    return BlazePoseDetector.from_files(f.spec, f.state_dict).eval()


@pytest.fixture(scope="module")
def frame0():
    try:
        path = pull_demo_video("cam01")
    except FetchError as exc:
        skip_or_fail(f"cannot download pose2sim wheel: {exc}")
    cap = cv2.VideoCapture(str(path))
    ok, frame = cap.read()
    cap.release()
    assert ok
    return cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)


@pytest.fixture(scope="module", params=["contiguous", "channels_last"])
def net_out(request, files, frame0):
    """The network's outputs on frame 0, with the weights in either memory layout (the shared
    detector runs channels-last on a CPU, harvest_tasks/heatmaps/shared_models.py)."""
    f = files["pose_detection"]
    detector = BlazePoseDetector.from_files(f.spec, f.state_dict).eval()
    if request.param == "channels_last":
        detector.channels_last()
    x, _ = detector.preprocess(frame0)
    with torch.inference_mode():
        out = detector(x)
    return x, {k: v[0].numpy() for k, v in out.items()}


def test_network_matches_litert_golden(net_out):
    _, out = net_out
    assert out["raw_boxes"].shape == (NUM_ANCHORS, 12)
    assert out["score_logits"].shape == (NUM_ANCHORS,)
    top = np.argsort(-out["score_logits"])[: len(LITERT_TOP)]
    assert top.tolist() == LITERT_TOP
    np.testing.assert_allclose(out["score_logits"][LITERT_TOP], LITERT_LOGITS, atol=2e-3)
    np.testing.assert_allclose(out["raw_boxes"][LITERT_TOP], LITERT_BOXES, atol=5e-3)


def test_network_matches_litert_live(files, net_out):
    from ai_edge_litert.interpreter import Interpreter

    x, out = net_out
    it = Interpreter(model_path=str(files["pose_detection"].tflite))
    it.allocate_tensors()
    it.set_tensor(it.get_input_details()[0]["index"], x.numpy().transpose(0, 2, 3, 1).copy())
    it.invoke()
    ref = {d["name"]: it.get_tensor(d["index"])[0] for d in it.get_output_details()}
    assert np.abs(out["raw_boxes"] - ref["Identity"]).max() < 5e-3
    assert np.abs(out["score_logits"] - ref["Identity_1"][:, 0]).max() < 2e-3


def test_ssd_anchors_layout():
    a = ssd_anchors()
    assert a.shape == (NUM_ANCHORS, 4)
    # stride 8: 28x28 grid, 2 anchors per cell (aspect 1 + interpolated scale)
    np.testing.assert_allclose(a[0], [0.5 / 28, 0.5 / 28, 1, 1])
    np.testing.assert_allclose(a[1], a[0])
    np.testing.assert_allclose(a[2], [1.5 / 28, 0.5 / 28, 1, 1])
    # stride 16 starts after 28*28*2, stride 32 (3 layers merged: 6 per cell) after 14*14*2 more
    np.testing.assert_allclose(a[1568], [0.5 / 14, 0.5 / 14, 1, 1])
    np.testing.assert_allclose(a[1568 + 392], [0.5 / 7, 0.5 / 7, 1, 1])
    np.testing.assert_allclose(a[1568 + 392 + 5], [0.5 / 7, 0.5 / 7, 1, 1])
    np.testing.assert_allclose(a[-1], [6.5 / 7, 6.5 / 7, 1, 1])
    # non-fixed sizes follow SsdAnchorsCalculator's scale ramp
    b = ssd_anchors(fixed_anchor_size=False)
    np.testing.assert_allclose(b[0, 2:], [0.1484375, 0.1484375], rtol=1e-6)
    s0, s1 = 0.1484375, 0.1484375 + (0.75 - 0.1484375) / 4
    np.testing.assert_allclose(b[1, 2:], [math.sqrt(s0 * s1)] * 2, rtol=1e-6)


def test_decode_boxes_against_hand_computation():
    anchors = torch.tensor([[0.25, 0.5, 1.0, 1.0]])
    raw = torch.zeros(1, 12)
    raw[0, :4] = torch.tensor([22.4, -11.2, 44.8, 22.4])  # dx=+0.1, dy=-0.05, w=0.2, h=0.1
    raw[0, 4:6] = torch.tensor([0.0, 22.4])
    boxes, kps = decode_boxes(raw, anchors)
    torch.testing.assert_close(boxes[0], torch.tensor([0.25, 0.40, 0.45, 0.50]))
    torch.testing.assert_close(kps[0, 0], torch.tensor([0.25, 0.6]))
    dets = decode_detections(raw.numpy(), np.array([0.0]), anchors.numpy(), min_score=0.5)
    assert len(dets) == 1
    assert dets[0].score == pytest.approx(0.5)
    assert decode_detections(raw.numpy(), np.array([-0.1]), anchors.numpy(), min_score=0.5) == []
    raw[0, 2] = -1.0  # negative width -> dropped, as MediaPipe does
    assert decode_detections(raw.numpy(), np.array([5.0]), anchors.numpy(), min_score=0.5) == []


def test_weighted_nms():
    kp = np.zeros((4, 2))
    a = PoseDetection(0.9, np.array([0.0, 0.0, 1.0, 1.0]), kp + 1.0)
    b = PoseDetection(0.6, np.array([0.1, 0.0, 1.1, 1.0]), kp + 2.0)  # IoU 0.82 with a
    c = PoseDetection(0.8, np.array([2.0, 2.0, 3.0, 3.0]), kp)  # separate
    out = weighted_nms([b, c, a])
    assert [d.score for d in out] == [0.9, 0.8]
    np.testing.assert_allclose(out[0].box, [0.04, 0.0, 1.04, 1.0])
    np.testing.assert_allclose(out[0].keypoints, kp + (0.9 * 1 + 0.6 * 2) / 1.5)
    np.testing.assert_allclose(out[1].box, c.box)
    assert len(weighted_nms([a, b, c], max_detections=1)) == 1


def test_detect_then_landmarks_on_real_frame(detector, files, frame0):
    h, w = frame0.shape[:2]
    dets = detector.detect(frame0)
    assert len(dets) == 1
    d = dets[0]
    assert d.score > 0.9
    hip = d.keypoints[0] * (w, h)
    assert 0 < hip[0] < w
    assert 0 < hip[1] < h
    roi = d.to_roi(w, h)
    assert 0.3 * h < roi.side < 1.0 * h
    assert abs(roi.rotation) < 0.5  # standing person
    lm_model = BlazePoseLandmark.from_files(files["pose_landmark_full"].spec, files["pose_landmark_full"].state_dict)
    with torch.inference_mode():
        out = lm_model.eval()(to_input_tensor(crop_roi(frame0, roi, INPUT_SIZE)))
    assert float(out["pose_presence"][0]) > 0.9
    xy = project_to_image(out["landmarks"][0, :33, :2], roi, INPUT_SIZE)
    nose, l_hip, r_hip = xy[0], xy[23], xy[24]
    assert nose[1] < min(l_hip[1], r_hip[1])
    np.testing.assert_allclose((l_hip + r_hip) / 2, hip, atol=0.05 * roi.side)

"""BlazePose landmark network in PyTorch vs. OpenCV DNN running the original .tflite.

Real inputs: frames of the Pose2Sim demo video (pose2sim==0.10.49 wheel), person
crops resized to 256x256.  Models and video come through the harvest cache
(``$HARVEST_CACHE``); the tests skip only when the wheels cannot be downloaded.
"""

from __future__ import annotations

import io

import cv2
import numpy as np
import pytest
import torch

from tests.conftest import skip_or_fail
from harvest_tasks.geometry.crops import Roi, crop_roi, project_to_image
from harvest_tasks.heatmaps.models.blazepose import (
    COCO17_FROM_BLAZEPOSE,
    INPUT_SIZE,
    BlazePoseLandmark,
    coco17_heatmaps,
    coco17_landmarks,
    heatmap_argmax,
    to_input_tensor,
)
from harvest_tasks.heatmaps.checkpoints import state_dict_sha256
from harvest_tasks.heatmaps.models.cache import FetchError
from harvest_tasks.heatmaps.models.fetch import load_spec, pull_demo_video, pull_models

HEATMAP_ATOL = 1e-3  # absolute, on the heatmap *logits*
FRAMES = (0, 33, 66, 99)


@pytest.fixture(scope="module")
def model_files():
    try:
        return pull_models(names=("pose_landmark_full",))["pose_landmark_full"]
    except FetchError as exc:
        skip_or_fail(f"cannot download mediapipe wheel: {exc}")


@pytest.fixture(scope="module")
def model(model_files):
    return BlazePoseLandmark.from_files(model_files.spec, model_files.state_dict).eval()


@pytest.fixture(scope="module")
def crops():
    """(4, 256, 256, 3) uint8 RGB person crops from cam01 of the Pose2Sim demo."""
    try:
        path = pull_demo_video("cam01")
    except FetchError as exc:
        skip_or_fail(f"cannot download pose2sim wheel: {exc}")
    cap = cv2.VideoCapture(str(path))
    out, i = [], 0
    while len(out) < len(FRAMES):
        ok, frame = cap.read()
        assert ok, f"could not read frame {i} of {path}"
        if i in FRAMES:  # 1080x1920 portrait; the subject stays in the 1080x1080 square from y=200
            rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
            roi = Roi(x_center=540.0, y_center=740.0, side=1080.0)
            out.append(crop_roi(rgb, roi, INPUT_SIZE))
        i += 1
    cap.release()
    return np.stack(out)


def opencv_outputs(tflite, crops: np.ndarray) -> dict[str, np.ndarray]:
    """OpenCV DNN outputs of an original .tflite for each crop (batch 1 each), by output name."""
    net = cv2.dnn.readNetFromTFLite(str(tflite))
    names = list(net.getUnconnectedOutLayersNames())
    refs = {n: [] for n in names}
    for c in crops:
        net.setInput(np.ascontiguousarray(to_input_tensor(c).numpy()))
        for n, v in zip(names, net.forward(names)):
            refs[n].append(v[0].copy())
    return {n: np.stack(v) for n, v in refs.items()}


def assert_heatmap_logits_match(hm: np.ndarray, ref: np.ndarray, label: str = "") -> None:
    """Our heatmap logits (4, 39, 64, 64) against OpenCV's: within HEATMAP_ATOL, and the same
    argmax cell for each of the 33 body landmarks."""
    assert hm.shape == ref.shape == (4, 39, 64, 64)
    diff = np.abs(hm - ref).max()
    assert diff < HEATMAP_ATOL, f"{label} max |logit diff| = {diff}"
    body = slice(0, 33)
    a = hm[:, body].reshape(4, 33, -1).argmax(-1)
    b = ref[:, body].reshape(4, 33, -1).argmax(-1)
    assert (a == b).all(), f"{label} argmax differs for {(a != b).sum()} of {a.size} landmarks"


@pytest.fixture(scope="module")
def reference(model_files, crops):
    """OpenCV DNN outputs of the original .tflite for each crop (batch 1 each)."""
    return opencv_outputs(model_files.tflite, crops)


@pytest.fixture(scope="module", params=["contiguous", "channels_last"])
def ours(request, model_files, crops):
    """Our outputs for the crops, with the weights in either memory layout (the shared inference
    models run channels-last on a CPU, harvest_tasks/heatmaps/shared_models.py)."""
    net = BlazePoseLandmark.from_files(model_files.spec, model_files.state_dict).eval()
    if request.param == "channels_last":
        net.channels_last()
    with torch.inference_mode():
        return {k: v.numpy() for k, v in net(to_input_tensor(crops)).items()}


@pytest.mark.slow
def test_heatmap_logits_match_opencv(ours, reference):
    assert_heatmap_logits_match(ours["heatmap_logits"], reference["Identity_3"])


@pytest.mark.slow
def test_other_outputs_match_opencv(ours, reference):
    np.testing.assert_allclose(ours["landmarks"].reshape(4, -1), reference["Identity"], atol=5e-3, rtol=1e-4)
    np.testing.assert_allclose(ours["world_landmarks"].reshape(4, -1), reference["Identity_4"], atol=1e-4)
    np.testing.assert_allclose(ours["pose_presence"], reference["Identity_1"][:, 0], atol=1e-5)
    # segmentation logits reach |1e3|; OpenCV's own error vs LiteRT there is ~1.5e-4 relative
    seg, our_seg = reference["Identity_2"], ours["segmentation_logits"]
    assert np.abs(our_seg - seg).max() < 1e-3 * np.abs(seg).max()
    assert ((our_seg > 0) == (seg > 0)).mean() > 0.999


def test_real_person_is_found(ours):
    """Sanity on real frames: confident pose, COCO keypoints inside the crop, head above hips."""
    assert (ours["pose_presence"] > 0.5).all()
    lm = coco17_landmarks(torch.from_numpy(ours["landmarks"])).numpy()
    assert lm.shape == (4, 17, 5)
    assert ((lm[..., :2] > 0) & (lm[..., :2] < 256)).all()
    nose_y, hips_y = lm[:, 0, 1], lm[:, 11:13, 1].mean(1)
    assert (nose_y < hips_y).all()
    # heatmap peaks agree with the regressed landmarks (in 256-px crop units)
    hm_xy = heatmap_argmax(coco17_heatmaps(torch.from_numpy(ours["heatmap_logits"]))).numpy()
    assert np.median(np.linalg.norm(hm_xy - lm[..., :2], axis=-1)) < 12


@pytest.mark.slow
def test_channels_last_is_a_layout_only(model, model_files, crops):
    """Channels-last changes the weights' and inputs' strides, not the shapes, names or values of
    the state dict, and gives contiguous NCHW outputs within float rounding of the default's."""
    net = BlazePoseLandmark.from_files(model_files.spec, model_files.state_dict).eval().channels_last()
    first = net.layers[next(iter(net.layers))].weight
    assert first.is_contiguous(memory_format=torch.channels_last) and not first.is_contiguous()
    assert state_dict_sha256(net) == state_dict_sha256(model)  # the evidence stage's key is unchanged
    x = to_input_tensor(crops[:2])
    with torch.inference_mode():
        a = model(x, outputs=["heatmap_logits", "landmarks"])
        b = net(x, outputs=["heatmap_logits", "landmarks"])
    for k in a:
        assert b[k].shape == a[k].shape and b[k].is_contiguous()
        torch.testing.assert_close(b[k], a[k], atol=HEATMAP_ATOL if k == "heatmap_logits" else 5e-3, rtol=1e-4)


@pytest.mark.slow
def test_batch_equals_single(model, crops):
    x = to_input_tensor(crops)
    with torch.inference_mode():
        batch = model(x, outputs=["heatmap_logits"])["heatmap_logits"]
        single = model(x[1:2], outputs=["heatmap_logits"])["heatmap_logits"]
    torch.testing.assert_close(batch[1:2], single, atol=1e-4, rtol=1e-5)


def test_output_selection_prunes_graph(model):
    full = model._plan(model._resolve(None))[0]
    hm = model._plan(model._resolve(["Identity_3"]))[0]
    assert len(hm) < len(full)
    with pytest.raises(KeyError):
        model(torch.zeros(1, 3, 256, 256), outputs=["nope"])
    with pytest.raises(ValueError):
        model(torch.zeros(1, 3, 224, 224))


def test_gradients_reach_all_heatmap_weights(model_files, crops):
    m = BlazePoseLandmark.from_files(model_files.spec, model_files.state_dict).train()
    x = to_input_tensor(crops[:1])
    hm = coco17_heatmaps(m(x, outputs=["heatmap_logits"])["heatmap_logits"])
    assert hm.shape == (1, 17, 64, 64)
    assert hm.requires_grad
    target = torch.zeros_like(hm)
    torch.nn.functional.binary_cross_entropy_with_logits(hm, target).backward()
    params = dict(m.named_parameters())
    first = params[next(iter(params))]  # the stem convolution
    assert first.grad is not None
    assert first.grad.abs().sum() > 0
    with_grad = [n for n, p in params.items() if p.grad is not None and p.grad.abs().sum() > 0]
    assert len(with_grad) > 100  # backbone + heatmap head
    # one SGD step changes the output
    with torch.no_grad():
        for p in m.parameters():
            if p.grad is not None:
                p -= 1e-3 * p.grad
        hm2 = coco17_heatmaps(m(x, outputs=["heatmap_logits"])["heatmap_logits"])
    assert not torch.allclose(hm, hm2)


@pytest.mark.slow
def test_state_dict_round_trip(model, model_files, crops, tmp_path):
    sd = model.state_dict()
    assert set(sd) == set(torch.load(model_files.state_dict, weights_only=True))
    assert all(isinstance(v, torch.Tensor) for v in sd.values())
    buf = io.BytesIO()
    torch.save(sd, buf)
    buf.seek(0)
    loaded = torch.load(buf, weights_only=True)
    # rebuilt from the JSON spec + the state dict alone: no .tflite needed
    spec = load_spec(model_files.spec)
    m2 = BlazePoseLandmark(spec)
    with torch.no_grad():
        for p in m2.parameters():
            p.fill_(0.5)
    m2.load_state_dict(loaded)
    m2.eval()
    x = to_input_tensor(crops[:2])
    with torch.inference_mode():
        a = model(x, outputs=["heatmap_logits", "landmarks"])
        b = m2(x, outputs=["heatmap_logits", "landmarks"])
    for k in a:
        assert torch.equal(a[k], b[k])
    # save() -> from_files() (what a fine-tuning run would checkpoint)
    model.save(tmp_path / "bp.json", tmp_path / "bp.pt")
    m3 = BlazePoseLandmark.from_files(tmp_path / "bp.json", tmp_path / "bp.pt").eval()
    with torch.inference_mode():
        c = m3(x, outputs=["heatmap_logits"])
    assert torch.equal(a["heatmap_logits"], c["heatmap_logits"])


def test_roi_crop_and_projection_are_inverse():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (300, 400, 3), dtype=np.uint8)
    roi = Roi(210.0, 140.0, 180.0, rotation=0.3)
    crop = crop_roi(img, roi, size=64)
    assert crop.shape == (64, 64, 3)
    # centre of crop pixel (i, j) lands where the affine says
    m = roi.crop_to_image_matrix(64)
    uv = np.array([[10.5, 20.5], [32.0, 32.0]])
    xy = project_to_image(uv, roi, size=64)
    np.testing.assert_allclose(xy[1], [210.0, 140.0], atol=1e-9)
    # project_to_image uses continuous coords; the matrix uses pixel-centre indices
    idx = m @ np.array([10.0, 20.0, 1.0])
    np.testing.assert_allclose(idx + 0.5, xy[0], atol=1e-9)


def test_coco17_mapping():
    assert len(COCO17_FROM_BLAZEPOSE) == 17
    hm = torch.arange(39.0).reshape(1, 39, 1, 1).expand(2, 39, 4, 4)
    out = coco17_heatmaps(hm)
    assert out[0, :, 0, 0].tolist() == [float(i) for i in COCO17_FROM_BLAZEPOSE]

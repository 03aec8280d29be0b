"""Generic TFLite -> torch pieces on small synthetic inputs (no downloads)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from harvest_tasks.heatmaps.models.tflite_graph import densify
from harvest_tasks.heatmaps.models.tflite_spec import SPEC_FORMAT
from harvest_tasks.heatmaps.models.tflite_torch import TFLiteModule, _resize_bilinear_legacy, _same_pads


def _csr_encode_2d(dense: np.ndarray):
    """Reference TFLite encoding: dim 0 dense, dim 1 CSR."""
    segs, idx, vals = [0], [], []
    for row in dense:
        nz = np.nonzero(row)[0]
        idx += nz.tolist()
        vals += row[nz].tolist()
        segs.append(len(idx))
    return np.array(vals, dense.dtype), {
        "traversal_order": [0, 1], "block_map": [],
        "dims": [("dense", dense.shape[0], None, None), ("csr", 0, np.array(segs), np.array(idx))],
    }


def test_densify_csr_roundtrip():
    rng = np.random.default_rng(1)
    dense = rng.normal(size=(7, 9)).astype(np.float16)
    dense[rng.random(dense.shape) < 0.6] = 0
    vals, sp = _csr_encode_2d(dense)
    np.testing.assert_array_equal(densify(vals, dense.shape, sp), dense)


def test_densify_block_sparse():
    # 4x8 matrix with 1x4 blocks along dim 1: stored dims (rows dense, block-cols CSR, in-block dense)
    dense = np.zeros((4, 8), np.float32)
    dense[0, 4:8] = [1, 2, 3, 4]
    dense[2, 0:4] = [5, 6, 7, 8]
    dense[3, 0:8] = np.arange(9, 17)
    blocks = {(0, 1), (2, 0), (3, 0), (3, 1)}
    segs, idx, vals = [0], [], []
    for r in range(4):
        for bc in range(2):
            if (r, bc) in blocks:
                idx.append(bc)
                vals += dense[r, bc * 4:(bc + 1) * 4].tolist()
        segs.append(len(idx))
    sp = {"traversal_order": [0, 1, 2], "block_map": [1],
          "dims": [("dense", 4, None, None), ("csr", 0, np.array(segs), np.array(idx)), ("dense", 4, None, None)]}
    np.testing.assert_array_equal(densify(np.array(vals, np.float32), (4, 8), sp), dense)


@pytest.mark.parametrize("size,k,s,d,expect", [
    (256, 3, 2, 1, (0, 1)), (255, 3, 2, 1, (1, 1)), (7, 2, 2, 1, (0, 1)), (8, 5, 1, 1, (2, 2)),
    (10, 3, 1, 2, (2, 2)), (5, 1, 2, 1, (0, 0)),
])
def test_same_padding_matches_tflite_formula(size, k, s, d, expect):
    assert _same_pads(size, k, s, d) == expect


def test_legacy_bilinear_resize():
    x = torch.arange(4.0).reshape(1, 1, 1, 4)
    y = _resize_bilinear_legacy(x, 1, 8)  # src = dst * 0.5, clamped at the last pixel
    torch.testing.assert_close(y[0, 0, 0], torch.tensor([0, 0.5, 1, 1.5, 2, 2.5, 3, 3.0]))


def _tiny_spec(ops, tensors, inputs, outputs, params=None, attrs=None, consts=None):
    return {"format": SPEC_FORMAT, "meta": {}, "inputs": inputs, "outputs": outputs,
            "tensors": {str(k): {"name": n, "shape": s, "dtype": "float32"} for k, (n, s) in tensors.items()},
            "ops": ops, "attrs": attrs or {}, "consts": consts or {}, "params": params or {}}


def test_module_conv_same_stride2_pool_and_depth_to_space():
    # in(1,5,5,2) -> CONV_2D SAME stride 2 (3x3, 4 out) -> DEPTH_TO_SPACE(2) -> AVG_POOL SAME 3x3
    tensors = {0: ("in", [1, 5, 5, 2]), 1: ("conv", [1, 3, 3, 4]), 2: ("d2s", [1, 6, 6, 1]),
               3: ("pool", [1, 6, 6, 1])}
    ops = [
        {"index": 0, "type": "CONV_2D", "inputs": [0], "outputs": [1], "name": "conv",
         "options": {"padding": 0, "stride_h": 2, "stride_w": 2, "fused_activation_function": 0},
         "weight": "layers.op000_conv_2d.weight", "bias": "layers.op000_conv_2d.bias"},
        {"index": 1, "type": "DEPTH_TO_SPACE", "inputs": [1], "outputs": [2], "name": "d2s",
         "options": {"block_size": 2}},
        {"index": 2, "type": "AVERAGE_POOL_2D", "inputs": [2], "outputs": [3], "name": "pool",
         "options": {"padding": 0, "stride_h": 1, "stride_w": 1, "filter_height": 3, "filter_width": 3,
                     "fused_activation_function": 0}},
    ]
    spec = _tiny_spec(ops, tensors, [0], [1, 2, 3],
                      params={"layers.op000_conv_2d.weight": [4, 2, 3, 3], "layers.op000_conv_2d.bias": [4]})
    m = TFLiteModule(spec)
    rng = np.random.default_rng(0)
    w = rng.normal(size=(4, 2, 3, 3)).astype(np.float32)
    m.load_state_dict({"layers.op000_conv_2d.weight": torch.from_numpy(w),
                       "layers.op000_conv_2d.bias": torch.zeros(4)})
    x = rng.normal(size=(1, 5, 5, 2)).astype(np.float32)  # NHWC
    with torch.no_grad():
        out = m(torch.from_numpy(x.transpose(0, 3, 1, 2).copy()))

    # numpy NHWC reference: SAME, stride 2, 5 -> 3, pad total 2 -> (1, 1)
    xp = np.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    ref = np.zeros((1, 3, 3, 4), np.float32)
    for i in range(3):
        for j in range(3):
            patch = xp[0, 2 * i:2 * i + 3, 2 * j:2 * j + 3, :]  # (3,3,2)
            ref[0, i, j] = np.einsum("hwc,ohwc->o", patch, w.transpose(0, 2, 3, 1))
    np.testing.assert_allclose(out["conv"].numpy().transpose(0, 2, 3, 1), ref, atol=1e-5)
    # TF DEPTH_TO_SPACE (DCR): out[h*2+i, w*2+j, c] = in[h, w, (i*2+j)*C + c], C = 1
    d2s = np.zeros((1, 6, 6, 1), np.float32)
    for h in range(3):
        for ww in range(3):
            for i in range(2):
                for j in range(2):
                    d2s[0, 2 * h + i, 2 * ww + j, 0] = ref[0, h, ww, i * 2 + j]
    np.testing.assert_allclose(out["d2s"].numpy().transpose(0, 2, 3, 1), d2s, atol=1e-5)
    # AVERAGE_POOL SAME: corners average their 4 valid taps only
    pool = out["pool"].numpy()[0, 0]
    assert pool[0, 0] == pytest.approx(d2s[0, :2, :2, 0].mean(), abs=1e-5)
    assert pool[2, 2] == pytest.approx(d2s[0, 1:4, 1:4, 0].mean(), abs=1e-5)


def test_module_rejects_unknown_ops_and_bad_spec():
    with pytest.raises(ValueError):
        TFLiteModule({"format": "other"})
    spec = _tiny_spec([{"index": 0, "type": "LSTM", "inputs": [0], "outputs": [1], "options": {}}],
                      {0: ("a", [1]), 1: ("b", [1])}, [0], [1])
    with pytest.raises(NotImplementedError, match="LSTM"):
        TFLiteModule(spec)

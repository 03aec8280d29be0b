"""A parsed TFLite graph as a JSON-serialisable *spec* plus a torch state dict (the conversion that
:class:`~harvest_tasks.heatmaps.models.tflite_torch.TFLiteModule` runs and
:mod:`~harvest_tasks.heatmaps.models.fetch` caches).

The spec holds the op list, tensor metadata and small integer constants; every float constant goes
to the state dict in torch layout (convolution weights OIHW, other 4-D constants NCHW), under
``layers.op<index>_<type>.weight`` / ``.bias`` for convolutions and ``consts.t<tensor id>`` for the
rest, so parameter names are stable for a given ``.tflite`` file.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from .tflite_graph import TFLiteGraph

__all__ = ["graph_to_spec", "SUPPORTED_OPS", "SPEC_FORMAT", "ELEMENTWISE_BINARY_OPS", "UNARY_OPS"]

SPEC_FORMAT = "harvest-tflite-spec/1"

ELEMENTWISE_BINARY_OPS = frozenset({"ADD", "SUB", "MUL"})
UNARY_OPS = frozenset({"LOGISTIC", "TANH", "RELU", "RELU6", "RELU_N1_TO_1", "HARD_SWISH"})
SUPPORTED_OPS = frozenset(
    {"CONV_2D", "DEPTHWISE_CONV_2D", "PAD", "PADV2", "MAX_POOL_2D", "AVERAGE_POOL_2D",
     "RESIZE_BILINEAR", "RESHAPE", "CONCATENATION", "DEPTH_TO_SPACE", "PRELU"}
    | ELEMENTWISE_BINARY_OPS | UNARY_OPS
)
# ops whose listed inputs (by position) are integer "attribute" tensors stored in the spec
_ATTR_INPUTS = {"PAD": (1,), "PADV2": (1, 2), "RESHAPE": (1,), "RESIZE_BILINEAR": (1,)}


def graph_to_spec(graph: TFLiteGraph, **meta: Any) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """Split a parsed graph into a JSON-able spec and a state dict (torch layout)."""
    unsupported = sorted({op.type for op in graph.ops} - SUPPORTED_OPS)
    if unsupported:
        raise NotImplementedError(f"TFLite ops not supported by TFLiteModule: {', '.join(unsupported)}")

    state: dict[str, torch.Tensor] = {}
    attrs: dict[str, list] = {}
    ops_spec = []
    const_keys: dict[int, str] = {}  # const tensor id -> state key of non-conv float constants

    def claim(key: str, arr: np.ndarray) -> str:
        # A constant consumed by several convs (TFLite dedups identical buffers, e.g. zero
        # biases) gets one independent copy per op, so fine-tuning doesn't tie them.
        state[key] = torch.from_numpy(np.array(arr, dtype=np.float32, copy=True))
        return key

    for op in graph.ops:
        entry: dict[str, Any] = {
            "index": op.index, "type": op.type, "inputs": list(op.inputs),
            "outputs": list(op.outputs), "options": dict(op.options),
            "name": graph.tensors[op.outputs[0]].name if op.outputs else "",
        }
        if op.type in ("CONV_2D", "DEPTHWISE_CONV_2D"):
            key = f"op{op.index:03d}_{op.type.lower()}"
            w = graph.constants.get(op.inputs[1])
            if w is None:
                raise NotImplementedError(f"op {op.index}: {op.type} with a non-constant filter")
            if op.type == "CONV_2D":
                w_t = w.transpose(0, 3, 1, 2)  # OHWI -> OIHW
            else:
                w_t = w.reshape(w.shape[1], w.shape[2], w.shape[3]).transpose(2, 0, 1)[:, None]  # [1,H,W,CM] -> [CM,1,H,W]
            entry["weight"] = claim(f"layers.{key}.weight", w_t)
            b = op.inputs[2] if len(op.inputs) > 2 else -1
            if b >= 0:
                if b not in graph.constants:
                    raise NotImplementedError(f"op {op.index}: {op.type} with a non-constant bias")
                entry["bias"] = claim(f"layers.{key}.bias", graph.constants[b])
            entry["inputs"] = [op.inputs[0]]
        else:
            attr_pos = _ATTR_INPUTS.get(op.type, ())
            for pos, tid in enumerate(op.inputs):
                if tid < 0 or tid not in graph.constants:
                    continue
                arr = graph.constants[tid]
                if pos in attr_pos or arr.dtype.kind in "iub":
                    attrs[str(tid)] = arr.tolist()
                else:
                    c = arr.astype(np.float32)
                    if c.ndim == 4:
                        c = c.transpose(0, 3, 1, 2)
                    const_keys[tid] = claim(f"consts.t{tid}", c)
        ops_spec.append(entry)

    spec = {
        "format": SPEC_FORMAT,
        "meta": dict(meta),
        "inputs": list(graph.inputs),
        "outputs": list(graph.outputs),
        "tensors": {str(t.index): {"name": t.name, "shape": list(t.shape), "dtype": t.dtype}
                    for t in graph.tensors.values()},
        "ops": ops_spec,
        "attrs": attrs,
        "consts": {str(t): k for t, k in const_keys.items()},
        "params": {k: list(v.shape) for k, v in state.items()},
    }
    return spec, state

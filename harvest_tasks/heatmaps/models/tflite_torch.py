"""A generic PyTorch module that executes a parsed TFLite graph.

:class:`TFLiteModule` is built from a JSON-serialisable *spec* (op list,
tensor metadata, small integer constants) plus a state dict holding every
float constant as a trainable ``nn.Parameter``.  The spec is produced by
:func:`~harvest_tasks.heatmaps.models.tflite_spec.graph_to_spec` from a
:class:`~harvest_tasks.heatmaps.models.tflite_graph.TFLiteGraph`,
so once converted, a model needs neither the ``.tflite`` file nor the
``tflite`` package to be rebuilt.

Layout convention: every 4-D tensor is held as NCHW inside the module (the
graph's NHWC tensors transposed); tensors of other ranks keep their TFLite
layout.  Graph inputs of rank 4 are therefore given as NCHW, and rank-4
outputs come back as NCHW. Parameter names are those of the state dict
(see :mod:`~harvest_tasks.heatmaps.models.tflite_spec`).

:meth:`TFLiteModule.channels_last` changes the memory layout only (the
shapes stay NCHW): 4-D weights and inputs channels-last, outputs contiguous.
"""

from __future__ import annotations

import math
import os
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .fetch import load_spec, load_state_dict, pull_models
from .tflite_spec import ELEMENTWISE_BINARY_OPS, SPEC_FORMAT, SUPPORTED_OPS, UNARY_OPS

__all__ = ["TFLiteModule"]

# TFLite enums (schema.fbs)
_PAD_SAME, _PAD_VALID = 0, 1
_ACT_NONE, _ACT_RELU, _ACT_RELU_N1_TO_1, _ACT_RELU6, _ACT_TANH = 0, 1, 2, 3, 4


# --------------------------------------------------------------------------- helpers

def _act(x: torch.Tensor, code: int) -> torch.Tensor:
    """A fused activation, in place: `x` is always the fresh output of the op it is fused to (a
    convolution, an elementwise op, a pooling, a concatenation), none of which keeps its output
    for backward. A new tensor per activation cost a quarter of BlazePose's time on CPU."""
    if code == _ACT_NONE:
        return x
    if code == _ACT_RELU:
        return F.relu(x, inplace=True)
    if code == _ACT_RELU6:
        return F.hardtanh(x, 0.0, 6.0, inplace=True)
    if code == _ACT_RELU_N1_TO_1:
        return F.hardtanh(x, -1.0, 1.0, inplace=True)
    if code == _ACT_TANH:
        return x.tanh_()
    raise NotImplementedError(f"fused activation {code}")


def _same_pads(size: int, k: int, stride: int, dilation: int) -> tuple[int, int]:
    k_eff = (k - 1) * dilation + 1
    out = -(-size // stride)
    total = max((out - 1) * stride + k_eff - size, 0)
    return total // 2, total - total // 2


def _nhwc_to_internal(c: torch.Tensor, other_rank: int) -> torch.Tensor:
    """Broadcast a lower-rank tensor (TFLite channels-last layout) against an NCHW 4-D tensor."""
    if other_rank != 4 or c.dim() >= 4:
        return c  # 4-D tensors (and consts, transposed at conversion) are NCHW already
    c = c.reshape((1,) * (4 - c.dim()) + tuple(c.shape))
    return c.permute(0, 3, 1, 2)


_AXIS_NHWC_TO_NCHW = {0: 0, 1: 2, 2: 3, 3: 1}


def _resize_bilinear_legacy(x: torch.Tensor, oh: int, ow: int) -> torch.Tensor:
    """TF1 bilinear (align_corners=False, half_pixel_centers=False): src = dst * in/out."""
    ih, iw = x.shape[-2:]

    def axis(o: int, i: int):
        s = torch.arange(o, dtype=x.dtype, device=x.device) * (i / o)
        lo = s.floor().clamp(max=i - 1)
        frac = s - lo
        lo = lo.long()
        hi = (lo + 1).clamp(max=i - 1)
        return lo, hi, frac

    y0, y1, fy = axis(oh, ih)
    x0, x1, fx = axis(ow, iw)
    top = x[..., y0, :] * (1 - fy)[:, None] + x[..., y1, :] * fy[:, None]
    return top[..., x0] * (1 - fx) + top[..., x1] * fx


# --------------------------------------------------------------------------- module

class _ConvParams(nn.Module):
    def __init__(self, weight_shape: Sequence[int], bias_shape: Sequence[int] | None):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(*weight_shape))
        self.bias = nn.Parameter(torch.zeros(*bias_shape)) if bias_shape is not None else None


class TFLiteModule(nn.Module):
    """Run a converted TFLite graph with trainable ``nn.Parameter`` weights.

    ``forward(*inputs, outputs=None)`` takes the graph inputs (rank-4 ones as
    NCHW float tensors; any batch size) and returns ``{output_name: tensor}``.
    ``outputs`` selects a subset of output names (or tensor names); only the
    ops needed for them are run.
    """

    # Name of the converted model in the cache (fetch.pull_models), for from_pretrained.
    cached_name: str | None = None
    # The memory layout rank-4 inputs are given to the graph in (see channels_last).
    memory_format: torch.memory_format = torch.contiguous_format

    @classmethod
    def from_files(cls, spec_path: str | os.PathLike, state_dict_path: str | os.PathLike):
        return cls(load_spec(spec_path), load_state_dict(state_dict_path))

    @classmethod
    def from_pretrained(cls, cache_dir: str | os.PathLike | None = None, cached_name: str | None = None):
        """Build from the cache, fetching and converting the model on first use: ``cached_name``
        (a key of ``fetch.MODEL_MEMBERS``, e.g. ``pose_landmark_heavy``), else the class's own."""
        name = cached_name or cls.cached_name
        if name is None:
            raise TypeError(f"{cls.__name__} has no converted model in the cache")
        files = pull_models(cache_dir, names=(name,))[name]
        return cls.from_files(files.spec, files.state_dict)

    def __init__(self, spec: Mapping[str, Any], state_dict: Mapping[str, torch.Tensor] | None = None):
        super().__init__()
        if spec.get("format") != SPEC_FORMAT:
            raise ValueError(f"not a {SPEC_FORMAT} spec (format={spec.get('format')!r})")
        self.spec = dict(spec)
        self._tensors = {int(k): v for k, v in spec["tensors"].items()}
        self._attrs = {int(k): v for k, v in spec["attrs"].items()}
        self._const_keys = {int(k): v for k, v in spec["consts"].items()}
        self._ops = list(spec["ops"])
        unsupported = sorted({op["type"] for op in self._ops} - SUPPORTED_OPS)
        if unsupported:
            raise NotImplementedError(f"unsupported ops in spec: {', '.join(unsupported)}")
        self.input_ids = [int(t) for t in spec["inputs"]]
        self.output_ids = [int(t) for t in spec["outputs"]]
        self.input_names = [self._tensors[t]["name"] for t in self.input_ids]
        self.output_names = [self._tensors[t]["name"] for t in self.output_ids]

        params = spec["params"]
        self.layers = nn.ModuleDict()
        for op in self._ops:
            if "weight" in op:
                name = op["weight"].split(".")[1]
                self.layers[name] = _ConvParams(params[op["weight"]], params[op["bias"]] if "bias" in op else None)
        self.consts = nn.ParameterDict(
            {key.split(".", 1)[1]: nn.Parameter(torch.zeros(*params[key])) for key in self._const_keys.values()}
        )
        self._plans: dict[tuple[int, ...], tuple[list[dict], dict[int, int]]] = {}
        if state_dict is not None:
            self.load_state_dict(state_dict)

    # ----------------------------------------------------------------- construction
    def save(self, spec_path, state_dict_path) -> None:
        """Write the JSON spec and the (e.g. fine-tuned) state dict; reload with ``cls(spec, sd)``."""
        import json
        from pathlib import Path

        Path(spec_path).write_text(json.dumps(self.spec, indent=1), encoding="utf-8")
        torch.save(self.state_dict(), state_dict_path)

    def channels_last(self) -> "TFLiteModule":
        """Hold the 4-D weights, and take rank-4 inputs, channels-last in memory (NHWC strides of
        the same NCHW shapes); rank-4 outputs still come back contiguous. The outputs differ from
        the contiguous layout's by float rounding only (other convolution kernels). Returns self."""
        self.to(memory_format=torch.channels_last)
        self.memory_format = torch.channels_last
        return self

    # ----------------------------------------------------------------- planning
    def _resolve(self, outputs: Iterable[str | int] | None) -> tuple[int, ...]:
        if outputs is None:
            return tuple(self.output_ids)
        by_name = {self._tensors[t]["name"]: t for t in self.output_ids}
        ids = []
        for o in outputs:
            if isinstance(o, int):
                ids.append(o)
            elif o in by_name:
                ids.append(by_name[o])
            else:
                hits = [int(t) for t, v in self._tensors.items() if v["name"] == o]
                if not hits:
                    raise KeyError(f"unknown output {o!r}; graph outputs: {self.output_names}")
                ids.append(hits[0])
        return tuple(ids)

    def _plan(self, want: tuple[int, ...]):
        if want in self._plans:
            return self._plans[want]
        needed = set(want)
        keep = []
        for op in reversed(self._ops):
            if any(t in needed for t in op["outputs"]):
                keep.append(op)
                needed.update(t for t in op["inputs"] if t >= 0)
        keep.reverse()
        last_use: dict[int, int] = {}
        for i, op in enumerate(keep):
            for t in op["inputs"]:
                last_use[t] = i
        for t in want:
            last_use[t] = len(keep)
        self._plans[want] = (keep, last_use)
        return self._plans[want]

    # ----------------------------------------------------------------- execution
    def _value(self, env: dict[int, torch.Tensor], tid: int, like: torch.Tensor | None = None) -> torch.Tensor:
        if tid in env:
            return env[tid]
        key = self._const_keys.get(tid)
        if key is not None:
            return self.consts[key.split(".", 1)[1]]
        if tid in self._attrs:  # integer constant used as an operand
            if like is None:
                return torch.tensor(self._attrs[tid])
            return torch.tensor(self._attrs[tid], dtype=like.dtype, device=like.device)
        raise RuntimeError(f"tensor {tid} ({self._tensors[tid]['name']}) has no value")

    def forward(self, *inputs: torch.Tensor, outputs: Iterable[str | int] | None = None) -> dict[str, torch.Tensor]:
        if len(inputs) != len(self.input_ids):
            raise TypeError(f"expected {len(self.input_ids)} inputs ({self.input_names}), got {len(inputs)}")
        want = self._resolve(outputs)
        plan, last_use = self._plan(want)
        env: dict[int, torch.Tensor] = {}
        channels_last = self.memory_format == torch.channels_last
        for tid, x in zip(self.input_ids, inputs):
            if not x.is_floating_point():
                x = x.float()
            if channels_last and x.dim() == 4:
                x = x.contiguous(memory_format=torch.channels_last)
            env[tid] = x
        for i, op in enumerate(plan):
            result = self._run(op, env)
            env[op["outputs"][0]] = result
            for t in op["inputs"]:
                if last_use.get(t) == i and t in env and t not in want:
                    del env[t]
        if channels_last:  # callers index and copy the outputs as NCHW arrays
            return {self._tensors[t]["name"]: env[t].contiguous() for t in want}
        return {self._tensors[t]["name"]: env[t] for t in want}

    def _run(self, op: dict[str, Any], env: dict[int, torch.Tensor]) -> torch.Tensor:
        t = op["type"]
        o = op["options"]
        x = self._value(env, op["inputs"][0])
        if t in ("CONV_2D", "DEPTHWISE_CONV_2D"):
            p = self.layers[op["weight"].split(".")[1]]
            w, b = p.weight, p.bias
            kh, kw = w.shape[-2:]
            sh, sw = o.get("stride_h", 1), o.get("stride_w", 1)
            dh, dw = o.get("dilation_h_factor", 1), o.get("dilation_w_factor", 1)
            groups = x.shape[1] if t == "DEPTHWISE_CONV_2D" else x.shape[1] // w.shape[1]
            pad: Any = 0
            if o.get("padding", _PAD_SAME) == _PAD_SAME:
                pt, pb = _same_pads(x.shape[2], kh, sh, dh)
                pl, pr = _same_pads(x.shape[3], kw, sw, dw)
                if pt == pb and pl == pr:
                    pad = (pt, pl)
                else:
                    x = F.pad(x, (pl, pr, pt, pb))
            y = F.conv2d(x, w, b, (sh, sw), pad, (dh, dw), groups)
            return _act(y, o.get("fused_activation_function", 0))
        if t in ELEMENTWISE_BINARY_OPS:
            y_ = self._value(env, op["inputs"][1], like=x)
            # lower-rank operands are in TFLite (channels-last) layout: align them with NCHW
            a, b = _nhwc_to_internal(x, y_.dim()), _nhwc_to_internal(y_, x.dim())
            r = a + b if t == "ADD" else (a - b if t == "SUB" else a * b)
            return _act(r, o.get("fused_activation_function", 0))
        if t == "PRELU":
            alpha = _nhwc_to_internal(self._value(env, op["inputs"][1], like=x), x.dim())
            return torch.where(x >= 0, x, x * alpha)
        if t in UNARY_OPS:
            if t == "LOGISTIC":
                return torch.sigmoid(x)
            if t == "TANH":
                return torch.tanh(x)
            if t == "RELU":
                return F.relu(x)
            if t == "RELU6":
                return F.hardtanh(x, 0.0, 6.0)
            if t == "RELU_N1_TO_1":
                return F.hardtanh(x, -1.0, 1.0)
            return F.hardswish(x)
        if t in ("PAD", "PADV2"):
            pads = self._attrs[op["inputs"][1]]
            value = 0.0
            if t == "PADV2" and len(op["inputs"]) > 2:
                v = self._attrs.get(op["inputs"][2])
                value = float(np.asarray(v).ravel()[0]) if v is not None else float(
                    self._value(env, op["inputs"][2]).reshape(-1)[0])
            if x.dim() == 4:  # NHWC pads -> NCHW F.pad order (W, H, C, N)
                order = [2, 1, 3, 0]
            else:
                order = list(range(x.dim() - 1, -1, -1))
            flat = [v for d in order for v in pads[d]]
            return F.pad(x, flat, value=value)
        if t in ("MAX_POOL_2D", "AVERAGE_POOL_2D"):
            kh, kw = o["filter_height"], o["filter_width"]
            sh, sw = o["stride_h"], o["stride_w"]
            if o.get("padding", _PAD_SAME) == _PAD_SAME:
                pt, pb = _same_pads(x.shape[2], kh, sh, 1)
                pl, pr = _same_pads(x.shape[3], kw, sw, 1)
            else:
                pt = pb = pl = pr = 0
            if t == "MAX_POOL_2D":
                if pt or pb or pl or pr:
                    x = F.pad(x, (pl, pr, pt, pb), value=-math.inf)
                y = F.max_pool2d(x, (kh, kw), (sh, sw))
            else:
                if pt or pb or pl or pr:  # TFLite averages over the valid taps only
                    ones = F.pad(torch.ones_like(x[:, :1]), (pl, pr, pt, pb))
                    x = F.pad(x, (pl, pr, pt, pb))
                    y = F.avg_pool2d(x, (kh, kw), (sh, sw)) / F.avg_pool2d(ones, (kh, kw), (sh, sw))
                else:
                    y = F.avg_pool2d(x, (kh, kw), (sh, sw))
            return _act(y, o.get("fused_activation_function", 0))
        if t == "RESIZE_BILINEAR":
            size = self._attrs[op["inputs"][1]]
            oh, ow = int(size[0]), int(size[1])
            if o.get("align_corners"):
                return F.interpolate(x, size=(oh, ow), mode="bilinear", align_corners=True)
            if o.get("half_pixel_centers"):
                return F.interpolate(x, size=(oh, ow), mode="bilinear", align_corners=False)
            return _resize_bilinear_legacy(x, oh, ow)
        if t == "RESHAPE":
            if len(op["inputs"]) > 1 and op["inputs"][1] in self._attrs:
                shape = list(self._attrs[op["inputs"][1]])
            elif o.get("new_shape"):
                shape = list(o["new_shape"])
            else:
                shape = list(self._tensors[op["outputs"][0]]["shape"])
            static_in = self._tensors[op["inputs"][0]]["shape"]
            if shape and static_in and shape[0] == static_in[0] and x.shape[0] != static_in[0]:
                shape[0] = x.shape[0]  # keep the batch dimension dynamic
            if x.dim() == 4:
                x = x.permute(0, 2, 3, 1)
            y = x.reshape(shape)
            return y.permute(0, 3, 1, 2) if y.dim() == 4 else y
        if t == "CONCATENATION":
            xs = [self._value(env, i) for i in op["inputs"]]
            axis = o.get("axis", 0)
            rank = xs[0].dim()
            axis = axis % rank
            if rank == 4:
                axis = _AXIS_NHWC_TO_NCHW[axis]
            return _act(torch.cat(xs, dim=axis), o.get("fused_activation_function", 0))
        if t == "DEPTH_TO_SPACE":
            bs = o["block_size"]
            n, c, h, w = x.shape
            co = c // (bs * bs)
            # TF "DCR" order: channel index = (i * bs + j) * C_out + c
            y = x.reshape(n, bs, bs, co, h, w).permute(0, 3, 4, 1, 5, 2)
            return y.reshape(n, co, h * bs, w * bs)
        raise NotImplementedError(t)

"""Parse a TFLite flatbuffer into a plain, framework-free op graph.

The result (:class:`TFLiteGraph`) is a topologically ordered list of compute
ops (type name, input/output tensor ids, options as a plain ``dict``), the
static tensor metadata, and every constant tensor as a numpy array.

Weight-decompression ops whose inputs are all constant are folded at parse
time, so they never appear in :attr:`TFLiteGraph.ops`:

* ``DEQUANTIZE`` of float16 (or int8/uint8/int16 affine-quantized) constants
  becomes a float32 constant;
* ``DENSIFY`` of a sparse constant (TFLite ``SparsityParameters``: dense /
  CSR dimension formats, traversal order, block map) becomes a dense constant.

Only the ``tflite`` flatbuffer bindings package is needed (no TensorFlow).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tflite
from tflite.utils import BUILTIN_OPCODE2NAME

__all__ = ["TensorInfo", "Op", "TFLiteGraph", "parse_tflite", "densify"]

_NP_DTYPES = {
    tflite.TensorType.FLOAT32: np.float32,
    tflite.TensorType.FLOAT16: np.float16,
    tflite.TensorType.FLOAT64: np.float64,
    tflite.TensorType.INT32: np.int32,
    tflite.TensorType.INT64: np.int64,
    tflite.TensorType.INT16: np.int16,
    tflite.TensorType.INT8: np.int8,
    tflite.TensorType.UINT8: np.uint8,
    tflite.TensorType.UINT16: np.uint16,
    tflite.TensorType.UINT32: np.uint32,
    tflite.TensorType.UINT64: np.uint64,
    tflite.TensorType.BOOL: np.bool_,
}

_OPTION_CLASS_NAMES = {
    v: k for k, v in vars(tflite.BuiltinOptions).items() if not k.startswith("_") and isinstance(v, int)
}

_INDEX_VECTOR_CLASSES = {
    tflite.SparseIndexVector.Int32Vector: tflite.Int32Vector,
    tflite.SparseIndexVector.Uint16Vector: tflite.Uint16Vector,
    tflite.SparseIndexVector.Uint8Vector: tflite.Uint8Vector,
}


@dataclass(frozen=True)
class TensorInfo:
    index: int
    name: str
    shape: tuple[int, ...]
    dtype: str  # numpy dtype name of the tensor *after* constant folding


@dataclass
class Op:
    index: int  # position in the original operator list (stable naming key)
    type: str  # BuiltinOperator name, e.g. "CONV_2D"
    inputs: list[int]  # tensor ids, -1 for an omitted optional input
    outputs: list[int]
    options: dict[str, Any] = field(default_factory=dict)


@dataclass
class TFLiteGraph:
    tensors: dict[int, TensorInfo]
    constants: dict[int, np.ndarray]
    ops: list[Op]
    inputs: list[int]
    outputs: list[int]


def _snake(name: str) -> str:
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


def _read_options(op: "tflite.Operator") -> dict[str, Any]:
    """All scalar / vector fields of the op's builtin options, by reflection."""
    opt_type = op.BuiltinOptionsType()
    if opt_type == 0:
        return {}
    cls_name = _OPTION_CLASS_NAMES.get(opt_type)
    table = op.BuiltinOptions()
    cls = getattr(tflite, cls_name, None) if cls_name else None
    if cls is None or table is None:
        return {}
    obj = cls()
    obj.Init(table.Bytes, table.Pos)
    out: dict[str, Any] = {}
    for attr in dir(cls):
        if not attr[:1].isupper() or attr.startswith("GetRootAs") or attr == "Init":
            continue
        if attr.endswith(("Length", "IsNone", "AsNumpy")) or "BufferHasIdentifier" in attr:
            continue
        if hasattr(cls, attr + "AsNumpy"):
            val = getattr(obj, attr + "AsNumpy")()
            out[_snake(attr)] = [] if isinstance(val, int) else [int(v) for v in np.asarray(val).ravel()]
            continue
        try:
            val = getattr(obj, attr)()
        except TypeError:
            continue
        if isinstance(val, (bool, int, float, np.integer, np.floating, np.bool_)):
            out[_snake(attr)] = val.item() if hasattr(val, "item") else val
        elif isinstance(val, bytes):
            out[_snake(attr)] = val.decode("utf-8", "replace")
    return out


def _index_vector(kind: int, table) -> np.ndarray:
    cls = _INDEX_VECTOR_CLASSES.get(kind)
    if cls is None or table is None:
        return np.zeros(0, np.int64)
    vec = cls()
    vec.Init(table.Bytes, table.Pos)
    val = vec.ValuesAsNumpy()
    return np.zeros(0, np.int64) if isinstance(val, int) else np.asarray(val, np.int64)


def _sparsity(tensor) -> dict[str, Any] | None:
    sp = tensor.Sparsity()
    if sp is None:
        return None
    trav = sp.TraversalOrderAsNumpy()
    bmap = sp.BlockMapAsNumpy()
    dims = []
    for d in range(sp.DimMetadataLength()):
        dm = sp.DimMetadata(d)
        if dm.Format() == tflite.DimensionType.DENSE:
            dims.append(("dense", int(dm.DenseSize()), None, None))
        else:
            segs = _index_vector(dm.ArraySegmentsType(), dm.ArraySegments())
            idx = _index_vector(dm.ArrayIndicesType(), dm.ArrayIndices())
            dims.append(("csr", 0, segs, idx))
    return {
        "traversal_order": [] if isinstance(trav, int) else [int(v) for v in trav],
        "block_map": [] if isinstance(bmap, int) else [int(v) for v in bmap],
        "dims": dims,
    }


def densify(values: np.ndarray, dense_shape: tuple[int, ...], sparsity: dict[str, Any]) -> np.ndarray:
    """Expand TFLite sparse storage to a dense array.

    Vectorised equivalent of TFLite's ``FormatConverter::SparseToDense``:
    the stored dimensions are walked in traversal order (dense or CSR each),
    block dimensions are folded back into the original ones via the block map.
    """
    rank = len(dense_shape)
    dims = sparsity["dims"]
    trav = sparsity["traversal_order"] or list(range(len(dims)))
    bmap = sparsity["block_map"]
    block_size = [dims[rank + k][1] for k in range(len(bmap))]
    values = np.asarray(values).ravel()

    # Breadth-first expansion keeps leaves in depth-first (storage) order.
    idx_cols: list[np.ndarray] = []
    prev = np.zeros(1, np.int64)
    for level, (fmt, size, segs, inds) in enumerate(dims):
        if fmt == "dense":
            n = prev.size
            new_prev = (prev[:, None] * size + np.arange(size)[None, :]).ravel()
            cur = np.tile(np.arange(size), n)
            idx_cols = [np.repeat(c, size) for c in idx_cols]
        else:
            starts, stops = segs[prev], segs[prev + 1]
            counts = stops - starts
            total = int(counts.sum())
            offs = np.repeat(stops - counts.cumsum(), counts) + np.arange(total)
            # offs[k] = starts[parent] + (k - first child index of parent)
            new_prev = offs
            cur = inds[offs]
            idx_cols = [np.repeat(c, counts) for c in idx_cols]
        idx_cols.append(cur)
        prev = new_prev
    if prev.size != values.size:
        raise ValueError(f"sparse tensor: {values.size} stored values for {prev.size} indices")

    orig = [None] * rank
    for i in range(rank):
        orig[trav[i]] = idx_cols[i]
    for i in range(rank, len(dims)):
        b = trav[i] - rank
        d = bmap[b]
        orig[d] = orig[d] * block_size[b] + idx_cols[i]
    out = np.zeros(dense_shape, values.dtype)
    out[tuple(orig)] = values
    return out


def _dequantize(arr: np.ndarray, quant: dict[str, Any] | None) -> np.ndarray:
    if arr.dtype == np.float16 or arr.dtype == np.float32:
        return arr.astype(np.float32)
    if not quant or not quant["scale"]:
        raise ValueError("DEQUANTIZE of an integer tensor without quantization parameters")
    scale = np.asarray(quant["scale"], np.float32)
    zp = np.asarray(quant["zero_point"] or [0], np.float32)
    if scale.size > 1:
        shape = [1] * arr.ndim
        shape[quant["quantized_dimension"]] = -1
        scale, zp = scale.reshape(shape), zp.reshape(shape)
    return ((arr.astype(np.float32) - zp) * scale).astype(np.float32)


def _quantization(tensor) -> dict[str, Any] | None:
    q = tensor.Quantization()
    if q is None:
        return None
    scale = q.ScaleAsNumpy()
    zp = q.ZeroPointAsNumpy()
    return {
        "scale": [] if isinstance(scale, int) else [float(v) for v in scale],
        "zero_point": [] if isinstance(zp, int) else [int(v) for v in zp],
        "quantized_dimension": int(q.QuantizedDimension()),
    }


def parse_tflite(source: str | Path | bytes, subgraph: int = 0) -> TFLiteGraph:
    """Parse a ``.tflite`` file (path or bytes) into a :class:`TFLiteGraph`."""
    buf = source if isinstance(source, (bytes, bytearray)) else Path(source).read_bytes()
    model = tflite.Model.GetRootAsModel(buf, 0)
    if model.SubgraphsLength() <= subgraph:
        raise ValueError(f"model has {model.SubgraphsLength()} subgraphs, asked for #{subgraph}")
    g = model.Subgraphs(subgraph)

    opcodes = []
    for i in range(model.OperatorCodesLength()):
        oc = model.OperatorCodes(i)
        code = max(oc.BuiltinCode(), oc.DeprecatedBuiltinCode())
        if code == tflite.BuiltinOperator.CUSTOM:
            opcodes.append("CUSTOM:" + (oc.CustomCode() or b"").decode())
        else:
            opcodes.append(BUILTIN_OPCODE2NAME.get(code, f"OPCODE_{code}"))

    tensors: dict[int, TensorInfo] = {}
    constants: dict[int, np.ndarray] = {}
    sparse: dict[int, dict[str, Any]] = {}
    quant: dict[int, dict[str, Any] | None] = {}
    for t in range(g.TensorsLength()):
        T = g.Tensors(t)
        shape = tuple(int(s) for s in T.ShapeAsNumpy()) if T.ShapeLength() else ()
        ttype = T.Type()
        if ttype not in _NP_DTYPES:
            raise ValueError(f"tensor {t}: unsupported TFLite tensor type {ttype}")
        dtype = np.dtype(_NP_DTYPES[ttype])
        tensors[t] = TensorInfo(t, (T.Name() or b"").decode(), shape, dtype.name)
        quant[t] = _quantization(T)
        b = model.Buffers(T.Buffer()) if T.Buffer() < model.BuffersLength() else None
        if b is None:
            continue
        if b.DataLength() > 0:
            raw = b.DataAsNumpy().tobytes()
        elif b.Offset() > 1:  # large models keep buffers after the flatbuffer
            raw = bytes(buf[b.Offset(): b.Offset() + b.Size()])
        else:
            continue
        arr = np.frombuffer(raw, dtype).copy()
        sp = _sparsity(T)
        if sp is not None:
            sparse[t] = sp
            constants[t] = arr  # stored values only; densified below
        else:
            constants[t] = arr.reshape(shape)

    ops: list[Op] = []
    for i in range(g.OperatorsLength()):
        o = g.Operators(i)
        otype = opcodes[o.OpcodeIndex()]
        ins = [int(v) for v in o.InputsAsNumpy()] if o.InputsLength() else []
        outs = [int(v) for v in o.OutputsAsNumpy()] if o.OutputsLength() else []
        if otype in ("DENSIFY", "DEQUANTIZE") and ins and all(t in constants for t in ins):
            src = constants[ins[0]]
            if otype == "DENSIFY":
                if ins[0] not in sparse:
                    raise ValueError(f"op {i}: DENSIFY input {ins[0]} has no sparsity parameters")
                val = densify(src, tensors[ins[0]].shape, sparse[ins[0]])
            else:
                if ins[0] in sparse:
                    raise ValueError(f"op {i}: DEQUANTIZE of a sparse tensor (needs DENSIFY first)")
                val = _dequantize(src, quant[ins[0]])
            out_info = tensors[outs[0]]
            constants[outs[0]] = val.reshape(out_info.shape)
            tensors[outs[0]] = TensorInfo(out_info.index, out_info.name, out_info.shape, val.dtype.name)
            continue
        ops.append(Op(i, otype, ins, outs, _read_options(o)))

    for op in ops:
        for t in op.inputs:
            if t in sparse and t in constants and constants[t].shape != tensors[t].shape:
                raise ValueError(f"op {op.index} ({op.type}) consumes sparse tensor {t} without DENSIFY")

    # drop constants nobody consumes any more (e.g. the fp16 sources of folded ops)
    used = {t for op in ops for t in op.inputs} | set(int(v) for v in g.OutputsAsNumpy())
    constants = {t: v for t, v in constants.items() if t in used}

    return TFLiteGraph(
        tensors=tensors,
        constants=constants,
        ops=ops,
        inputs=[int(v) for v in g.InputsAsNumpy()],
        outputs=[int(v) for v in g.OutputsAsNumpy()],
    )

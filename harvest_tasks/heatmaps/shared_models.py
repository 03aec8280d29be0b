"""The networks a process runs inference with, loaded once and shared by every task in it: the
heatmap model by spec, device and checkpoint file (`inference_model`), and the BlazePose person
detector by device (`load_detector`). Shared models are only for inference, never to train:
`load_heatmap_model` gives a copy of one's own. On a CPU, the BlazePose networks among them run
channels-last (`_inference_layout`)."""

from __future__ import annotations

import functools
import threading

import torch

from harvest_tasks.device import default_device
from harvest_tasks.heatmaps.heatmap_model import HeatmapModel
from harvest_tasks.heatmaps.models.blazepose_detector import BlazePoseDetector
from harvest_tasks.heatmaps.models.tflite_torch import TFLiteModule
from harvest_tasks.heatmaps.registry import DEFAULT_MODEL, load_heatmap_model, parse_model_spec

__all__ = ["inference_model", "load_detector"]

# Models loaded for inference, by spec, device and the checkpoint file's size and mtime: every
# chunk task of a run rebuilds its context, and building BlazePose costs most of a second.
_INFERENCE_MODELS: dict[tuple, HeatmapModel] = {}
_INFERENCE_LOCK = threading.Lock()


def inference_model(model_id: str = DEFAULT_MODEL, device: torch.device | str | None = None) -> HeatmapModel:
    """load_heatmap_model, loaded once per process for the same spec, device and checkpoint file.
    The model is shared: only for inference, never to train (load_heatmap_model gives a copy of
    one's own)."""
    spec = parse_model_spec(model_id)
    device = default_device(device)
    checkpoint = None
    if spec.checkpoint is not None and spec.checkpoint.is_file():
        stat = spec.checkpoint.stat()
        checkpoint = (str(spec.checkpoint.resolve()), stat.st_size, stat.st_mtime_ns)
    key = (model_id, str(device), checkpoint)
    with _INFERENCE_LOCK:
        if key not in _INFERENCE_MODELS:
            if len(_INFERENCE_MODELS) >= 4:
                _INFERENCE_MODELS.clear()
            model = load_heatmap_model(model_id, device)
            _inference_layout(model.module, model.device)
            _INFERENCE_MODELS[key] = model
        return _INFERENCE_MODELS[key]


@functools.lru_cache(maxsize=4)
def load_detector(device: str = "cpu") -> BlazePoseDetector:
    """The BlazePose detector on `device` (a device string, e.g. "cpu", "cuda:0"), in eval mode."""
    detector = BlazePoseDetector.from_pretrained().to(device).eval()
    _inference_layout(detector, torch.device(device))
    return detector


def _inference_layout(module: torch.nn.Module, device: torch.device) -> None:
    """A converted TFLite network (BlazePose's landmark networks, its detector) channels-last on a
    CPU. There oneDNN's convolutions, most of them depthwise, run faster on channels-last memory:
    a landmark crop and a detector tile took about half the time (docs/measurements.md, BlazePose heatmaps:
    the channels-last entries). The outputs move by float rounding only (about 4e-4 on the
    logits, within the tests' tolerance of the original .tflite). On CUDA the layout stays
    contiguous: it has not been measured there (this project's machines have no GPU), and cuDNN
    picks its own kernels for each layout. Other heatmap models (hourglass, a user's) are left
    as they are."""
    if device.type == "cpu" and isinstance(module, TFLiteModule):
        module.channels_last()

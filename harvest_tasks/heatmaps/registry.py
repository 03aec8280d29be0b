"""Heatmap models by spec: `load_heatmap_model(spec, device) -> HeatmapModel`.

Model specs (`HeatmapConfig.model`)::

    blazepose-full                       BlazePose GHUM full landmark network (mediapipe==0.10.21 wheel), default
    blazepose-full@/path/finetuned.pt    the same architecture with weights of our own (e.g. fine-tuned)
    blazepose-heavy[@/path/ckpt.pt]      BlazePose GHUM heavy (npm @mediapipe/pose@0.5.1675469404), 4.3x the weights
    blazepose-lite[@/path/ckpt.pt]       BlazePose GHUM lite (the same npm package), 0.43x the weights
    hourglass                            our small stacked hourglass, randomly initialised (seed 0)
    hourglass@/path/ckpt.pt              ... with trained weights
    torch:my_pkg.net:Net@/path/ckpt.pt   a user's own torch.nn.Module class, built as `Net()`, with weights

Checkpoints are read as plain state dicts only (`harvest_tasks.heatmaps.checkpoints`); one that
does not fit the architecture is a one-line ValueError naming the mismatch.

A user class may set these class attributes (defaults in brackets): `joint_names` [COCO-17],
`input_size` [256], `heatmap_size` [64], `heatmap_offset` [0.5], `outputs_logits` [True; False:
the outputs are scores already, negatives are clipped at 0] (see `harvest_tasks.heatmaps.heatmap_model`).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from harvest_tasks.device import default_device
from harvest_tasks.heatmaps.checkpoints import load_checkpoint_into
from harvest_tasks.heatmaps.heatmap_model import HeatmapModel
from harvest_tasks.heatmaps.models.blazepose import BLAZEPOSE_VARIANTS, COCO17_NAMES, BlazePoseHeatmaps
from harvest_tasks.heatmaps.models.cache import ModelError
from harvest_tasks.heatmaps.models.hourglass import StackedHourglass

__all__ = ["DEFAULT_MODEL", "ModelSpec", "parse_model_spec", "load_heatmap_model"]

DEFAULT_MODEL = "blazepose-full"


@dataclass(frozen=True)
class ModelSpec:
    """A parsed model spec: `name` is a registry id or 'torch'; `target` 'module.path:ClassName'."""

    name: str
    target: str | None = None
    checkpoint: Path | None = None


def parse_model_spec(spec: str) -> ModelSpec:
    """`<id>[@<checkpoint>]` or `torch:<module.path>:<ClassName>@<checkpoint>` (see the module doc)."""
    text = spec.strip()
    head, at, tail = text.partition("@")
    if at and not tail:
        raise ModelError(f"model {spec!r}: nothing after '@' (expected a checkpoint path)")
    checkpoint = Path(tail).expanduser() if at else None
    if head.startswith("torch:"):
        target = head[len("torch:"):]
        module_name, colon, class_name = target.partition(":")
        if not colon or not module_name or not class_name.isidentifier() or not all(
                part.isidentifier() for part in module_name.split(".")):
            raise ModelError(f"model {spec!r}: expected torch:<module.path>:<ClassName>@<checkpoint.pt>")
        if checkpoint is None:
            raise ModelError(f"model {spec!r}: a user model needs its weights: torch:{target}@<checkpoint.pt>")
        return ModelSpec("torch", target, checkpoint)
    if head not in _REGISTRY:
        raise ModelError(f"unknown heatmap model {head!r}; known: {sorted(_REGISTRY)} or "
                         "torch:<module.path>:<ClassName>@<checkpoint.pt>")
    return ModelSpec(head, None, checkpoint)


def _load_blazepose(spec: ModelSpec, device) -> HeatmapModel:
    """Any variant of BLAZEPOSE_VARIANTS: fetched and converted into the cache on first use."""
    from harvest_tasks.heatmaps.models.fetch import load_spec, load_state_dict, pull_models

    cached_name = BLAZEPOSE_VARIANTS[spec.name]
    try:
        files = pull_models(names=(cached_name,))[cached_name]
    except ModelError as err:  # the same class, its one line prefixed by the model the user asked for
        raise type(err)(f"heatmap model {spec.name}: {err}") from None
    module = BlazePoseHeatmaps(load_spec(files.spec), load_state_dict(files.state_dict))
    if spec.checkpoint is not None:
        load_checkpoint_into(module, spec.checkpoint, spec.name)
    return HeatmapModel(_spec_text(spec), module, heatmap_offset=0.0, device=device)


def _load_hourglass(spec: ModelSpec, device) -> HeatmapModel:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        module = StackedHourglass(num_joints=len(COCO17_NAMES))
    if spec.checkpoint is not None:
        load_checkpoint_into(module, spec.checkpoint, "hourglass (StackedHourglass 2x64, depth 4)")
    return HeatmapModel(_spec_text(spec), module, heatmap_offset=0.5, device=device)


def _load_user_class(spec: ModelSpec, device) -> HeatmapModel:
    module_name, _, class_name = spec.target.partition(":")
    try:
        cls = getattr(importlib.import_module(module_name), class_name)
    except ImportError as err:
        raise ModelError(f"model torch:{spec.target}: cannot import {module_name}: {err}") from None
    except AttributeError:
        raise ModelError(f"model torch:{spec.target}: module {module_name} has no {class_name}") from None
    if not (isinstance(cls, type) and issubclass(cls, nn.Module)):
        raise ModelError(f"model torch:{spec.target}: {class_name} is not a torch.nn.Module class")
    try:
        module = cls()
    except TypeError as err:
        raise ModelError(f"model torch:{spec.target}: {class_name}() must build without arguments: {err}") from None
    load_checkpoint_into(module, spec.checkpoint, f"{spec.target}")
    model = HeatmapModel(
        _spec_text(spec), module,
        joint_names=getattr(cls, "joint_names", COCO17_NAMES),
        input_size=getattr(cls, "input_size", 256),
        heatmap_size=getattr(cls, "heatmap_size", 64),
        heatmap_offset=getattr(cls, "heatmap_offset", 0.5),
        outputs_logits=getattr(cls, "outputs_logits", True),
        device=device,
    )
    probe = torch.zeros(1, 3, model.input_size, model.input_size)
    model.heatmaps(probe)  # fails now, with the shapes, rather than in the middle of a run
    return model


def _spec_text(spec: ModelSpec) -> str:
    head = f"torch:{spec.target}" if spec.name == "torch" else spec.name
    return head + (f"@{spec.checkpoint}" if spec.checkpoint is not None else "")


_REGISTRY: dict[str, Callable[[ModelSpec, torch.device | None], HeatmapModel]] = {
    **dict.fromkeys(BLAZEPOSE_VARIANTS, _load_blazepose),
    "hourglass": _load_hourglass,
}


def load_heatmap_model(model_id: str = DEFAULT_MODEL, device: torch.device | str | None = None) -> HeatmapModel:
    """A ready heatmap model for a spec (see the module doc); CUDA when available unless `device`.
    A model of one's own, to train or to run; `harvest_tasks.heatmaps.shared_models` keeps one per
    process for inference."""
    spec = parse_model_spec(model_id)
    device = default_device(device)
    if spec.name == "torch":
        return _load_user_class(spec, device)
    return _REGISTRY[spec.name](spec, device)

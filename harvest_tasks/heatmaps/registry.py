"""Heatmap models behind one small interface: `load_heatmap_model(spec, device) -> HeatmapModel`.

Model specs (`HeatmapConfig.model`)::

    blazepose-full                       BlazePose-Full landmark network (MediaPipe 0.10.21), default
    blazepose-full@/path/finetuned.pt    the same architecture with weights of our own (e.g. fine-tuned)
    hourglass                            our small stacked hourglass, randomly initialised (seed 0)
    hourglass@/path/ckpt.pt              ... with trained weights
    torch:my_pkg.net:Net@/path/ckpt.pt   a user's own torch.nn.Module class, built as `Net()`, with weights

Checkpoints are read with `torch.load(path, weights_only=True)` only: a plain state dict (optionally
under a "state_dict" or "model" key, "module." prefixes stripped). Nothing else is unpickled. A
checkpoint that does not fit the architecture is a one-line ValueError naming the mismatch.

A model maps crops (B, 3, S, S) float RGB in [0, 1] (S = `input_size`, 256) to heatmaps
(B, J, H, H) (H = `heatmap_size`, 64), J = len(`joint_names`), COCO-17 by default.
`heatmaps()` returns non-negative scores (sigmoid of the logits). A user class may set these class
attributes (defaults in brackets): `joint_names` [COCO-17], `input_size` [256], `heatmap_size`
[64], `heatmap_offset` [0.5], `outputs_logits` [True; False: the outputs are scores already,
negatives are clipped at 0].

`heatmap_offset` ties heatmap cells to the crop: cell u covers normalised crop coordinate
(u + offset) / H (0..1 across the crop). 0.5 means cell centres (a stride-4 network whose cell u
sees crop pixels 4u..4u+3); BlazePose's heatmaps are aligned to cell corners (offset 0: its
landmark x = 4 * u exactly, measured against its own landmark regression).
"""

from __future__ import annotations

import hashlib
import importlib
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from harvest_tasks.device import default_device
from harvest_tasks.heatmaps.models.blazepose import COCO17_FROM_BLAZEPOSE, COCO17_NAMES, BlazePoseLandmark
from harvest_tasks.heatmaps.models.cache import ModelError

__all__ = [
    "DEFAULT_MODEL",
    "HeatmapModel",
    "ModelSpec",
    "StackedHourglass",
    "BlazePoseHeatmaps",
    "parse_model_spec",
    "inference_model",
    "load_heatmap_model",
    "state_dict_sha256",
]

DEFAULT_MODEL = "blazepose-full"

# Crops per forward pass on a CPU. The convolutions are bound by memory traffic there, and the
# activations of a few crops stay in the caches: BlazePose took 9-10 ms per crop in passes of 4
# against 14-15 ms in one pass of 16 on this project's 2-core CPU (16 crops, both at 2 threads),
# with identical outputs (each crop's result does not depend on its batch). GPUs take a batch whole.
CPU_PASS_CROPS = 4


def state_dict_sha256(module_or_state: nn.Module | Mapping[str, torch.Tensor]) -> str:
    """Content hash of weights: sorted names, dtypes, shapes and bytes (independent of the file)."""
    state = module_or_state.state_dict() if isinstance(module_or_state, nn.Module) else module_or_state
    digest = hashlib.sha256()
    for name in sorted(state):
        tensor = state[name]
        if not isinstance(tensor, torch.Tensor):
            continue
        tensor = tensor.detach().to("cpu").contiguous().reshape(-1)
        digest.update(f"{name}|{tensor.dtype}|{tuple(state[name].shape)}|".encode())
        digest.update(tensor.view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


class HeatmapModel:
    """A heatmap network with what the pipeline needs to know about it.

    `module` is the torch module itself (crops -> raw outputs), for fine-tuning; `heatmaps()` is
    inference: no gradients, on the model's device, returns scores >= 0 on that device.
    """

    def __init__(self, model_id: str, module: nn.Module, *, joint_names=COCO17_NAMES, input_size: int = 256,
                 heatmap_size: int = 64, heatmap_offset: float = 0.5, outputs_logits: bool = True,
                 device: torch.device | str | None = None, weights_sha256: str | None = None):
        self.model_id = model_id
        self.device = default_device(device)
        self.module = module.to(self.device).eval()
        self.joint_names = tuple(joint_names)
        self.input_size = int(input_size)
        self.heatmap_size = int(heatmap_size)
        self.heatmap_offset = float(heatmap_offset)
        self.outputs_logits = bool(outputs_logits)
        self.weights_sha256 = weights_sha256 or state_dict_sha256(self.module)

    def __repr__(self) -> str:
        return (f"HeatmapModel({self.model_id!r}, {self.input_size}->{len(self.joint_names)}x{self.heatmap_size}^2, "
                f"device={self.device}, sha256={self.weights_sha256[:12]})")

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    def heatmaps(self, crops: torch.Tensor) -> torch.Tensor:
        """crops (B, 3, S, S) RGB in [0, 1] -> (B, J, H, H) float32 scores >= 0 on `self.device`."""
        s = self.input_size
        if crops.dim() != 4 or tuple(crops.shape[1:]) != (3, s, s):
            raise ValueError(f"{self.model_id}: expected crops (B, 3, {s}, {s}), got {tuple(crops.shape)}")
        crops = crops.to(self.device, torch.float32, non_blocking=True)
        step = CPU_PASS_CROPS if self.device.type == "cpu" else max(1, len(crops))
        with torch.inference_mode():
            parts = [self._scores(self.module(crops[i:i + step]), len(crops[i:i + step]))
                     for i in range(0, max(len(crops), 1), step)]  # no crops: one empty pass, as before
            return parts[0] if len(parts) == 1 else torch.cat(parts)

    def _scores(self, out, batch: int) -> torch.Tensor:
        if isinstance(out, (list, tuple)):  # stacked networks: the last stack's output
            out = out[-1]
        expected = (batch, self.num_joints, self.heatmap_size, self.heatmap_size)
        if not isinstance(out, torch.Tensor) or tuple(out.shape) != expected:
            got = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
            raise ModelError(f"{self.model_id}: the model returned {got}, expected heatmaps {expected}")
        out = out.float()
        return torch.sigmoid(out) if self.outputs_logits else out.clamp_min(0.0)


# --------------------------------------------------------------------------- architectures

class BlazePoseHeatmaps(BlazePoseLandmark):
    """BlazePose-Full whose forward returns its COCO-17 heatmap logits (B, 17, 64, 64).

    Same parameters (and state-dict keys) as `BlazePoseLandmark`, so fine-tuned weights saved from
    either load into the other."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        logits = super().forward(x, outputs=["heatmap_logits"])["heatmap_logits"]
        return logits.index_select(1, torch.as_tensor(COCO17_FROM_BLAZEPOSE, device=logits.device))


class _Residual(nn.Module):
    """Pre-activation bottleneck residual block (Newell et al. 2016)."""

    def __init__(self, cin: int, cout: int):
        super().__init__()
        mid = cout // 2
        self.body = nn.Sequential(
            nn.BatchNorm2d(cin), nn.ReLU(inplace=True), nn.Conv2d(cin, mid, 1),
            nn.BatchNorm2d(mid), nn.ReLU(inplace=True), nn.Conv2d(mid, mid, 3, padding=1),
            nn.BatchNorm2d(mid), nn.ReLU(inplace=True), nn.Conv2d(mid, cout, 1),
        )
        self.skip = nn.Identity() if cin == cout else nn.Conv2d(cin, cout, 1)

    def forward(self, x):
        return self.body(x) + self.skip(x)


class _Hourglass(nn.Module):
    def __init__(self, depth: int, channels: int):
        super().__init__()
        self.up = _Residual(channels, channels)
        self.down = _Residual(channels, channels)
        self.inner = _Hourglass(depth - 1, channels) if depth > 1 else _Residual(channels, channels)
        self.after = _Residual(channels, channels)

    def forward(self, x):
        low = self.after(self.inner(self.down(nn.functional.max_pool2d(x, 2))))
        return self.up(x) + nn.functional.interpolate(low, scale_factor=2, mode="nearest")


class StackedHourglass(nn.Module):
    """A small stacked-hourglass network (Newell et al., ECCV 2016), ours, for fine-tuning studies.

    256x256 RGB [0, 1] -> stem (7x7 stride-2 conv, residual, 2x2 max-pool, two residuals) at 64x64 ->
    `stacks` hourglasses of `depth` halvings (64 -> 4 pixels) with `channels` features, each
    followed by a residual, a 1x1 conv and a 1x1 head to `num_joints` heatmap logits; between stacks
    features and predictions are merged back (intermediate supervision). The defaults (2 stacks, 64
    channels, depth 4) have about 0.45 M parameters. `forward` returns the last stack's logits
    (B, J, 64, 64); `forward_stacks` every stack's, for a loss on each. Heatmap cell u is centred
    on crop pixels 4u..4u+3 (heatmap_offset 0.5).
    """

    def __init__(self, num_joints: int = 17, channels: int = 64, stacks: int = 2, depth: int = 4):
        super().__init__()
        half = channels // 2
        self.stem = nn.Sequential(
            nn.Conv2d(3, half, 7, stride=2, padding=3), nn.BatchNorm2d(half), nn.ReLU(inplace=True),
            _Residual(half, channels), nn.MaxPool2d(2), _Residual(channels, channels), _Residual(channels, channels),
        )
        self.hourglasses = nn.ModuleList(_Hourglass(depth, channels) for _ in range(stacks))
        self.features = nn.ModuleList(
            nn.Sequential(_Residual(channels, channels), nn.Conv2d(channels, channels, 1),
                          nn.BatchNorm2d(channels), nn.ReLU(inplace=True)) for _ in range(stacks))
        self.heads = nn.ModuleList(nn.Conv2d(channels, num_joints, 1) for _ in range(stacks))
        self.merge_features = nn.ModuleList(nn.Conv2d(channels, channels, 1) for _ in range(stacks - 1))
        self.merge_heatmaps = nn.ModuleList(nn.Conv2d(num_joints, channels, 1) for _ in range(stacks - 1))

    def forward_stacks(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(x - 0.5)
        outputs = []
        for i, hourglass in enumerate(self.hourglasses):
            features = self.features[i](hourglass(x))
            logits = self.heads[i](features)
            outputs.append(logits)
            if i < len(self.hourglasses) - 1:
                x = x + self.merge_features[i](features) + self.merge_heatmaps[i](logits)
        return outputs

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_stacks(x)[-1]


# --------------------------------------------------------------------------- specs and loading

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


def _read_checkpoint(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise ModelError(f"checkpoint {path} does not exist")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - unpickling errors come in many types
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ModelError(f"checkpoint {path} is not a plain torch state dict (read with weights_only=True): "
                         f"{first[:200]}") from None
    if isinstance(data, Mapping):
        for key in ("state_dict", "model", "model_state_dict"):
            if isinstance(data.get(key), Mapping):
                data = data[key]
                break
    if not isinstance(data, Mapping) or not all(isinstance(v, torch.Tensor) for v in data.values()):
        raise ModelError(f"checkpoint {path} holds {type(data).__name__}, not a state dict of tensors")
    state = dict(data)
    if state and all(k.startswith("module.") for k in state):
        state = {k[len("module."):]: v for k, v in state.items()}
    return state


def _abbreviated(names: list[str], limit: int = 3) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f" (+{len(names) - limit} more)" if len(names) > limit else "")


def load_checkpoint_into(module: nn.Module, path: Path, what: str) -> dict[str, torch.Tensor]:
    """Load a weights-only checkpoint into `module`; a one-line ValueError naming any mismatch."""
    state = _read_checkpoint(path)
    expected = module.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    wrong = [f"{k} {tuple(state[k].shape)} in the checkpoint vs {tuple(v.shape)} in the model"
             for k, v in expected.items() if k in state and tuple(state[k].shape) != tuple(v.shape)]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing keys: {_abbreviated(missing)}")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected keys: {_abbreviated(unexpected)}")
    if wrong:
        problems.append(f"shape of {_abbreviated(wrong, 2)}")
    if problems:
        raise ModelError(f"checkpoint {path} does not fit {what}: " + "; ".join(problems))
    module.load_state_dict(state, strict=True)
    return state


def _load_blazepose(spec: ModelSpec, device) -> HeatmapModel:
    from harvest_tasks.heatmaps.models.fetch import load_spec, load_state_dict, pull_models

    files = pull_models(names=("pose_landmark_full",))["pose_landmark_full"]
    module = BlazePoseHeatmaps(load_spec(files.spec), load_state_dict(files.state_dict))
    if spec.checkpoint is not None:
        load_checkpoint_into(module, spec.checkpoint, "blazepose-full")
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
    "blazepose-full": _load_blazepose,
    "hourglass": _load_hourglass,
}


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
            _INFERENCE_MODELS[key] = load_heatmap_model(model_id, device)
        return _INFERENCE_MODELS[key]


def load_heatmap_model(model_id: str = DEFAULT_MODEL, device: torch.device | str | None = None) -> HeatmapModel:
    """A ready heatmap model for a spec (see the module doc); CUDA when available unless `device`."""
    spec = parse_model_spec(model_id)
    device = default_device(device)
    if spec.name == "torch":
        return _load_user_class(spec, device)
    return _REGISTRY[spec.name](spec, device)

"""Weights on disk: reading a checkpoint (a plain state dict, nothing else unpickled), loading it
into a module with a one-line error naming any mismatch, and the content hash of weights.

Checkpoints are read with `torch.load(path, weights_only=True)` only: a plain state dict (optionally
under a "state_dict", "model" or "model_state_dict" key, "module." prefixes stripped).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from harvest_tasks.heatmaps.models.cache import ModelError

__all__ = ["load_checkpoint_into", "state_dict_sha256"]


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

"""The torch device the 2D models and PS compute on."""

from __future__ import annotations

import os

import torch

# Names the device of every stage of this process (`harvest bench ... --device` sets it).
DEVICE_ENV = "HARVEST_DEVICE"


def default_device(device: torch.device | str | None = None) -> torch.device:
    """`device` as a torch.device; when None, $HARVEST_DEVICE if set, else CUDA if this machine has
    it, else the CPU."""
    if device is not None:
        return torch.device(device)
    if os.environ.get(DEVICE_ENV):
        return torch.device(os.environ[DEVICE_ENV])
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")

"""`HeatmapModel`: a heatmap network with what the pipeline needs to know about it.

A model maps crops (B, 3, S, S) float RGB in [0, 1] (S = `input_size`, 256) to heatmaps
(B, J, H, H) (H = `heatmap_size`, 64), J = len(`joint_names`), COCO-17 by default.
`heatmaps()` returns non-negative scores (sigmoid of the logits, or the outputs clipped at 0 when
`outputs_logits` is False).

`heatmap_offset` ties heatmap cells to the crop: cell u covers normalised crop coordinate
(u + offset) / H (0..1 across the crop). 0.5 means cell centres (a stride-4 network whose cell u
sees crop pixels 4u..4u+3); BlazePose's heatmaps are aligned to cell corners (offset 0: its
landmark x = 4 * u exactly, measured against its own landmark regression).
"""

from __future__ import annotations

import torch
from torch import nn

from harvest_tasks.device import default_device
from harvest_tasks.heatmaps.checkpoints import state_dict_sha256
from harvest_tasks.heatmaps.models.blazepose import COCO17_NAMES
from harvest_tasks.heatmaps.models.cache import ModelError

__all__ = ["CPU_PASS_CROPS", "HeatmapModel"]

# Crops per forward pass on a CPU. The convolutions are bound by memory traffic there, and the
# activations of a few crops stay in the caches: BlazePose took 9-10 ms per crop in passes of 4
# against 14-15 ms in one pass of 16 on this project's 2-core CPU (16 crops, both at 2 threads),
# with identical outputs (each crop's result does not depend on its batch). GPUs take a batch whole.
CPU_PASS_CROPS = 4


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
                     for i in range(0, max(len(crops), 1), step)]  # no crops: one empty pass, (0, J, H, H)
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

"""Fine-tuning a heatmap model on view annotations: weighted MSE on the heatmaps, RMSprop."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from harvest_tasks.geometry.crops import crop_to_heatmap, heatmap_to_crop
from harvest_tasks.products.personalize.augment import augment_sample, augmentation_affine, draw_augmentation
from harvest_tasks.products.personalize.config import PAPER_LEARNING_RATE, PersonalizeConfig
from harvest_tasks.products.personalize.targets import gaussian_heatmaps

__all__ = ["TrainingSet", "masked_heatmap_loss", "fine_tune", "training_step"]


def masked_heatmap_loss(outputs: torch.Tensor | Sequence[torch.Tensor], targets: torch.Tensor, weight: torch.Tensor,
                        logits: bool = True) -> torch.Tensor:
    """Mean squared error between heatmaps and targets (B, J, H, W), each joint's term times its
    weight (B, J) in [0, 1] (a selection weight; a bool mask weighs 0 or 1), over the weights' sum:
    joints of weight 0 contribute nothing (not even to the normaliser), and the loss moves
    continuously with the weights. `outputs` are logits (sigmoid taken: the loss is on the heatmap
    scores the pipeline fuses) unless `logits` is False; a list of stacks' outputs (stacked
    hourglass) sums the loss over stacks."""
    if isinstance(outputs, (list, tuple)):
        return sum(masked_heatmap_loss(o, targets, weight, logits) for o in outputs)
    scores = torch.sigmoid(outputs) if logits else outputs
    per_joint = (scores - targets).pow(2).mean(dim=(-1, -2))  # (B, J)
    weight = weight.to(per_joint.dtype)
    return (per_joint * weight).sum() / weight.sum().clamp_min(1.0)


@dataclass
class TrainingSet:
    """View samples for fine-tuning: context crops and their joints.

    contexts (N, Sc, Sc, 3) uint8 RGB, centred on each crop; points (N, J, 2) crop pixel indices;
    weight (N, J) float32 in [0, 1], each joint's factor in the loss (0: not a target). Heatmap
    geometry: `input_size`, `heatmap_size`, `heatmap_offset` of the model.
    """

    contexts: np.ndarray
    points: np.ndarray
    weight: np.ndarray
    input_size: int
    heatmap_size: int
    heatmap_offset: float
    flip_permutation: tuple[int, ...]

    @classmethod
    def from_heatmap_points(cls, contexts, uv, weight, input_size, heatmap_size, heatmap_offset, flip_permutation):
        """`weight` (N, J): the joints' loss weights (a bool mask weighs its joints 1)."""
        points = heatmap_to_crop(uv, input_size, heatmap_size, heatmap_offset)
        return cls(np.asarray(contexts), points, np.asarray(weight, np.float32), int(input_size), int(heatmap_size),
                   float(heatmap_offset), tuple(flip_permutation))

    def __len__(self) -> int:
        return len(self.contexts)

    def batch(self, indices: Sequence[int], rng: np.random.Generator | None, config: PersonalizeConfig,
              sigma: float | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """x (B, 3, S, S) in [0, 1], targets (B, J, H, H), weight (B, J) float32 (0 for a joint the
        augmentation moved outside the heatmap); augmented when `rng` is given."""
        s, h = self.input_size, self.heatmap_size
        images, targets, weights = [], [], []
        for i in indices:
            angle, scale, flip = draw_augmentation(rng, config.rotation_deg, config.scale, config.flip)
            affine = augmentation_affine(s, angle, scale, flip)
            image, points, weight = augment_sample(self.contexts[i], s, self.points[i], self.weight[i], affine, flip,
                                                   self.flip_permutation)
            uv = crop_to_heatmap(points, s, h, self.heatmap_offset)
            weight = np.where((uv >= -0.5).all(-1) & (uv <= h - 0.5).all(-1), weight, 0).astype(np.float32)
            uv = np.where(weight[:, None] > 0, uv, np.nan)
            images.append(image)
            targets.append(gaussian_heatmaps(uv, h, config.sigma if sigma is None else sigma))
            weights.append(weight)
        x = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float().div_(255.0)
        return x, torch.from_numpy(np.stack(targets)), torch.from_numpy(np.stack(weights))


def training_step(module: nn.Module, optimizer: torch.optim.Optimizer, x: torch.Tensor, targets: torch.Tensor,
                  weight: torch.Tensor, logits: bool = True) -> float:
    optimizer.zero_grad(set_to_none=True)
    out = module.forward_stacks(x) if hasattr(module, "forward_stacks") else module(x)
    loss = masked_heatmap_loss(out, targets, weight, logits)
    loss.backward()
    optimizer.step()
    return float(loss.detach())


def fine_tune(module: nn.Module, data: TrainingSet, config: PersonalizeConfig, device: torch.device | str,
              progress: Callable[[str, int, int], None] | None = None, logits: bool = True,
              learning_rate: float | None = None) -> dict:
    """Fine-tune `module` in place (RMSprop, weighted MSE, augmented batches) for `config.epochs`.
    `learning_rate` defaults to the config's, else the paper's 2.5e-4.
    Returns figures: mean loss per epoch, steps, seconds."""
    device = torch.device(device)
    module.to(device).train()
    lr = learning_rate or config.learning_rate or PAPER_LEARNING_RATE
    optimizer = torch.optim.RMSprop(module.parameters(), lr=lr)
    rng = np.random.default_rng(config.seed)
    torch.manual_seed(config.seed)
    steps_per_epoch = math.ceil(len(data) / config.batch_size)
    losses: list[float] = []
    started = time.perf_counter()
    for epoch in range(config.epochs):
        order = rng.permutation(len(data))
        total = 0.0
        for step in range(steps_per_epoch):
            idx = order[step * config.batch_size:(step + 1) * config.batch_size]
            x, targets, weight = data.batch(idx, rng, config)
            total += training_step(module, optimizer, x.to(device), targets.to(device), weight.to(device), logits)
            if progress is not None:
                progress(f"fine-tune epoch {epoch + 1}/{config.epochs}", step + 1, steps_per_epoch)
        losses.append(total / steps_per_epoch)
    module.eval()
    return {"epoch_losses": [round(v, 7) for v in losses], "steps": steps_per_epoch * config.epochs,
            "samples": len(data), "learning_rate": lr, "seconds": round(time.perf_counter() - started, 2)}

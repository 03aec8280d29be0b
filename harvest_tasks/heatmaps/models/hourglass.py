"""Our stacked-hourglass network (Newell et al., ECCV 2016) and its building blocks, the
pre-activation residual and the hourglass, which the single-view network reuses."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["Residual", "Hourglass", "StackedHourglass"]


class Residual(nn.Module):
    """Pre-activation bottleneck residual block (Newell et al. 2016): (B, cin, H, W) -> (B, cout, H, W)."""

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


class Hourglass(nn.Module):
    """One hourglass of `depth` halvings: (B, channels, H, W) -> the same shape (H, W divisible by
    2 ** depth)."""

    def __init__(self, depth: int, channels: int):
        super().__init__()
        self.up = Residual(channels, channels)
        self.down = Residual(channels, channels)
        self.inner = Hourglass(depth - 1, channels) if depth > 1 else Residual(channels, channels)
        self.after = Residual(channels, channels)

    def forward(self, x):
        low = self.after(self.inner(self.down(nn.functional.max_pool2d(x, 2))))
        return self.up(x) + nn.functional.interpolate(low, scale_factor=2, mode="nearest")


class StackedHourglass(nn.Module):
    """A small stacked-hourglass network, ours, for fine-tuning studies.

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
            Residual(half, channels), nn.MaxPool2d(2), Residual(channels, channels), Residual(channels, channels),
        )
        self.hourglasses = nn.ModuleList(Hourglass(depth, channels) for _ in range(stacks))
        self.features = nn.ModuleList(
            nn.Sequential(Residual(channels, channels), nn.Conv2d(channels, channels, 1),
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

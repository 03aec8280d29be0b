"""The single-view 3D ConvNet (docs/method.md, Single-view network): one hourglass and a fully
connected layer that regresses 3N values per crop: x, y in crop pixels and z, the camera-frame
depth of each joint relative to the root (mid-hip for COCO-17), in world units (metres for metric
rigs).

Internally the outputs are normalised against the training set: output = (target - mean pose) /
std, with the mean pose (J, 3) and one std per coordinate (x, y, z) measured on the training
targets and kept with the weights (`hyperparameters`). The fully connected layer starts at zero,
so a freshly built network predicts the mean pose exactly and training learns the deviations from
it; `decode` turns outputs into crop pixels and world units.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

# The building blocks of our stacked hourglass (same Newell et al. residual and hourglass modules).
from harvest_tasks.heatmaps.models.hourglass import Hourglass, Residual

__all__ = ["SingleView3D", "default_target_statistics"]


def default_target_statistics(num_joints: int, input_size: int) -> tuple[np.ndarray, np.ndarray]:
    """A neutral normalisation for a network built without training statistics: every joint at the
    crop centre at the root's depth; std a quarter of the crop side in x, y and 0.25 world units in z."""
    centre = (input_size - 1) / 2.0
    mean = np.tile(np.array([centre, centre, 0.0]), (num_joints, 1))
    return mean, np.array([input_size / 4.0, input_size / 4.0, 0.25])


class SingleView3D(nn.Module):
    """SxS RGB [0, 1] -> (B, J, 3) normalised (x, y, z) (module doc).

    stem (7x7 stride-2 conv, residual, 2x2 max-pool, two residuals) to S/4 x S/4 with `channels`
    features -> one hourglass of `depth` halvings -> residual + 1x1 conv -> three stride-2 3x3 convs
    to S/32 x S/32 -> one fully connected layer to 3J (zero-initialised: starts at the mean pose).

    target_mean (J, 3): mean training target (x, y crop pixels of this input size, z world units);
    target_std (3,): std of the targets about it, per coordinate.
    """

    def __init__(self, num_joints: int = 17, channels: int = 64, depth: int = 4, input_size: int = 256,
                 target_mean: Sequence | np.ndarray | None = None, target_std: Sequence | np.ndarray | None = None):
        super().__init__()
        if input_size % 32:
            raise ValueError(f"input_size must be a multiple of 32, got {input_size}")
        self.num_joints, self.channels, self.depth = int(num_joints), int(channels), int(depth)
        self.input_size = int(input_size)
        default_mean, default_std = default_target_statistics(self.num_joints, self.input_size)
        mean = np.asarray(default_mean if target_mean is None else target_mean, np.float64)
        std = np.asarray(default_std if target_std is None else target_std, np.float64)
        if mean.shape != (self.num_joints, 3) or not np.isfinite(mean).all():
            raise ValueError(f"target_mean must be finite ({self.num_joints}, 3), got shape {mean.shape}")
        if std.shape != (3,) or not (np.isfinite(std).all() and (std > 0).all()):
            raise ValueError(f"target_std must be 3 finite positive values, got {std.tolist()}")
        self.register_buffer("target_mean", torch.as_tensor(mean, dtype=torch.float32), persistent=False)
        self.register_buffer("target_std", torch.as_tensor(std, dtype=torch.float32), persistent=False)
        half = channels // 2
        self.stem = nn.Sequential(
            nn.Conv2d(3, half, 7, stride=2, padding=3), nn.BatchNorm2d(half), nn.ReLU(inplace=True),
            Residual(half, channels), nn.MaxPool2d(2), Residual(channels, channels), Residual(channels, channels),
        )
        self.hourglass = Hourglass(depth, channels)
        self.features = nn.Sequential(Residual(channels, channels), nn.Conv2d(channels, channels, 1),
                                      nn.BatchNorm2d(channels), nn.ReLU(inplace=True))
        down = []
        for _ in range(3):
            down += [nn.Conv2d(channels, channels, 3, stride=2, padding=1), nn.BatchNorm2d(channels), nn.ReLU(inplace=True)]
        self.down = nn.Sequential(*down)
        side = input_size // 32
        self.fc = nn.Linear(channels * side * side, 3 * num_joints)
        nn.init.zeros_(self.fc.weight)
        nn.init.zeros_(self.fc.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        s = self.input_size
        if x.dim() != 4 or tuple(x.shape[1:]) != (3, s, s):
            raise ValueError(f"expected crops (B, 3, {s}, {s}) RGB in [0, 1], got {tuple(x.shape)}")
        f = self.down(self.features(self.hourglass(self.stem(x - 0.5))))
        return self.fc(f.flatten(1)).view(-1, self.num_joints, 3)

    def encode(self, xyz: np.ndarray | torch.Tensor) -> torch.Tensor:
        """(..., J, 3) crop pixels + world-unit relative depth -> normalised targets."""
        t = torch.as_tensor(np.asarray(xyz) if not isinstance(xyz, torch.Tensor) else xyz, dtype=torch.float32)
        t = t.to(self.target_mean.device)
        return (t - self.target_mean) / self.target_std

    def decode(self, out: torch.Tensor) -> torch.Tensor:
        """Normalised outputs (..., J, 3) -> x, y crop pixels and z world units relative to the root."""
        return out * self.target_std + self.target_mean

    def hyperparameters(self) -> dict:
        return {"num_joints": self.num_joints, "channels": self.channels, "depth": self.depth,
                "input_size": self.input_size,
                "target_mean": [[float(v) for v in row] for row in self.target_mean.cpu().double().numpy()],
                "target_std": [float(v) for v in self.target_std.cpu().double().numpy()]}

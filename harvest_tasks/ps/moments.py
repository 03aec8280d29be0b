"""Mean and covariance of voxel marginals, in world units.

Voxel [i, j, k] has its centre at origin + voxel_size * (i, j, k) (index order [x, y, z]). The pose
estimate is each joint's marginal mean; det(covariance) is its uncertainty for annotation
selection. Moments come from the 1-D and 2-D axis marginals (sums of the 3-D marginal), in
float64 and centred on the mean, so no (J, V, 3) coordinate tensor is ever built.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from harvest_tasks.ps.boxes import Window

PAIRS = ((0, 1), (0, 2), (1, 2))


def _as_vector(value: float | Sequence[float] | torch.Tensor, name: str) -> torch.Tensor:
    vector = torch.as_tensor(value, dtype=torch.float64).flatten().cpu()
    if vector.numel() == 1:
        vector = vector.expand(3)
    if vector.numel() != 3 or not bool(torch.isfinite(vector).all()):
        raise ValueError(f"{name} must be a finite scalar or 3-vector, got {value!r}")
    return vector


def index_moments(weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean (J, 3) and covariance (J, 3, 3), float64 on CPU, in voxel index units relative to
    weights[:, 0, 0, 0], of (J, A, B, C) non-negative weights (normalised here).

    Raises ValueError naming the joint if its total weight is not positive.
    """
    weights = weights.to(torch.float64)
    totals = weights.sum(dim=(1, 2, 3))
    bad = torch.nonzero(~(totals > 0)).flatten()
    if bad.numel():
        raise ValueError(f"marginal of joint {int(bad[0])} has no positive mass")
    weights = weights / totals.view(-1, 1, 1, 1)
    pair_marginals = {(0, 1): weights.sum(dim=3), (0, 2): weights.sum(dim=2), (1, 2): weights.sum(dim=1)}
    axis_marginals = (
        pair_marginals[(0, 1)].sum(dim=2),
        pair_marginals[(0, 1)].sum(dim=1),
        pair_marginals[(0, 2)].sum(dim=1),
    )  # each (J, n_axis)
    means, centred = [], []
    for axis_marginal in axis_marginals:
        coordinate = torch.arange(axis_marginal.shape[1], dtype=torch.float64, device=weights.device)
        mean = (axis_marginal * coordinate).sum(dim=1)
        means.append(mean)
        centred.append(coordinate[None, :] - mean[:, None])
    covariance = weights.new_zeros((weights.shape[0], 3, 3))
    for axis in range(3):
        covariance[:, axis, axis] = (axis_marginals[axis] * centred[axis] ** 2).sum(dim=1)
    for a, b in PAIRS:
        value = torch.einsum("jab,ja,jb->j", pair_marginals[(a, b)], centred[a], centred[b])
        covariance[:, a, b] = value
        covariance[:, b, a] = value
    return torch.stack(means, dim=1).cpu(), covariance.cpu()


def _to_world(
    index_mean: torch.Tensor,
    index_covariance: torch.Tensor,
    origin: float | Sequence[float] | torch.Tensor,
    voxel_size: float | Sequence[float] | torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    origin, scale = _as_vector(origin, "origin"), _as_vector(voxel_size, "voxel_size")
    if not bool((scale > 0).all()):
        raise ValueError(f"voxel_size must be > 0, got {voxel_size!r}")
    return origin + index_mean * scale, index_covariance * scale[:, None] * scale[None, :]


def marginal_moments(
    marginals: torch.Tensor,
    origin: float | Sequence[float] | torch.Tensor = 0.0,
    voxel_size: float | Sequence[float] | torch.Tensor = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean (J, 3) and covariance (J, 3, 3) in world units of dense marginals (J, X, Y, Z).

    origin: world coordinate (3,) of voxel [0, 0, 0]'s centre; voxel_size: scalar or (3,) edge
    length. Marginals need not be normalised. Returns float64 CPU tensors.
    """
    return _to_world(*index_moments(marginals), origin, voxel_size)


def marginal_mean(
    marginals: torch.Tensor,
    origin: float | Sequence[float] | torch.Tensor = 0.0,
    voxel_size: float | Sequence[float] | torch.Tensor = 1.0,
) -> torch.Tensor:
    """Mean (J, 3) in world units of dense marginals (J, X, Y, Z); see marginal_moments."""
    return marginal_moments(marginals, origin, voxel_size)[0]


def marginal_covariance(
    marginals: torch.Tensor,
    origin: float | Sequence[float] | torch.Tensor = 0.0,
    voxel_size: float | Sequence[float] | torch.Tensor = 1.0,
) -> torch.Tensor:
    """Covariance (J, 3, 3) in world units of dense marginals (J, X, Y, Z); see marginal_moments."""
    return marginal_moments(marginals, origin, voxel_size)[1]


def window_moments(
    windows: Sequence[Window],
    origin: float | Sequence[float] | torch.Tensor = 0.0,
    voxel_size: float | Sequence[float] | torch.Tensor = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean (J, 3) and covariance (J, 3, 3) in world units of windowed marginals (one Window per
    joint, as returned by sparse.tree_marginal_windows). Same conventions as marginal_moments.

    The windows are zero-padded to one box at their own origins and measured in one call: zeros
    add nothing to the sums, and a call per joint cost a frame about 8 ms of small operations."""
    shape = [max(int(window.values.shape[axis]) for window in windows) for axis in range(3)]
    padded = torch.zeros((len(windows), *shape), dtype=torch.float64)
    for joint, window in enumerate(windows):
        a, b, c = window.values.shape
        padded[joint, :a, :b, :c] = window.values.detach().to(device="cpu", dtype=torch.float64)
    index_mean, index_covariance = index_moments(padded)
    window_origins = torch.tensor([tuple(window.origin) for window in windows], dtype=torch.float64).reshape(-1, 3)
    return _to_world(index_mean + window_origins, index_covariance, origin, voxel_size)

"""The one entry to exact PS marginals: dense sum-product (harvest_tasks.ps.sum_product) with FFT
or explicit shell messages, or its windowed fast path (harvest_tasks.ps.sparse)."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from harvest_tasks.ps.convolution import fft_shell_correlate
from harvest_tasks.ps.direct import direct_shell_correlate
from harvest_tasks.ps.inputs import normalise_unaries, validate_problem
from harvest_tasks.ps.sparse import tree_marginals_sparse
from harvest_tasks.ps.sum_product import MessageFunction, dense_belief_propagation

DENSE_MESSAGE_FUNCTIONS: dict[str, MessageFunction] = {
    "fft": fft_shell_correlate,
    "direct": direct_shell_correlate,
}


def tree_marginals(
    unaries: torch.Tensor,
    parents: Sequence[int],
    limb_lengths: Sequence[float] | torch.Tensor,
    eps: float = 1.0,
    method: str = "fft",
    **sparse_options: float,
) -> torch.Tensor:
    """Exact marginals of the 3D pictorial structures posterior on a tree.

    unaries: (J, X, Y, Z) non-negative, index order [x, y, z]; any positive scale per joint.
    parents: J ints, -1 for the root. limb_lengths: (J,) edge (parents[j], j) length in voxels
    (root entry ignored). eps: shell half-width in voxels.
    method: "fft" (dense FFT messages), "direct" (dense explicit shell sums, slow reference),
    "sparse" (windowed fast path, see harvest_tasks.ps.sparse; its options unary_threshold and
    message_tolerance are passed through).
    Returns marginals (J, X, Y, Z), same dtype/device as unaries, each summing to 1.
    """
    if method == "sparse":
        return tree_marginals_sparse(unaries, parents, limb_lengths, eps, **sparse_options)
    if method not in DENSE_MESSAGE_FUNCTIONS:
        raise ValueError(f"unknown method {method!r}: expected 'fft', 'direct' or 'sparse'")
    if sparse_options:
        raise TypeError(f"options {sorted(sparse_options)} only apply to method='sparse'")
    unaries, parents, limb_lengths, eps = validate_problem(unaries, parents, limb_lengths, eps)
    return dense_belief_propagation(
        normalise_unaries(unaries), parents, limb_lengths, eps, DENSE_MESSAGE_FUNCTIONS[method]
    )

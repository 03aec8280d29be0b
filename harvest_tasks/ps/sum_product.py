"""Exact sum-product (belief propagation) on the skeleton tree over a dense voxel grid
(docs/method.md, Sum-product on the tree).

Posterior p(S) ~ prod_j u_j(s_j) * prod_edges psi(s_parent, s_child), psi the shell indicator.
Upward pass: child c sends m_{c->p} = shell * (u_c * prod_{children k of c} m_{k->c}).
Downward pass: p sends m_{p->c} = shell * (u_p * m_{parent(p)->p} * prod_{k != c} m_{k->p}): it is
built from all of p's incoming messages except c's own. The published reference code sends p's
full marginal instead, which already contains m_{c->p}, so c's evidence is counted twice.
Marginal_j = u_j * prod of all messages into j, normalised to sum 1.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch

from harvest_tasks.ps.tree import children_lists, leaves_to_root_order, root_to_leaves_order

MessageFunction = Callable[[torch.Tensor, float, float], torch.Tensor]


class ZeroPosteriorError(ValueError):
    """Every configuration has zero posterior: the unaries cannot satisfy the limb lengths."""


def normalise_by_max(values: torch.Tensor, what: str) -> torch.Tensor:
    """Scale each (X, Y, Z) volume of (..., X, Y, Z) so its max is 1 (messages and beliefs only
    matter up to a constant)."""
    peak = values.amax(dim=(-3, -2, -1), keepdim=True)
    if not bool((peak > 0).all()):
        raise ZeroPosteriorError(
            f"{what} is identically zero: the unaries admit no pose with these limb lengths and eps"
        )
    return values / peak


def product(factors: Sequence[torch.Tensor], start: torch.Tensor) -> torch.Tensor:
    result = start
    for factor in factors:
        result = result * factor
    return result


def dense_belief_propagation(
    unaries: torch.Tensor,
    parents: Sequence[int],
    limb_lengths: Sequence[float],
    eps: float,
    message_function: MessageFunction,
) -> torch.Tensor:
    """Sum-product with whole-grid messages. Inputs already validated and max-normalised.

    unaries: (..., J, X, Y, Z): any leading (batch) dimensions, each its own problem with the same
    tree and limb lengths (frames of one person, solved together on a GPU). Returns marginals of
    the same shape, each (X, Y, Z) volume summing to 1. A zero posterior in any problem of the
    batch raises ZeroPosteriorError.
    """
    children = children_lists(parents)
    unary = [unaries.select(-4, joint) for joint in range(unaries.shape[-4])]
    upward: dict[int, torch.Tensor] = {}  # c -> m_{c -> parents[c]}
    for child in leaves_to_root_order(parents):
        if parents[child] == -1:
            continue
        belief = product([upward[k] for k in children[child]], unary[child])
        belief = normalise_by_max(belief, f"upward belief of joint {child}")
        upward[child] = normalise_by_max(
            message_function(belief, limb_lengths[child], eps), f"message from joint {child} to its parent"
        )
    downward: dict[int, torch.Tensor] = {}  # c -> m_{parents[c] -> c}
    for parent in root_to_leaves_order(parents):
        incoming_from_above = [downward[parent]] if parent in downward else []
        for child in children[parent]:
            others = [upward[k] for k in children[parent] if k != child]
            belief = product(incoming_from_above + others, unary[parent])
            belief = normalise_by_max(belief, f"belief of joint {parent} sent to joint {child}")
            downward[child] = normalise_by_max(
                message_function(belief, limb_lengths[child], eps), f"message from joint {parent} to joint {child}"
            )
    marginals = []
    for joint in range(len(parents)):
        incoming = [upward[k] for k in children[joint]] + ([downward[joint]] if joint in downward else [])
        marginal = product(incoming, unary[joint])
        total = marginal.sum(dim=(-3, -2, -1), keepdim=True)
        if not bool((total > 0).all()):
            raise ZeroPosteriorError(f"marginal of joint {joint} is identically zero")
        marginals.append(marginal / total)
    return torch.stack(marginals, dim=-4)

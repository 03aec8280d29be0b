"""Greedy selection of clusters of 2D people by support: the proposal supported by the most views
(then with the smallest error) becomes a cluster, with its own pair and the best supporter of
each other view (at most one 2D person per view); those 2D people leave every other proposal;
repeat while a proposal fits its own pair (`greedy_clusters`). A true person is supported by
every view that sees it, a chance match of two different people along an epipolar line by its
own two views only, so the true people are taken first. The bottom-up grouping selects each
joint type's 3D candidates the same way.
"""

from __future__ import annotations

import numpy as np


def _masked_pair_errors(pairs: np.ndarray, errors: np.ndarray) -> np.ndarray:
    """errors (P, C, K) with, in a proposal's own two views, every 2D person but its own set to inf."""
    masked = errors.copy()
    rows = np.arange(len(pairs))
    for view, person in ((pairs[:, 0], pairs[:, 1]), (pairs[:, 2], pairs[:, 3])):
        own = masked[rows, view, person].copy()
        masked[rows, view] = np.inf
        masked[rows, view, person] = own
    return masked


def greedy_clusters(pairs: np.ndarray, errors: np.ndarray, support_distance: float) -> list[dict[int, int]]:
    """Clusters of 2D people, at most one per view, taken greedily by support.

    pairs (P, 4) from `pair_proposals`, errors (P, C, K) from `fit_errors` -> members per cluster,
    {view: person}, in the order they were taken.
    """
    if not len(pairs):
        return []
    masked = _masked_pair_errors(pairs, errors)
    rows = np.arange(len(pairs))
    own_fit = np.maximum(masked[rows, pairs[:, 0], pairs[:, 1]], masked[rows, pairs[:, 2], pairs[:, 3]])
    alive = own_fit < support_distance
    used = np.zeros(errors.shape[1:], dtype=bool)  # (C, K)
    clusters = []
    while alive.any():
        available = np.where(used[None], np.inf, masked)
        best_person = available.argmin(-1)  # (P, C)
        best_error = available.min(-1)
        supported = best_error < support_distance
        count = supported.sum(-1)
        mean_error = np.where(supported, best_error, 0.0).sum(-1) / np.maximum(count, 1)
        # Lexicographic (views, -error): the error term stays below one view.
        rank = np.where(alive, count - 0.5 * mean_error / support_distance, -np.inf)
        chosen = int(rank.argmax())
        members = {int(v): int(best_person[chosen, v]) for v in np.flatnonzero(supported[chosen])}
        clusters.append(members)
        for view, person in members.items():
            used[view, person] = True
        alive &= ~(used[pairs[:, 0], pairs[:, 1]] | used[pairs[:, 2], pairs[:, 3]])
    return clusters

"""Generic human limb lengths over a skeleton's tree: each limb's plausible range and, between any
two joints, the limbs and the longest plausible distance along the tree."""

from __future__ import annotations

import numpy as np

from storage_schemas.configs import BottomUpConfig
from storage_schemas.skeleton import Skeleton

SIDES = ("left_", "right_")


def limb_length_ranges(skeleton: Skeleton, config: BottomUpConfig) -> np.ndarray:
    """(J, 2) shortest and longest plausible length of the limb from each joint's parent, NaN at the root."""
    def kind(name: str) -> str:
        return next((name[len(side):] for side in SIDES if name.startswith(side)), name)

    ranges = np.full((skeleton.num_joints, 2), np.nan)
    for parent, child in skeleton.edges:
        a, b = kind(parent), kind(child)
        ranges[skeleton.index(child)] = config.limb_ranges.get(f"{a}-{b}", config.limb_ranges.get(
            f"{b}-{a}", config.default_limb_range))
    return ranges


def tree_distances(skeleton: Skeleton, ranges: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Between every two joints along the skeleton tree: hops (J, J) int, the number of limbs;
    shortest (J, J), a limb's shortest length (0 for joints further apart, who may be anywhere near
    each other); longest (J, J), the summed longest lengths of the limbs between. ranges from
    `limb_length_ranges`."""
    num_joints = skeleton.num_joints
    neighbours: dict[int, list[tuple[int, float]]] = {j: [] for j in range(num_joints)}
    for child, parent in enumerate(skeleton.parents):
        if parent >= 0:
            neighbours[parent].append((child, ranges[child, 1]))
            neighbours[child].append((parent, ranges[child, 1]))
    hops = np.zeros((num_joints, num_joints), dtype=np.int64)
    longest = np.zeros((num_joints, num_joints))
    for start in range(num_joints):
        frontier, seen = [start], {start}
        while frontier:
            node = frontier.pop()
            for other, length in neighbours[node]:
                if other not in seen:
                    seen.add(other)
                    hops[start, other] = hops[start, node] + 1
                    longest[start, other] = longest[start, node] + length
                    frontier.append(other)
    shortest = np.zeros((num_joints, num_joints))
    for child, parent in enumerate(skeleton.parents):
        if parent >= 0:
            shortest[parent, child] = shortest[child, parent] = ranges[child, 0]
    return hops, shortest, longest

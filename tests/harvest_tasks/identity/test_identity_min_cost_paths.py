"""The exact min-cost choice of disjoint paths, against exhaustive search on small graphs."""

import itertools

import numpy as np
import pytest

from harvest_tasks.identity.min_cost_paths import min_cost_paths, path_cost


def every_path(count: int, successors: dict[int, list[int]]) -> list[list[int]]:
    paths = []

    def extend(path):
        paths.append(path)
        for after in successors.get(path[-1], []):
            extend(path + [after])

    for start in range(count):
        extend([start])
    return paths


def brute_force(count, node_costs, births, exits, links, link_costs, capacity):
    """The least total over every set of at most `capacity` node-disjoint paths (the empty set: 0)."""
    successors: dict[int, list[int]] = {}
    for a, b in links:
        successors.setdefault(int(a), []).append(int(b))
    cost = {(int(a), int(b)): float(c) for (a, b), c in zip(links, link_costs)}
    paths = every_path(count, successors)
    best = 0.0

    def search(start, used, chosen, total):
        nonlocal best
        best = min(best, total)
        if len(chosen) == capacity:
            return
        for index in range(start, len(paths)):
            path = paths[index]
            if used.isdisjoint(path):
                search(index + 1, used | set(path), chosen + [path],
                       total + path_cost([path], node_costs, births, exits, cost))

    search(0, frozenset(), [], 0.0)
    return best


@pytest.mark.parametrize("seed", range(40))
def test_the_paths_are_the_least_total_of_every_choice(seed):
    rng = np.random.default_rng(seed)
    count = int(rng.integers(1, 7))
    pairs = [(a, b) for a, b in itertools.combinations(range(count), 2) if rng.random() < 0.6]
    links = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    link_costs = rng.uniform(-1.0, 3.0, len(links))
    node_costs = -rng.uniform(0.0, 4.0, count)
    births, exits = rng.uniform(0.5, 3.0, count), rng.uniform(0.0, 1.0, count)
    capacity = [None, 1, 2, 3][seed % 4]
    paths = min_cost_paths(node_costs, births, exits, links, link_costs, capacity)
    cost = {(int(a), int(b)): float(c) for (a, b), c in zip(links, link_costs)}
    found = path_cost(paths, node_costs, births, exits, cost)
    expected = brute_force(count, node_costs, births, exits, links, link_costs, capacity or count)
    assert found == pytest.approx(expected, abs=1e-9)
    assert capacity is None or len(paths) <= capacity
    flat = [node for path in paths for node in path]
    assert len(flat) == len(set(flat))  # disjoint
    assert all((a, b) in cost for path in paths for a, b in zip(path, path[1:]))  # along links only


def test_a_path_worth_nothing_is_not_taken_and_the_capacity_chooses():
    # Node 0 and 2 are worth a path each; linking them is cheaper than a second birth only when
    # the capacity forces it.
    node_costs = np.array([-5.0, -0.05, -5.0])  # node 1 is worth less than its link
    births, exits = np.full(3, 2.0), np.zeros(3)
    links, link_costs = np.array([[0, 2], [1, 2]]), np.array([2.5, 0.1])
    assert min_cost_paths(node_costs, births, exits, links, link_costs) == [[0], [2]]
    assert min_cost_paths(node_costs, births, exits, links, link_costs, capacity=1) == [[0, 2]]
    assert min_cost_paths(np.array([-1.0]), np.array([2.0]), np.zeros(1), np.zeros((0, 2)), np.zeros(0)) == []


def test_a_link_must_go_forward():
    with pytest.raises(ValueError, match="later"):
        min_cost_paths(np.zeros(2), np.ones(2), np.zeros(2), np.array([[1, 0]]), np.zeros(1))

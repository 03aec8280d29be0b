"""The exact choice of disjoint paths through a directed acyclic graph: min-cost flow.

Nodes 0..T-1 (the tracklets, in an order every link goes forward in) each have a cost (negative
where covering it is worth something); a path starts at any node (paying its birth cost), follows
links (paying theirs) and stops at any node (paying its exit cost). Of all sets of at most
`capacity` paths that share no node, the one of least total cost is found, exactly: a unit flow
from a source to a sink through the nodes split in two (in -> out, capacity 1), grown one
shortest augmenting path at a time (successive shortest paths, Dijkstra on costs reduced by
potentials), stopping where the next path would no longer lower the total. The total over k paths
is convex in k, so that stop is the optimum over every number of paths up to the capacity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra


@dataclass(frozen=True)
class FlowGraph:
    """The split graph: node i's in is 2i, its out 2i+1, the source 2T, the sink 2T+1; an edge
    from tails[e] to heads[e] of cost costs[e], capacity 1."""

    num_nodes: int  # T
    tails: np.ndarray
    heads: np.ndarray
    costs: np.ndarray


def flow_graph(node_costs: np.ndarray, birth_costs: np.ndarray, exit_costs: np.ndarray,
               links: np.ndarray, link_costs: np.ndarray) -> FlowGraph:
    """The graph of T nodes: node_costs, birth_costs, exit_costs (T,); links (L, 2) int (before,
    after) with before < after, link_costs (L,)."""
    count = len(node_costs)
    links = np.asarray(links, dtype=np.int64).reshape(-1, 2)
    if len(links) and not (links[:, 0] < links[:, 1]).all():
        raise ValueError("every link must go from a node to a later one")
    nodes = np.arange(count)
    source, sink = 2 * count, 2 * count + 1
    tails = np.concatenate([np.full(count, source), 2 * nodes, 2 * nodes + 1, 2 * links[:, 0] + 1])
    heads = np.concatenate([2 * nodes, 2 * nodes + 1, np.full(count, sink), 2 * links[:, 1]])
    costs = np.concatenate([birth_costs, node_costs, exit_costs, link_costs]).astype(np.float64)
    return FlowGraph(count, tails, heads, costs)


def _initial_potentials(graph: FlowGraph) -> np.ndarray:
    """Shortest distances from the source over the acyclic graph (its nodes in order), where
    negative costs keep Dijkstra from the first search."""
    count = graph.num_nodes
    distance = np.full(2 * count + 2, np.inf)
    distance[2 * count] = 0.0
    order = np.concatenate([[2 * count], np.arange(2 * count), [2 * count + 1]])
    incoming = np.argsort(graph.heads, kind="stable")
    bounds = np.searchsorted(graph.heads[incoming], np.arange(2 * count + 3))
    for node in order[1:]:
        edges = incoming[bounds[node]:bounds[node + 1]]
        if len(edges):
            distance[node] = np.min(distance[graph.tails[edges]] + graph.costs[edges])
    return np.where(np.isfinite(distance), distance, 0.0)


def _shortest_path(graph: FlowGraph, used: np.ndarray, potentials: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """Distances (reduced) and predecessors from the source in the residual graph, and the edge of
    each residual arc (tail, head) -> (edge, forward)."""
    forward = ~used
    tails = np.where(forward, graph.tails, graph.heads)
    heads = np.where(forward, graph.heads, graph.tails)
    costs = np.where(forward, graph.costs, -graph.costs)
    # Reduced costs are >= 0 up to rounding, which Dijkstra must not see as negative.
    reduced = np.maximum(costs + potentials[tails] - potentials[heads], 0.0)
    size = 2 * graph.num_nodes + 2
    matrix = csr_matrix((reduced, (tails, heads)), shape=(size, size))
    distance, previous = dijkstra(matrix, indices=2 * graph.num_nodes, return_predecessors=True)
    arcs = {(int(t), int(h)): (e, bool(f)) for e, (t, h, f) in enumerate(zip(tails, heads, forward))}
    return distance, previous, arcs


def min_cost_paths(node_costs: np.ndarray, birth_costs: np.ndarray, exit_costs: np.ndarray,
                   links: np.ndarray, link_costs: np.ndarray, capacity: int | None = None) -> list[list[int]]:
    """The least-cost set of at most `capacity` (None: any number) node-disjoint paths (module
    doc) -> each path's nodes in order, paths ordered by their first node. Nodes on no path are
    left out (their cost is not paid)."""
    graph = flow_graph(node_costs, birth_costs, exit_costs, links, link_costs)
    count = graph.num_nodes
    source, sink = 2 * count, 2 * count + 1
    used = np.zeros(len(graph.costs), dtype=bool)
    potentials = _initial_potentials(graph)
    limit = count if capacity is None else min(capacity, count)
    for _ in range(limit):
        distance, previous, arcs = _shortest_path(graph, used, potentials)
        if not np.isfinite(distance[sink]) or distance[sink] + potentials[sink] - potentials[source] >= 0:
            break
        node = sink
        while node != source:
            edge, _ = arcs[(int(previous[node]), node)]
            used[edge] = ~used[edge]
            node = int(previous[node])
        potentials = np.where(np.isfinite(distance), potentials + distance, potentials)
    return _paths(graph, used)


def _paths(graph: FlowGraph, used: np.ndarray) -> list[list[int]]:
    count = graph.num_nodes
    following = {int(t): int(h) for t, h in zip(graph.tails[used], graph.heads[used]) if t != 2 * count}
    starts = sorted(int(h) // 2 for t, h in zip(graph.tails[used], graph.heads[used]) if t == 2 * count)
    paths = []
    for start in starts:
        path, node = [start], 2 * start + 1
        while following[node] != 2 * count + 1:
            node = following[node]
            path.append(node // 2)
            node += 1
        paths.append(path)
    return paths


def path_cost(paths: list[list[int]], node_costs: np.ndarray, birth_costs: np.ndarray, exit_costs: np.ndarray,
              link_cost: dict[tuple[int, int], float]) -> float:
    """The total cost of `paths` (what `min_cost_paths` minimises); link_cost (before, after) -> cost."""
    total = 0.0
    for path in paths:
        total += birth_costs[path[0]] + exit_costs[path[-1]] + sum(node_costs[n] for n in path)
        total += sum(link_cost[(a, b)] for a, b in zip(path, path[1:]))
    return float(total)

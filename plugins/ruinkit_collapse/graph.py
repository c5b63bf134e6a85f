"""The support graph: which fragments still stand, and what they hang from.

Nodes are fragments, edges the fracture adjacency (weighted by contact area). Plain
reachability from the anchors keeps absurd cantilevers up (a wall hanging from one corner
fragment), so :func:`settle` adds a load-path stress estimate in the spirit of NVIDIA Blast:
every standing fragment's weight flows towards the anchors along the graph (each node hands
its load to the neighbours one hop closer to an anchor, in proportion to contact area, more
to those below it); a bond breaks when the load it carries exceeds its capacity, contact area
times a strength that is high in compression (load carried downwards) and low in tension and
shear (load carried sideways or upwards). Breaking bonds can cut islands loose; they fall.
Pure numpy/scipy: no USD here.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components

G = 9.81


def adjacency(n: int, edges: np.ndarray, mask: np.ndarray | None = None):
    """Symmetric CSR adjacency of ``n`` nodes from ``edges`` (e, 2) int, keeping ``mask`` (e,)."""
    e = edges if mask is None else edges[mask]
    data = np.ones(2 * len(e), np.int8)
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    return coo_matrix((data, (rows, cols)), shape=(n, n)).tocsr()


def supported(alive: np.ndarray, anchored: np.ndarray, edges: np.ndarray, edge_alive: np.ndarray) -> np.ndarray:
    """(n,) bool: alive fragments connected to an alive anchored fragment through alive edges."""
    n = len(alive)
    ok = edge_alive & alive[edges[:, 0]] & alive[edges[:, 1]] if len(edges) else np.zeros(0, bool)
    _, labels = connected_components(adjacency(n, edges, ok) if len(edges) else coo_matrix((n, n)).tocsr(),
                                     directed=False)
    roots = np.unique(labels[alive & anchored])
    return alive & np.isin(labels, roots)


def hops(alive: np.ndarray, anchored: np.ndarray, edges: np.ndarray, edge_alive: np.ndarray) -> np.ndarray:
    """(n,) int: graph distance from the nearest alive anchor (-1 where unreachable)."""
    n = len(alive)
    ok = edge_alive & alive[edges[:, 0]] & alive[edges[:, 1]]
    # a virtual source node n joined to every anchor gives a multi-source BFS in one call
    src = np.nonzero(alive & anchored)[0]
    e = np.concatenate([edges[ok], np.stack([np.full(len(src), n), src], 1)]).astype(np.int64)
    graph = adjacency(n + 1, e)
    order, pred = breadth_first_order(graph, n, directed=False, return_predecessors=True)
    depth = np.full(n + 1, -1, np.int64)
    depth[n] = 0
    for v in order[1:]:  # BFS order: a predecessor's depth is always known first
        depth[v] = depth[pred[v]] + 1
    d = depth[:n] - 1
    d[~alive] = -1
    return d


def bond_loads(alive, anchored, edges, edge_alive, centres, mass, up, areas, tensile, compressive):
    """Load carried by every bond and its capacity, both in newtons.

    centres : (n, 3) float, world; mass : (n,) float, kg; up : (3,) unit vector
    areas : (e,) float, m^2; tensile, compressive : (e,) float, Pa
    Returns (load (e,), capacity (e,)); bonds that carry nothing have load 0.
    """
    n = len(alive)
    d = hops(alive, anchored, edges, edge_alive)
    ok = edge_alive & alive[edges[:, 0]] & alive[edges[:, 1]] & (d[edges[:, 0]] >= 0) & (d[edges[:, 1]] >= 0)
    ok &= d[edges[:, 0]] != d[edges[:, 1]]
    a, b = edges[:, 0], edges[:, 1]
    upper = np.where(d[a] > d[b], a, b)  # the node farther from the anchors hands load down the path
    lower = np.where(d[a] > d[b], b, a)
    delta = centres[upper] - centres[lower]
    dist = np.linalg.norm(delta, axis=1)
    cos_down = np.clip((delta @ up) / np.maximum(dist, 1e-12), 0.0, 1.0)  # 1: the lower node is right below
    weight = areas * (1.0 + 4.0 * cos_down) * ok
    load = np.where(alive & (d >= 0) & ~anchored, mass * G, 0.0).astype(float)
    flow = np.zeros(len(edges))
    if ok.any():
        for level in range(int(d.max()), 0, -1):
            sel = ok & (d[upper] == level)
            if not sel.any():
                continue
            idx = np.nonzero(sel)[0]
            total = np.bincount(upper[idx], weights=weight[idx], minlength=n)
            share = weight[idx] / np.maximum(total[upper[idx]], 1e-30)
            flow[idx] = load[upper[idx]] * share
            np.add.at(load, lower[idx], flow[idx])
    capacity = areas * (tensile + (compressive - tensile) * cos_down)
    return flow, capacity


def settle(alive, anchored, edges, edge_alive, centres, mass, up, areas, tensile, compressive, max_rounds=64):
    """Break overloaded bonds until what stands can carry itself.

    Returns (edge_alive (e,) bool, standing (n,) bool): the surviving bonds and the fragments
    still connected to an anchor. Each round breaks the bonds whose load exceeds capacity
    (the worst first when several share a node, so one crack does not cascade spuriously);
    fragments cut off from every anchor are no longer standing.
    """
    edge_alive = edge_alive.copy()
    standing = supported(alive, anchored, edges, edge_alive)
    for _ in range(max_rounds):
        if not len(edges):
            break
        load, cap = bond_loads(standing, anchored, edges, edge_alive, centres, mass, up, areas, tensile, compressive)
        ratio = load / np.maximum(cap, 1e-30)
        over = edge_alive & (ratio > 1.0)
        if not over.any():
            break
        # break only bonds near the worst ratio in this round: the load redistributes after
        limit = max(1.0, 0.8 * float(ratio[over].max()))
        edge_alive &= ~(over & (ratio >= limit))
        standing = supported(standing, anchored, edges, edge_alive)
    return edge_alive, standing

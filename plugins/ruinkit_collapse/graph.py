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


def intact_capacity(anchored, edges, centres, mass, up, areas, tensile, compressive, margin=1.5):
    """Bond capacities (e,) in newtons, raised to ``margin`` x the load each bond carries in
    the intact building: the building stood for years, so what it carries whole it can carry;
    damage that reroutes load onto a bond is what breaks it. Pass the result to :func:`settle`
    as ``capacity``."""
    alive = np.ones(len(anchored), bool)
    load, cap = bond_loads(alive, anchored, edges, np.ones(len(edges), bool), centres, mass, up, areas,
                           tensile, compressive)
    return np.maximum(cap, margin * load)


def settle(alive, anchored, edges, edge_alive, centres, mass, up, areas, tensile, compressive, max_rounds=64,
           capacity=None, foot=None, rule="both"):
    """Break overloaded bonds until what stands can carry itself.

    ``rule``: "hanging" (:func:`hanging_bonds` only), "stress" (load path only), "both", or
    "reach" (plain reachability). ``foot`` (n,): horizontal radius of each fragment.
    ``capacity`` (e,) newtons replaces the capacity computed from the strengths (see
    :func:`intact_capacity`).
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
        if rule in ("hanging", "both"):
            cut = hanging_bonds(standing, anchored, edges, edge_alive, centres, mass, up, foot)
            if cut.any():
                edge_alive &= ~cut
                standing = supported(standing, anchored, edges, edge_alive)
                continue
        if rule not in ("stress", "both"):
            break
        load, cap = bond_loads(standing, anchored, edges, edge_alive, centres, mass, up, areas, tensile, compressive)
        if capacity is not None:
            cap = capacity
        ratio = load / np.maximum(cap, 1e-30)
        over = edge_alive & (ratio > 1.0)
        if not over.any():
            break
        # break only bonds near the worst ratio in this round: the load redistributes after
        limit = max(1.0, 0.8 * float(ratio[over].max()))
        edge_alive &= ~(over & (ratio >= limit))
        standing = supported(standing, anchored, edges, edge_alive)
    return edge_alive, standing


def hanging_bonds(alive, anchored, edges, edge_alive, centres, mass, up, foot, min_fragments=2):
    """(e,) bool: bonds to cut because what they hold hangs from a single fragment.

    With a virtual ground node joined to every anchor, a depth-first search finds each
    fragment ``a`` whose removal cuts a piece off from the ground (an articulation point):
    the piece then hangs from ``a`` alone. A piece of ``min_fragments`` or more whose centre
    of mass does not rest on top of ``a`` (above it and within ``foot[a]``, its horizontal
    radius) is a cantilever or a pendant: its bonds to ``a`` are cut. A column of fragments
    each standing on the next is fine; a wall hanging from one corner fragment is not.

    foot : (n,) float horizontal radius of each fragment (scene units).
    """
    n = len(alive)
    ok = edge_alive & alive[edges[:, 0]] & alive[edges[:, 1]]
    src = np.nonzero(alive & anchored)[0]
    e = np.concatenate([edges[ok], np.stack([np.full(len(src), n), src], 1)]).astype(np.int64)
    g = adjacency(n + 1, e)
    indptr, indices = g.indptr, g.indices
    tin = np.full(n + 1, -1, np.int64)
    low = np.zeros(n + 1, np.int64)
    tout = np.zeros(n + 1, np.int64)
    parent = np.full(n + 1, -1, np.int64)
    msum = np.where(alive, mass, 0.0).astype(float)
    msum = np.append(msum, 0.0)
    mpos = np.vstack([centres * msum[:n, None], np.zeros((1, 3))])
    count = np.append(alive.astype(np.int64), 0)
    cut_pairs = []  # (articulation node, child) pairs
    timer = 0
    tin[n] = low[n] = timer
    stack = [(n, indptr[n])]
    while stack:
        v, k = stack[-1]
        if k < indptr[v + 1]:
            stack[-1] = (v, k + 1)
            w = indices[k]
            if tin[w] < 0:
                timer += 1
                tin[w] = low[w] = timer
                parent[w] = v
                stack.append((w, indptr[w]))
            elif w != parent[v]:
                low[v] = min(low[v], tin[w])
            continue
        stack.pop()
        tout[v] = timer
        pv = parent[v]
        if pv >= 0:
            low[pv] = min(low[pv], low[v])
            msum[pv] += msum[v]
            mpos[pv] += mpos[v]
            count[pv] += count[v]
            if pv != n and low[v] >= tin[pv]:
                cut_pairs.append((pv, v))
    cut = np.zeros(len(edges), bool)
    for a, c in cut_pairs:
        if count[c] < min_fragments or msum[c] <= 0:
            continue
        com = mpos[c] / msum[c]
        rel = com - centres[a]
        above = rel @ up
        lateral = np.linalg.norm(rel - above * up)
        if above > 0 and lateral <= foot[a]:
            continue  # the piece stands on a: compression, fine
        inside = (tin[edges[:, 0]] >= tin[c]) & (tin[edges[:, 0]] <= tout[c])
        inside_b = (tin[edges[:, 1]] >= tin[c]) & (tin[edges[:, 1]] <= tout[c])
        cut |= ok & (((edges[:, 0] == a) & inside_b) | ((edges[:, 1] == a) & inside))
    return cut

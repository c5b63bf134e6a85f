"""Automatic ivy roots: at the foot of a building's outer walls, spread along its facades.

Candidates lie on the building's vertical faces where they cross the height ``base +
height`` (``base``: the lowest point of the building); a candidate is kept on the side of
its face from which a horizontal ray escapes farthest (an outer facade looks out into the
open; an inner face looks at the opposite wall). The ``count`` roots are picked by
farthest-point sampling among the best candidates, so they spread along the facades.
"""

from __future__ import annotations

import numpy as np



def wall_foot_candidates(triangles: np.ndarray, up: np.ndarray, height: float, spacing: float):
    """Points where vertical faces cross ``base + height``.

    triangles : (t, 3, 3). Returns (points (c, 3), normals (c, 3) unit, either side).
    """
    if not len(triangles):
        return np.zeros((0, 3)), np.zeros((0, 3))
    n = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
    area2 = np.linalg.norm(n, axis=1)
    ok = area2 > 1e-12
    n = n[ok] / area2[ok, None]
    tri = triangles[ok]
    vertical = np.abs(n @ up) < 0.2
    tri, n = tri[vertical], n[vertical]
    h = tri @ up
    base = float((triangles @ up).min())
    level = base + height
    d = h - level
    spans = (d.min(axis=1) < 0) & (d.max(axis=1) > 0)
    tri, n, d = tri[spans], n[spans], d[spans]
    if not len(tri):
        return np.zeros((0, 3)), np.zeros((0, 3))
    ends = []
    for a, b in ((0, 1), (1, 2), (2, 0)):
        cross = d[:, a] * d[:, b] < 0
        t = np.where(cross, d[:, a] / np.where(cross, d[:, a] - d[:, b], 1.0), 0.0)
        p = tri[:, a] + (tri[:, b] - tri[:, a]) * t[:, None]
        ends.append((cross, p))
    # each spanning triangle has exactly two crossing edges
    mask = np.stack([c for c, _ in ends], axis=1)
    pts = np.stack([p for _, p in ends], axis=1)
    order = np.argsort(~mask, axis=1, kind="stable")[:, :2]
    rows = np.arange(len(tri))[:, None]
    seg = pts[rows, order]  # (s, 2, 3)
    length = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
    count = np.maximum(1, np.ceil(length / spacing)).astype(np.int64)
    owner = np.repeat(np.arange(len(seg)), count)
    first = np.concatenate([[0], np.cumsum(count)[:-1]])
    frac = (np.arange(len(owner)) - first[owner] + 0.5) / count[owner]
    points = seg[owner, 0] + (seg[owner, 1] - seg[owner, 0]) * frac[:, None]
    return points, n[owner]


def footprint_perimeter(triangles: np.ndarray, up: np.ndarray) -> float:
    """Perimeter of the convex outline of the triangles seen from above (stage units): about
    the length of a building's outer wall foot, whatever its inner walls and fragments."""
    from scipy.spatial import ConvexHull, QhullError

    pts = triangles.reshape(-1, 3)
    helper = np.array([1.0, 0, 0]) if abs(up[0]) < 0.9 else np.array([0, 1.0, 0])
    a = np.cross(up, helper)
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    flat = np.stack([pts @ a, pts @ b], axis=1)
    if len(flat) < 3:
        return 0.0
    try:
        hull = ConvexHull(flat)
    except QhullError:  # all in a line: twice its length
        span = flat.max(axis=0) - flat.min(axis=0)
        return 2.0 * float(np.linalg.norm(span))
    ring = flat[hull.vertices]
    return float(np.linalg.norm(ring - np.roll(ring, -1, axis=0), axis=1).sum())


def place_roots(triangles: np.ndarray, index, up: np.ndarray, count: int, *,
                height: float, offset: float, spacing: float, reach: float, rng,
                per_length: float = 0.0) -> np.ndarray:
    """Up to ``count`` root positions at the foot of the outer walls of one building; with
    ``count`` = 0, ``per_length`` roots per unit length of the footprint's outline (at least one).

    triangles : (t, 3, 3) the building's triangles; index: every standing triangle of the
    scene. Returns (r, 3).
    """
    points, normals = wall_foot_candidates(triangles, up, height, spacing)
    if not len(points) or (count <= 0 and per_length <= 0):
        return np.zeros((0, 3))
    # horizontal outward direction on each side of the face
    horiz = normals - (normals @ up)[:, None] * up
    horiz /= np.maximum(np.linalg.norm(horiz, axis=1), 1e-12)[:, None]
    sides = np.concatenate([horiz, -horiz])
    starts = np.concatenate([points, points]) + sides * offset
    t, _, _ = index.cast(starts, sides, np.full(len(starts), reach))
    free = np.minimum(t, reach)
    # the start itself must not sit inside another solid: nothing within 2 offsets behind it
    back, _, _ = index.cast(starts, -sides, np.full(len(starts), offset * 0.9))
    free = np.where(np.isfinite(back), 0.0, free)
    half = len(points)
    side_free = np.stack([free[:half], free[half:]], axis=1)
    pick = np.argmax(side_free, axis=1)
    score = side_free[np.arange(half), pick]
    pos = np.where((pick == 0)[:, None], starts[:half], starts[half:])
    good = score >= 0.999 * reach
    if count <= 0:  # by density: along the outline of the building's footprint
        count = max(1, int(round(per_length * footprint_perimeter(triangles, up))))
    if good.sum() < count:  # crowded scene: take the most open candidates
        good = score >= np.sort(score)[::-1][min(count, half) - 1]
        good &= score > 4 * offset
    cand = pos[good]
    if not len(cand):
        return np.zeros((0, 3))
    chosen = [int(rng.integers(len(cand)))]
    dist = np.linalg.norm(cand - cand[chosen[0]], axis=1)
    while len(chosen) < min(count, len(cand)):
        nxt = int(np.argmax(dist))
        if dist[nxt] <= 0:
            break
        chosen.append(nxt)
        dist = np.minimum(dist, np.linalg.norm(cand - cand[nxt], axis=1))
    return _on_what_is_below(cand[chosen], index, up, height, reach)


def _on_what_is_below(points: np.ndarray, index, up: np.ndarray, height: float, reach: float) -> np.ndarray:
    """Each root lifted onto the surface just below it (ground, plinth, step), ``height``
    above it: a building's lowest point can lie a little under the ground it stands on, and
    a root there would grow beneath the ground."""
    if not len(points):
        return points
    lift = min(0.5 * reach, 50.0 * height)
    start = points + up * lift
    t, _, _ = index.cast(start, np.repeat(-up[None], len(points), axis=0), np.full(len(points), 2.0 * lift))
    ok = np.isfinite(t)
    out = points.copy()
    out[ok] = start[ok] - up[None, :] * (t[ok] - height)[:, None]
    return out

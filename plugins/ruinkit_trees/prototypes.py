"""The small meshes new vegetation is instanced from: meadow patches, shrubs and trees.

Each is built Z up with its base at the origin, **one unit tall and one unit across** (its
footprint fits the unit disc's diameter), so that an instance's scales are its width and
height in scene units. Every mesh carries per-vertex colours and flat face-varying normals
(outward for the closed parts). The processor turns them to the stage's up axis.
"""

from __future__ import annotations

import numpy as np


def _merge(parts):
    """One mesh from parts ``(points, counts, indices, colour[, fixed])``: (points, counts,
    indices, vertex colours, per-face ``fixed`` flags). Fixed parts (bark, flowers) keep their
    colour on every instance; the others are foliage, which each instance colours its own way."""
    pts, counts, idx, cols, fixed = [], [], [], [], []
    base = 0
    for part in parts:
        p, c, i, col = part[:4]
        p = np.asarray(p, dtype=float)
        pts.append(p)
        counts.append(np.asarray(c))
        idx.append(np.asarray(i) + base)
        col = np.asarray(col, dtype=float)
        cols.append(np.repeat(col[None, :], len(p), axis=0) if col.ndim == 1 else col)
        fixed.append(np.full(len(c), bool(part[4]) if len(part) > 4 else False))
        base += len(p)
    return (np.concatenate(pts), np.concatenate(counts), np.concatenate(idx), np.concatenate(cols),
            np.concatenate(fixed))


def face_normals(pts: np.ndarray, counts: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Flat normals, one per face corner (faceVarying), from each face's Newell normal
    (right-handed winding)."""
    out = np.zeros((len(idx), 3))
    start = 0
    for c in counts:
        ring = pts[idx[start:start + c]]
        nxt = np.roll(ring, -1, axis=0)
        n = np.array([np.sum((ring[:, 1] - nxt[:, 1]) * (ring[:, 2] + nxt[:, 2])),
                      np.sum((ring[:, 2] - nxt[:, 2]) * (ring[:, 0] + nxt[:, 0])),
                      np.sum((ring[:, 0] - nxt[:, 0]) * (ring[:, 1] + nxt[:, 1]))])
        length = np.linalg.norm(n)
        out[start:start + c] = n / length if length > 0 else (0.0, 0.0, 1.0)
        start += c
    return out


def _prism(radius: float, z0: float, z1: float, sides: int, color, centre=(0.0, 0.0), top_radius=None):
    """A closed tapered prism (a trunk)."""
    a = np.linspace(0, 2 * np.pi, sides, endpoint=False)
    r1 = radius if top_radius is None else top_radius
    cx, cy = centre
    lo = np.stack([cx + radius * np.cos(a), cy + radius * np.sin(a), np.full(sides, z0)], axis=1)
    hi = np.stack([cx + r1 * np.cos(a), cy + r1 * np.sin(a), np.full(sides, z1)], axis=1)
    pts = np.vstack([lo, hi])
    idx = np.concatenate([[k, (k + 1) % sides, sides + (k + 1) % sides, sides + k] for k in range(sides)]
                         + [list(range(sides, 2 * sides)), list(range(sides - 1, -1, -1))])
    counts = np.array([4] * sides + [sides, sides])
    return pts, counts, idx, color, True  # bark keeps its colour


def _blob(radius: float, height: float, z0: float, color, centre=(0.0, 0.0), rings: int = 5, sides: int = 8,
          wobble: float = 0.0, seed: int = 0):
    """A closed latitude-longitude ellipsoid, base at ``z0``; ``wobble`` roughens its rim."""
    rng = np.random.default_rng(seed)
    cx, cy = centre
    pts = [[cx, cy, z0]]
    for r in range(1, rings):
        phi = np.pi * r / rings
        a = np.linspace(0, 2 * np.pi, sides, endpoint=False) + (r % 2) * np.pi / sides
        z = z0 + height * (1 - np.cos(phi)) / 2
        rr = radius * np.sin(phi) * (1 + wobble * (rng.random(sides) - 0.5))
        pts += [[cx + q * np.cos(t), cy + q * np.sin(t), z] for q, t in zip(rr, a)]
    pts.append([cx, cy, z0 + height])
    pts = np.array(pts)
    top = len(pts) - 1
    idx, counts = [], []
    for k in range(sides):
        idx += [0, 1 + (k + 1) % sides, 1 + k]
        counts.append(3)
    for r in range(rings - 2):
        a0, a1 = 1 + r * sides, 1 + (r + 1) * sides
        for k in range(sides):
            idx += [a0 + k, a0 + (k + 1) % sides, a1 + (k + 1) % sides, a1 + k]
            counts.append(4)
    last = 1 + (rings - 2) * sides
    for k in range(sides):
        idx += [last + k, last + (k + 1) % sides, top]
        counts.append(3)
    return pts, np.array(counts), np.array(idx), color


def _blades(n: int, radius: float, seed: int, greens, flowers=None):
    """``n`` thin double-sided blades spread over a disc of ``radius``, leaning outwards,
    up to one unit tall; ``flowers`` (a colour) puts a small head on every fifth blade."""
    rng = np.random.default_rng(seed)
    parts = []
    for k in range(n):
        r = radius * np.sqrt(rng.random())
        a = 2 * np.pi * rng.random()
        base = np.array([r * np.cos(a), r * np.sin(a), 0.0])
        out = np.array([np.cos(a), np.sin(a), 0.0])
        side = np.array([-np.sin(a), np.cos(a), 0.0]) * 0.035
        h = 0.55 + 0.45 * rng.random()
        tip = base + out * (0.05 + 0.09 * rng.random()) + [0, 0, h]
        p = np.array([base - side, base + side, tip])
        col = np.array(greens[k % len(greens)]) * (0.9 + 0.2 * rng.random())
        parts.append((p, [3, 3], [0, 1, 2, 0, 2, 1], col))
        if flowers is not None and k % 5 == 0:
            c = tip + [0, 0, 0.02]
            d = 0.04
            head = np.array([c + [-d, 0, 0], c + [0, -d, 0], c + [d, 0, 0], c + [0, d, 0]])
            parts.append((head, [4, 4], [0, 1, 2, 3, 3, 2, 1, 0], flowers, True))
    return parts


# ----------------------------------------------------------------------------- the plants

def meadow(variant: int = 0):
    """A patch of meadow: grass blades (and, in variant 1, flowering herbs) over a unit disc."""
    greens = [(0.30, 0.48, 0.16), (0.38, 0.52, 0.18), (0.45, 0.50, 0.22)] if variant == 0 else \
        [(0.42, 0.46, 0.20), (0.50, 0.48, 0.24), (0.34, 0.44, 0.17)]
    flowers = None if variant == 0 else (0.92, 0.82, 0.30)
    return _merge(_blades(36, 0.36, 11 + variant, greens, flowers))


def shrub(variant: int = 0):
    """A shrub (bramble, buddleia, elder): a few overlapping rough domes."""
    col = [(0.20, 0.36, 0.13), (0.26, 0.34, 0.16)][variant % 2]
    dark = tuple(c * 0.8 for c in col)
    parts = [_blob(0.30, 0.95, 0.0, col, (0.02, 0.0), wobble=0.35, seed=3 + variant),
             _blob(0.22, 0.70, 0.0, dark, (-0.22, 0.12), wobble=0.35, seed=5 + variant),
             _blob(0.20, 0.60, 0.0, col, (0.18, -0.2), wobble=0.35, seed=7 + variant)]
    if variant == 1:  # buddleia: a few purple flower spikes
        parts += [_blob(0.04, 0.18, 0.82, (0.55, 0.35, 0.65), (x, y), rings=3, sides=5) + (True,)
                  for x, y in ((0.1, 0.1), (-0.15, 0.0), (0.05, -0.15))]
    return _merge(parts)


def birch(variant: int = 0):
    """A birch: a slender white trunk and a narrow, loose, oval crown (one unit tall; about
    a third of that across)."""
    bark = (0.86, 0.84, 0.80)
    leaf = [(0.38, 0.55, 0.20), (0.46, 0.58, 0.24)][variant % 2]
    deep = tuple(c * 0.82 for c in leaf)
    return _merge([_prism(0.013, 0.0, 0.85, 6, bark, top_radius=0.005),
                   _blob(0.15, 0.55, 0.40, leaf, (0.0, 0.0), wobble=0.4, seed=21 + variant),
                   _blob(0.11, 0.35, 0.62, deep, (0.05, 0.03), wobble=0.4, seed=23 + variant),
                   _blob(0.10, 0.30, 0.30, deep, (-0.05, -0.03), wobble=0.4, seed=25 + variant)])


def willow(variant: int = 0):
    """A goat willow: several short stems and a broad, rounded, grey-green crown."""
    bark = (0.36, 0.31, 0.25)
    leaf = [(0.33, 0.45, 0.25), (0.40, 0.48, 0.30)][variant % 2]
    deep = tuple(c * 0.85 for c in leaf)
    return _merge([_prism(0.025, 0.0, 0.45, 6, bark, (0.04, 0.0), top_radius=0.015),
                   _prism(0.02, 0.0, 0.40, 6, bark, (-0.04, 0.03), top_radius=0.012),
                   _blob(0.42, 0.75, 0.25, leaf, wobble=0.3, seed=31 + variant),
                   _blob(0.28, 0.45, 0.22, deep, (0.18, 0.1), wobble=0.3, seed=33 + variant)])


def maple(variant: int = 0):
    """A sycamore or maple: a brown trunk and a dense round crown."""
    bark = (0.32, 0.26, 0.20)
    leaf = [(0.17, 0.34, 0.12), (0.22, 0.38, 0.13)][variant % 2]
    deep = tuple(c * 0.8 for c in leaf)
    return _merge([_prism(0.03, 0.0, 0.5, 7, bark, top_radius=0.018),
                   _blob(0.40, 0.70, 0.30, leaf, wobble=0.25, seed=41 + variant),
                   _blob(0.25, 0.40, 0.55, deep, (-0.12, 0.1), wobble=0.25, seed=43 + variant)])


#: prototype name -> builder (variant bound); the order is the protoIndices order
BUILDERS = {
    "Meadow_0": lambda: meadow(0), "Meadow_1": lambda: meadow(1),
    "Shrub_0": lambda: shrub(0), "Shrub_1": lambda: shrub(1),
    "Birch_0": lambda: birch(0), "Birch_1": lambda: birch(1),
    "Willow_0": lambda: willow(0), "Willow_1": lambda: willow(1),
    "Maple_0": lambda: maple(0), "Maple_1": lambda: maple(1),
}

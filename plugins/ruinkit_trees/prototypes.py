"""The small meshes new vegetation is instanced from: meadow patches, shrubs and trees.

Each is built Z up with its base at the origin, **one unit tall and one unit across** (its
footprint fits the unit disc's diameter), so that an instance's scales are its width and
height in scene units. Every mesh carries per-vertex colours and flat face-varying normals
(outward for the closed parts). The processor turns them to the stage's up axis.
"""

from __future__ import annotations

import numpy as np


def _merge(parts):
    """One mesh from parts ``(points, counts, indices, colour[, fixed[, smooth]])``: (points,
    counts, indices, vertex colours, per-face ``fixed`` flags, per-face ``smooth`` flags). Fixed
    parts (bark, flowers) keep their colour on every instance; the others are foliage, which
    each instance colours its own way. Smooth parts (crowns, domes) are shaded round
    (:func:`corner_normals`)."""
    pts, counts, idx, cols, fixed, smooth = [], [], [], [], [], []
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
        smooth.append(np.full(len(c), bool(part[5]) if len(part) > 5 else False))
        base += len(p)
    return (np.concatenate(pts), np.concatenate(counts), np.concatenate(idx), np.concatenate(cols),
            np.concatenate(fixed), np.concatenate(smooth))


def _rings(counts: np.ndarray):
    """(face of each corner, first corner of each face, the next corner round each corner's face)."""
    counts = np.asarray(counts, dtype=np.int64)
    face = np.repeat(np.arange(len(counts)), counts)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    k = np.arange(len(face)) - start[face]
    return face, start, start[face] + (k + 1) % counts[face]


def _face_sums(terms: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Per face, the sum of its corners' rows of ``terms``."""
    return np.add.reduceat(terms, start, axis=0) if len(start) else np.zeros((0, terms.shape[1]))


def face_normals(pts: np.ndarray, counts: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Flat normals, one per face corner (faceVarying), from each face's Newell normal
    (right-handed winding)."""
    face, start, nxt_corner = _rings(counts)
    ring, nxt = pts[idx], pts[idx[nxt_corner]]
    terms = np.stack([(ring[:, 1] - nxt[:, 1]) * (ring[:, 2] + nxt[:, 2]),
                      (ring[:, 2] - nxt[:, 2]) * (ring[:, 0] + nxt[:, 0]),
                      (ring[:, 0] - nxt[:, 0]) * (ring[:, 1] + nxt[:, 1])], axis=1)
    n = _face_sums(terms, start)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    unit = np.where(length > 0, n / np.where(length > 0, length, 1.0), np.array([0.0, 0.0, 1.0]))
    return unit[face]


def corner_normals(pts: np.ndarray, counts: np.ndarray, idx: np.ndarray, smooth: np.ndarray) -> np.ndarray:
    """Normals per face corner (faceVarying): flat (:func:`face_normals`) on faces not
    ``smooth``; on smooth ones the area-weighted mean of the normals of the smooth faces
    around the corner's vertex, so a crown reads round in a host that uses authored normals."""
    flat = face_normals(pts, counts, idx)
    if not smooth.any():
        return flat
    face, start, nxt_corner = _rings(counts)
    ring, nxt = pts[idx], pts[idx[nxt_corner]]
    area_n = 0.5 * _face_sums(np.cross(ring, nxt), start)
    area_n[~smooth] = 0.0
    on = smooth[face]
    acc = np.zeros((len(pts), 3))
    np.add.at(acc, idx[on], area_n[face[on]])
    length = np.linalg.norm(acc, axis=1, keepdims=True)
    vn = np.divide(acc, length, out=np.zeros_like(acc), where=length > 0)
    out = flat.copy()
    good = on & (np.linalg.norm(vn[idx], axis=1) > 0.5)
    out[good] = vn[idx[good]]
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


def _blob(radius: float, height: float, z0: float, color, centre=(0.0, 0.0), rings: int = 7, sides: int = 11,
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


def _crown(*args, **kw):
    """A foliage blob (:func:`_blob`), shaded smooth."""
    return _blob(*args, **kw) + (False, True)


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
        if flowers is not None and k % 4 == 0:
            # a flower head: a small five-petalled star tilted towards the sky, its colour one
            # of the meadow's (white campion, yellow buttercup, purple knapweed)
            c = tip + [0, 0, 0.01]
            spin = 2 * np.pi * rng.random()
            ang = spin + np.arange(10) * np.pi / 5
            rad = np.where(np.arange(10) % 2 == 0, 0.032, 0.012) * (0.8 + 0.4 * rng.random())
            ring = np.stack([c[0] + rad * np.cos(ang), c[1] + rad * np.sin(ang),
                             c[2] + 0.008 * np.cos(ang - spin)], axis=1)
            head = np.vstack([c[None, :] + [0, 0, 0.004], ring])
            tri = [[0, 1 + j, 1 + (j + 1) % 10] for j in range(10)]
            idx_f = [v for t in tri for v in t] + [v for t in tri for v in t[::-1]]
            parts.append((head, [3] * 20, idx_f, flowers[(k // 4) % len(flowers)], True))
    return parts


# ----------------------------------------------------------------------------- the plants

# Colours are linear (displayColor), like the scene's own looks: the sample town's leaves
# texture averages sRGB (0.22, 0.41, 0.14), linear about (0.04, 0.14, 0.02). Foliage much
# lighter than that reads as pale sage beside the scene's trees.

def meadow(variant: int = 0):
    """A patch of meadow: grass blades (and, in variant 1, flowering herbs) over a unit disc."""
    greens = [(0.08, 0.20, 0.035), (0.11, 0.23, 0.045), (0.15, 0.22, 0.055)] if variant == 0 else \
        [(0.15, 0.19, 0.055), (0.18, 0.20, 0.065), (0.10, 0.17, 0.04)]
    flowers = None if variant == 0 else [(0.78, 0.78, 0.72), (0.80, 0.55, 0.04), (0.32, 0.10, 0.42)]
    return _merge(_blades(36, 0.36, 11 + variant, greens, flowers))


def shrub(variant: int = 0):
    """A shrub (bramble, buddleia, elder): a few overlapping rough domes."""
    col = [(0.040, 0.105, 0.025), (0.060, 0.115, 0.032)][variant % 2]
    dark = tuple(c * 0.75 for c in col)
    parts = [_crown(0.30, 0.95, 0.0, col, (0.02, 0.0), wobble=0.35, seed=3 + variant),
             _crown(0.22, 0.70, 0.0, dark, (-0.22, 0.12), wobble=0.35, seed=5 + variant),
             _crown(0.20, 0.60, 0.0, col, (0.18, -0.2), wobble=0.35, seed=7 + variant)]
    if variant == 1:  # buddleia: a few purple flower spikes
        parts += [_blob(0.04, 0.18, 0.82, (0.30, 0.12, 0.40), (x, y), rings=3, sides=5) + (True,)
                  for x, y in ((0.1, 0.1), (-0.15, 0.0), (0.05, -0.15))]
    return _merge(parts)


def _banded_trunk(radius: float, z0: float, z1: float, top_radius: float, white, dark, bands: int, seed: int):
    """A birch's trunk: white bark with short dark bands (lenticels and old branch scars)."""
    rng = np.random.default_rng(seed)
    cuts = np.sort(rng.uniform(z0 + 0.05 * (z1 - z0), z1, 2 * bands))
    zs = np.concatenate([[z0], cuts, [z1]])
    parts = []
    for k in range(len(zs) - 1):
        lo, hi = zs[k], zs[k + 1]
        if hi - lo < 1e-4:
            continue
        r0 = radius + (top_radius - radius) * (lo - z0) / (z1 - z0)
        r1 = radius + (top_radius - radius) * (hi - z0) / (z1 - z0)
        thin = k % 2 == 1 and hi - lo > 0.025  # every other segment a band, kept short
        if thin:
            mid = lo + 0.012 + 0.01 * rng.random()
            parts.append(_prism(r0, lo, mid, 7, dark, top_radius=r0 + (r1 - r0) * (mid - lo) / (hi - lo)))
            rm = r0 + (r1 - r0) * (mid - lo) / (hi - lo)
            parts.append(_prism(rm, mid, hi, 7, white, top_radius=r1))
        else:
            parts.append(_prism(r0, lo, hi, 7, dark if k % 2 == 1 else white, top_radius=r1))
    return parts


def birch(variant: int = 0):
    """A birch: a slender white trunk with dark bands, bare for its lower third, and a narrow,
    loose crown of small clumps, light yellow-green (one unit tall; about a third across)."""
    white, dark = (0.72, 0.70, 0.64), (0.04, 0.04, 0.035)
    leaf = [(0.085, 0.20, 0.035), (0.11, 0.22, 0.045)][variant % 2]
    deep = tuple(c * 0.72 for c in leaf)
    rng = np.random.default_rng(20 + variant)
    parts = _banded_trunk(0.018, 0.0, 0.9, 0.006, white, dark, 6, 27 + variant)
    for k in range(7):  # clumps up the upper two thirds, each a little off the stem
        z = 0.36 + 0.07 * k + 0.02 * rng.random()
        a = 2 * np.pi * rng.random()
        off = 0.05 + 0.05 * rng.random() * (1 - k / 8)
        size = 0.12 * (1 - 0.06 * k)
        parts.append(_crown(size, 0.20 + 0.03 * rng.random(), z, leaf if k % 2 else deep,
                            (off * np.cos(a), off * np.sin(a)), wobble=0.45, seed=21 + 7 * variant + k))
    return _merge(parts)


def willow(variant: int = 0):
    """A goat willow: several short stems and a broad, rounded, grey-green crown."""
    bark = (0.11, 0.085, 0.06)
    leaf = [(0.075, 0.13, 0.055), (0.095, 0.15, 0.07)][variant % 2]
    deep = tuple(c * 0.78 for c in leaf)
    return _merge([_prism(0.025, 0.0, 0.45, 6, bark, (0.04, 0.0), top_radius=0.015),
                   _prism(0.02, 0.0, 0.40, 6, bark, (-0.04, 0.03), top_radius=0.012),
                   _crown(0.42, 0.75, 0.25, leaf, wobble=0.3, seed=31 + variant),
                   _crown(0.28, 0.45, 0.22, deep, (0.18, 0.1), wobble=0.3, seed=33 + variant)])


def maple(variant: int = 0):
    """A sycamore or maple: a brown trunk and a dense round crown, dark green."""
    bark = (0.09, 0.065, 0.045)
    leaf = [(0.030, 0.095, 0.018), (0.045, 0.11, 0.022)][variant % 2]
    deep = tuple(c * 0.75 for c in leaf)
    return _merge([_prism(0.03, 0.0, 0.5, 7, bark, top_radius=0.018),
                   _crown(0.40, 0.70, 0.30, leaf, wobble=0.25, seed=41 + variant),
                   _crown(0.25, 0.40, 0.55, deep, (-0.12, 0.1), wobble=0.25, seed=43 + variant)])


#: prototype name -> builder (variant bound); the order is the protoIndices order
BUILDERS = {
    "Meadow_0": lambda: meadow(0), "Meadow_1": lambda: meadow(1),
    "Shrub_0": lambda: shrub(0), "Shrub_1": lambda: shrub(1),
    "Birch_0": lambda: birch(0), "Birch_1": lambda: birch(1),
    "Willow_0": lambda: willow(0), "Willow_1": lambda: willow(1),
    "Maple_0": lambda: maple(0), "Maple_1": lambda: maple(1),
}

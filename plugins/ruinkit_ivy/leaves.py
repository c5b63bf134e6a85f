"""Leaves on the grown nodes: where, how many, which way they face, when they open.

On average ``leafDensity`` leaves per clinging node and half as many per floating node
(the first node of each branch, shared with its parent, carries none). A leaf faces away
from its surface, turned towards the light by ``lightBias`` and a little at random; its
blade points sideways and downwards (ivy leaves hang). It opens half a year after its node
is born and reaches full size a year later; it withers with its node's support.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ruinkit_ivy.growth import GrowthResult, hash_uniform, hash_unit_vectors

LEAF_DELAY_YEARS = 0.5
LEAF_GROW_YEARS = 1.0
PROTOTYPES = 3  # green leaf shapes; the same shapes browned follow them (index + PROTOTYPES)
#: a cut-off stem (its support stands, something nearer the root fell) dies back where it is:
#: it thins to this fraction of its width and browns; this share of its leaves stays on, dry
DEAD_WIDTH = 0.45
DEAD_LEAF_KEEP = 0.3
DEAD_LEAF_SIZE = 0.75


@dataclass(frozen=True)
class Leaves:
    """node : (l,) index into the growth nodes; pos : (l, 3); quat : (l, 4) x, y, z, w;
    size : (l,) full-grown length (stage units); birth : (l,) year it starts to open;
    proto : (l,) prototype index."""

    node: np.ndarray
    pos: np.ndarray
    quat: np.ndarray
    size: np.ndarray
    birth: np.ndarray
    proto: np.ndarray
    hardy: np.ndarray | None = None  # (l,) bool: stays on (dry) when its stem dies back


def place_leaves(g: GrowthResult, seeds: np.ndarray, density: np.ndarray, leaf_len: np.ndarray,
                 light_bias: np.ndarray, up: np.ndarray, to_light: np.ndarray) -> Leaves:
    """Leaves of every node. seeds, density, leaf_len, light_bias : (plants,)."""
    plant = g.plant
    carries = g.k > 0  # node 0 is the root or the parent's node
    seed = seeds[plant]
    lid = g.branch_local[g.branch].astype(np.int64)
    mean = density[plant] * np.where(g.cling, 1.0, 0.5) * carries
    count = np.floor(mean + hash_uniform(seed, lid, g.k, 10)).astype(np.int64)
    node = np.repeat(np.arange(g.count), count)
    if not len(node):
        z = np.zeros(0)
        return Leaves(node.astype(np.int64), np.zeros((0, 3)), np.zeros((0, 4)), z, z, z.astype(np.int64))
    first = np.concatenate([[0], np.cumsum(count)[:-1]])
    which = np.arange(len(node)) - first[node]
    s = seed[node]
    key_a = lid[node] * 64 + which
    key_b = g.k[node].astype(np.int64)
    p = plant[node]
    cling = g.cling[node]
    out = np.where(cling[:, None], g.normal[node], to_light[None])
    rnd = hash_unit_vectors(s, key_a, key_b, 11)
    face = out + light_bias[p][:, None] * to_light[None] + 0.35 * rnd
    face /= np.maximum(np.linalg.norm(face, axis=1), 1e-12)[:, None]
    hang = -0.6 * up[None] + hash_unit_vectors(s, key_a, key_b, 13)
    blade = hang - np.einsum("ij,ij->i", hang, face)[:, None] * face
    bad = np.linalg.norm(blade, axis=1) < 1e-6
    blade[bad] = np.cross(face[bad], [1.0, 0.0, 0.0]) + 1e-3
    blade /= np.linalg.norm(blade, axis=1)[:, None]
    side = np.cross(face, blade)
    frame = np.stack([blade, side, face], axis=2)  # columns: leaf x, y, z in world
    quat = matrix_to_quat(frame)
    size = leaf_len[p] * (0.6 + 0.8 * hash_uniform(s, key_a, key_b, 15))
    jitter = hash_unit_vectors(s, key_a, key_b, 16)
    jitter -= np.einsum("ij,ij->i", jitter, out)[:, None] * out
    pos = g.pos[node] + out * (0.15 * size)[:, None] + jitter * (0.25 * size)[:, None]
    birth = g.birth[node] + LEAF_DELAY_YEARS * (0.5 + hash_uniform(s, key_a, key_b, 17))
    proto = np.minimum((hash_uniform(s, key_a, key_b, 18) * PROTOTYPES).astype(np.int64), PROTOTYPES - 1)
    hardy = hash_uniform(s, key_a, key_b, 19) < DEAD_LEAF_KEEP
    return Leaves(node, pos, quat, size, birth, proto, hardy)


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotation matrices (columns: the rotated axes) to (n, 4) unit quaternions
    x, y, z, w (Shepperd's method: of the four formulas, each row takes the one whose
    divisor is largest; all four are computed for every row, which is cheaper than masks)."""
    t = np.trace(m, axis1=1, axis2=2)
    d = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], t], axis=1)
    which = np.argmax(d, axis=1)
    r = np.sqrt(np.maximum(np.stack([1 + 2 * d[:, 0] - t, 1 + 2 * d[:, 1] - t, 1 + 2 * d[:, 2] - t, 1 + t], axis=1),
                           1e-12))
    a21, a12 = m[:, 2, 1], m[:, 1, 2]
    a02, a20 = m[:, 0, 2], m[:, 2, 0]
    a10, a01 = m[:, 1, 0], m[:, 0, 1]
    cand = np.empty((4, len(m), 4))
    r0, r1, r2, r3 = (r[:, i] for i in range(4))
    cand[0] = np.stack([0.5 * r0, (a10 + a01) / (2 * r0), (a20 + a02) / (2 * r0), (a21 - a12) / (2 * r0)], axis=1)
    cand[1] = np.stack([(a10 + a01) / (2 * r1), 0.5 * r1, (a21 + a12) / (2 * r1), (a02 - a20) / (2 * r1)], axis=1)
    cand[2] = np.stack([(a20 + a02) / (2 * r2), (a21 + a12) / (2 * r2), 0.5 * r2, (a10 - a01) / (2 * r2)], axis=1)
    cand[3] = np.stack([(a21 - a12) / (2 * r3), (a02 - a20) / (2 * r3), (a10 - a01) / (2 * r3), 0.5 * r3], axis=1)
    q = cand[which, np.arange(len(m))]
    return q / np.linalg.norm(q, axis=1)[:, None]


def leaf_scale(leaves: Leaves, doom: np.ndarray, year: float, wither_years: float,
               fell: np.ndarray | None = None) -> np.ndarray:
    """(l,) scale factor at ``year``: 0 before opening, grows to 1; after its stem dies back
    (``doom``) most leaves drop and the hardy ones shrink a little and stay, dry; a leaf
    whose own support falls (``fell``) goes with it."""
    grow = np.clip((year - leaves.birth) / LEAF_GROW_YEARS, 0.0, 1.0)
    w = wither(doom, year, wither_years)
    hardy = leaves.hardy if leaves.hardy is not None else np.zeros(len(grow), bool)
    after = np.where(hardy, DEAD_LEAF_SIZE + (1.0 - DEAD_LEAF_SIZE) * w, w)
    if fell is not None:
        after = after * wither(fell, year, wither_years)
    return grow * after


def leaf_dead(doom: np.ndarray, year: float, wither_years: float) -> np.ndarray:
    """(l,) bool: the leaf has browned (half way through its stem's dying back)."""
    return year >= doom + 0.5 * wither_years


def stem_factor(doom: np.ndarray, fell: np.ndarray | None, years, wither_years: float) -> np.ndarray:
    """Width factor of stem nodes: 1 while alive; a cut-off stem thins to ``DEAD_WIDTH``
    over ``wither_years`` and stays; a stem on a support that falls goes to 0 with it.
    doom, fell : (n,); years : (s, 1). Returns (s, n)."""
    f = DEAD_WIDTH + (1.0 - DEAD_WIDTH) * wither(doom[None, :], years, wither_years)
    if fell is not None:
        f = f * wither(fell[None, :], years, wither_years)
    return f


def wither(doom: np.ndarray, year, wither_years: float) -> np.ndarray:
    """1 while the support stands, falling to 0 over ``wither_years`` after it falls."""
    return np.clip(1.0 - (year - doom) / max(wither_years, 1e-9), 0.0, 1.0)


def leaf_outline(variant: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An ivy leaf (three lobes) in the XY plane, petiole at the origin, tip at x = 1, facing
    +Z. Returns (points (n, 3), faceVertexCounts, faceVertexIndices) as a triangle fan."""
    w = (1.0, 0.8, 1.2)[variant % 3]
    rim = np.array([[0.0, 0.0], [0.18, -0.30], [0.30, -0.48], [0.45, -0.28], [0.62, -0.22],
                    [1.0, 0.0], [0.62, 0.22], [0.45, 0.28], [0.30, 0.48], [0.18, 0.30]])
    rim[:, 1] *= w
    centre = np.array([[0.42, 0.0]])
    pts2 = np.vstack([centre, rim])
    pts = np.column_stack([pts2, np.zeros(len(pts2))])
    n = len(rim)
    idx = np.array([[0, 1 + i, 1 + (i + 1) % n] for i in range(n)], np.int32).ravel()
    return pts, np.full(n, 3, np.int32), idx

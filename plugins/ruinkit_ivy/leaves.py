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
PROTOTYPES = 3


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
    return Leaves(node, pos, quat, size, birth, proto)


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotation matrices (columns: the rotated axes) to (n, 4) unit quaternions
    x, y, z, w (Shepperd's method: divide by the largest of the four candidates)."""
    t = np.trace(m, axis1=1, axis2=2)
    cand = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], t], axis=1)
    which = np.argmax(cand, axis=1)
    q = np.empty((len(m), 4))
    for i in range(3):
        j, k = (i + 1) % 3, (i + 2) % 3
        sel = which == i
        if sel.any():
            r = np.sqrt(np.maximum(1.0 + 2.0 * m[sel, i, i] - t[sel], 1e-300))
            q[sel, i] = 0.5 * r
            q[sel, j] = (m[sel, j, i] + m[sel, i, j]) / (2.0 * r)
            q[sel, k] = (m[sel, k, i] + m[sel, i, k]) / (2.0 * r)
            q[sel, 3] = (m[sel, k, j] - m[sel, j, k]) / (2.0 * r)
    sel = which == 3
    if sel.any():
        r = np.sqrt(1.0 + t[sel])
        q[sel, 3] = 0.5 * r
        q[sel, 0] = (m[sel, 2, 1] - m[sel, 1, 2]) / (2.0 * r)
        q[sel, 1] = (m[sel, 0, 2] - m[sel, 2, 0]) / (2.0 * r)
        q[sel, 2] = (m[sel, 1, 0] - m[sel, 0, 1]) / (2.0 * r)
    return q / np.linalg.norm(q, axis=1)[:, None]


def leaf_scale(leaves: Leaves, doom: np.ndarray, year: float, wither_years: float) -> np.ndarray:
    """(l,) scale factor at ``year``: 0 before opening, grows to 1, withers after doom."""
    grow = np.clip((year - leaves.birth) / LEAF_GROW_YEARS, 0.0, 1.0)
    return grow * wither(doom, year, wither_years)


def wither(doom: np.ndarray, year: float, wither_years: float) -> np.ndarray:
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

"""Moss coverage: pure numpy, no USD.

The reference model (the thesis) is ``f = s * t * (1 - hn)`` with ``hn`` the height of a point
normalised over its object along the up axis. We keep it as the special case
``height_weight = 1`` with every other cue at 0, and improve it with exposure cues that
multiply a per-vertex growth *rate*; coverage is the clamped integral of that rate over the
years, so it never decreases however the cues change (a fragment that falls switches to the
rate of its resting pose from its break year on).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CoverageModel:
    """Weights of the exposure cues (all >= 0; 0 switches a cue off).

    full_years : years a reference surface (bottom of a vertical, open wall, strength 1)
        takes to be fully covered. Favourable surfaces get there sooner.
    height_weight : beta in ``(1 - beta) + beta * (1 - hn)``; 1 is the reference formula.
    up_weight, down_weight : gain on up-facing and loss on down-facing surfaces (|n . up|).
    occlusion_weight : gain in crevices, times the ambient occlusion in [0, 1].
    ground_weight, ground_distance : gain near the ground, fading over ``groundDistance``
        metres (e-folding length).
    vegetation_weight, vegetation_distance : the same near trees and other vegetation.
    sun_weight : ``w *= max(1 - sun_weight * sun, 0.1)`` with ``sun`` in [-1, 1] how squarely a
        face looks towards the sun's azimuth: sunlit fronts dry out, the side away gathers.
    drip_weight : gain in the drip streak below a ledge, sill or roof edge (``drip`` in [0, 1]).
    patchiness : in [0, 1): ``w *= (1 - p) + 2 p * patch`` with ``patch`` in [0, 1] a noise
        field about a metre across, so moss grows in patches, not as a tint.
    ground_band : in [0, 1]: in the splash zone of a shaded wall the patches merge into a band
        (splashed rain and rising damp keep the whole foot of the wall wet): ``p`` is lowered to
        ``p (1 - ground_band * exp(-dist_ground / ground_distance) * clip(1 - sun, 0, 1))``
        (only with the ground cue on; a face towards the sun dries between showers and stays
        patchier, one looking straight at it as patchy as anywhere).
    """

    full_years: float = 40.0
    height_weight: float = 0.7
    up_weight: float = 0.8
    down_weight: float = 0.7
    occlusion_weight: float = 0.8
    ground_weight: float = 0.6
    ground_distance: float = 1.5
    vegetation_weight: float = 0.4
    vegetation_distance: float = 3.0
    sun_weight: float = 0.0
    drip_weight: float = 0.0
    patchiness: float = 0.0
    ground_band: float = 0.0


def height_fraction(heights: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """``(h - lo) / (hi - lo)`` clipped to [0, 1]; 0 everywhere for a zero-height object.

    heights : (n,) float, along the up axis
    """
    heights = np.asarray(heights, dtype=np.float64)
    span = float(hi) - float(lo)
    if not np.isfinite(span) or span <= 1e-12 * max(1.0, abs(float(hi)), abs(float(lo))):
        return np.zeros(len(heights))
    return np.clip((heights - lo) / span, 0.0, 1.0)


def exposure_weight(height01: np.ndarray, normals: np.ndarray, up: np.ndarray,
                    occlusion: np.ndarray | None, ground_dist_m: np.ndarray | None,
                    vegetation_dist_m: np.ndarray | None, model: CoverageModel, *,
                    sun: np.ndarray | None = None, drip: np.ndarray | None = None,
                    patch: np.ndarray | None = None) -> np.ndarray:
    """Growth-rate multiplier (>= 0) per point (vertex or face corner), 1 on the reference
    surface.

    height01 : (n,) float in [0, 1], normalised height over the object
    normals : (n, 3) float, unit (zero rows allowed: treated as vertical)
    up : (3,) float, unit up axis
    occlusion : (n,) float in [0, 1] or None (no occlusion cue)
    ground_dist_m, vegetation_dist_m : (n,) float metres or None
    sun, drip, patch : (n,) float or None (see CoverageModel)
    """
    b = model.height_weight
    w = (1.0 - b) + b * (1.0 - np.asarray(height01, dtype=np.float64))
    facing = np.asarray(normals, dtype=np.float64) @ np.asarray(up, dtype=np.float64)
    w = w * np.maximum(1.0 + model.up_weight * np.maximum(facing, 0.0)
                       - model.down_weight * np.maximum(-facing, 0.0), 0.0)
    if occlusion is not None:
        w = w * (1.0 + model.occlusion_weight * np.clip(occlusion, 0.0, 1.0))
    splash = None
    if ground_dist_m is not None and model.ground_distance > 0:
        splash = np.exp(-np.maximum(ground_dist_m, 0.0) / model.ground_distance)
        w = w * (1.0 + model.ground_weight * splash)
    if vegetation_dist_m is not None and model.vegetation_distance > 0:
        w = w * (1.0 + model.vegetation_weight
                 * np.exp(-np.maximum(vegetation_dist_m, 0.0) / model.vegetation_distance))
    if sun is not None and model.sun_weight > 0:
        w = w * np.maximum(1.0 - model.sun_weight * np.clip(sun, -1.0, 1.0), 0.1)
    if drip is not None and model.drip_weight > 0:
        w = w * (1.0 + model.drip_weight * np.clip(drip, 0.0, 1.0))
    if patch is not None and model.patchiness > 0:
        p = min(model.patchiness, 0.999)
        if splash is not None and model.ground_weight > 0 and model.ground_band > 0:
            # where the sun dries the foot of a wall between showers it stays patchy
            shade = 1.0 if sun is None or model.sun_weight <= 0 else np.clip(1.0 - np.asarray(sun), 0.0, 1.0)
            p = p * (1.0 - min(model.ground_band, 1.0) * splash * shade)
        w = w * ((1.0 - p) + 2.0 * p * np.clip(patch, 0.0, 1.0))
    return np.where(np.isfinite(w), w, 0.0)


def sun_facing(normals: np.ndarray, up: np.ndarray, sun_travel: np.ndarray) -> np.ndarray:
    """How squarely each face looks towards the sun's azimuth, in [-1, 1] (0 for flat faces).

    normals : (n, 3) unit; sun_travel : (3,) the direction the sunlight travels.
    """
    up = np.asarray(up, np.float64)
    towards = -np.asarray(sun_travel, np.float64)
    towards = towards - up * (towards @ up)
    length = np.linalg.norm(towards)
    if length < 1e-9:  # the sun straight overhead: no side is sunnier
        return np.zeros(len(normals))
    n = np.asarray(normals, np.float64)
    horizontal = n - (n @ up)[:, None] * up[None, :]
    return horizontal @ (towards / length)


def _hash01(ix, iy, iz, seed: int) -> np.ndarray:
    """A deterministic value in [0, 1) per integer lattice point (splitmix64-style hash)."""
    with np.errstate(over="ignore"):
        h = (ix.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
             ^ iy.astype(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)
             ^ iz.astype(np.uint64) * np.uint64(0x165667B19E3779F9)
             ^ np.uint64(seed & 0xFFFFFFFFFFFFFFFF))
        h ^= h >> np.uint64(31)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(27)
        h *= np.uint64(0x94D049BB133111EB)
        h ^= h >> np.uint64(31)
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def value_noise(points: np.ndarray, cell: float, seed: int, octaves: int = 3) -> np.ndarray:
    """Smooth 3D value noise in [0, 1] with features about ``cell`` across (deterministic).

    points : (n, 3) float, in the same unit as ``cell``. Octaves at half the size add detail.
    """
    p = np.asarray(points, np.float64)
    total = np.zeros(len(p))
    norm = 0.0
    for o in range(octaves):
        q = p / (cell / (2 ** o)) + 17.0 * o
        i0 = np.floor(q)
        f = q - i0
        f = f * f * (3.0 - 2.0 * f)
        i0 = i0.astype(np.int64)
        acc = np.zeros(len(p))
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    wgt = ((f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1])
                           * (f[:, 2] if dz else 1 - f[:, 2]))
                    acc += wgt * _hash01(i0[:, 0] + dx, i0[:, 1] + dy, i0[:, 2] + dz, seed + 1013 * o)
        amp = 0.5 ** o
        total += amp * acc
        norm += amp
    return total / norm


def contrast(noise: np.ndarray, width: float = 0.15) -> np.ndarray:
    """Noise pushed towards 0 and 1 around its middle: patches with edges, not a haze."""
    return np.clip((np.asarray(noise) - 0.5) / (2.0 * width) + 0.5, 0.0, 1.0)


class Ledges:
    """What catches rain and lets it run down the wall below: points on up-facing surfaces
    (the top of a sill, a cornice, a ledge, a roof edge), ready for drip-streak queries.

    points : (m, 3); up : (3,) unit; length : how far a streak runs down; reach : how far
    sideways from a ledge point it reaches (same unit as the points).
    """

    def __init__(self, points: np.ndarray, up: np.ndarray, length: float, reach: float):
        from scipy.spatial import cKDTree

        self.points = np.asarray(points, np.float64).reshape(-1, 3)
        self.up = np.asarray(up, np.float64)
        self.length, self.reach = float(length), float(reach)
        # the up axis squeezed: a ball of radius ``reach`` about the point ``length / 2``
        # above a wall point is an upright ellipsoid spanning ``length`` above it
        self._squeeze = self.reach / max(0.5 * self.length, 1e-12)
        ok = len(self.points) and self.length > 0 and self.reach > 0
        self._tree = cKDTree(self._scaled(self.points)) if ok else None

    def _scaled(self, p: np.ndarray) -> np.ndarray:
        return p + (self._squeeze - 1.0) * (p @ self.up)[:, None] * self.up[None, :]

    def streaks(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Drip-streak strength in [0, 1] per point: 1 just below a ledge point, fading to 0
        ``length`` below it; 0 on faces that are not steep (``|n . up| >= 0.5``)."""
        points = np.asarray(points, np.float64)
        out = np.zeros(len(points))
        steep = np.abs(np.asarray(normals) @ self.up) < 0.5
        if self._tree is None or not steep.any():
            return out
        idx = np.flatnonzero(steep)
        k = min(4, len(self.points))
        dist, near = self._tree.query(self._scaled(points[idx] + self.up * (0.5 * self.length)), k=k,
                                      distance_upper_bound=self.reach)
        dist, near = dist.reshape(len(idx), k), near.reshape(len(idx), k)
        above = self.points[np.minimum(near, len(self.points) - 1)] @ self.up - (points[idx] @ self.up)[:, None]
        above = np.where(np.isfinite(dist) & (above > 0.02 * self.length), above, np.inf)
        out[idx] = np.clip(1.0 - above.min(axis=1) / self.length, 0.0, 1.0)
        return out


def coverage_over_time(years: np.ndarray, start: np.ndarray, phase_years: np.ndarray,
                       weights: np.ndarray, strength, full_years: float) -> np.ndarray:
    """Coverage of each vertex at each year: ``clip(s / T * integral of w over time, 0, 1)``.

    years : (k,) float, the sampled years
    start : (n,) float, the year each vertex starts to gather moss (inf: never)
    phase_years : (p,) float, increasing: phase j's weights apply from phase_years[j] on;
        or (p, n): each vertex's own phase years (a fallen fragment's settle year)
    weights : (p, n) float >= 0
    strength : float or (n,) float >= 0
    Returns (k, n) float32 in [0, 1], non-decreasing along k when ``years`` increases.
    """
    years = np.asarray(years, dtype=np.float64).reshape(-1, 1)
    start = np.asarray(start, dtype=np.float64).reshape(1, -1)
    phase_years = np.asarray(phase_years, dtype=np.float64)
    phase_years = phase_years.reshape(len(phase_years), -1) if phase_years.ndim > 1 else phase_years.ravel()
    weights = np.asarray(weights, dtype=np.float64).reshape(len(phase_years), -1)
    if weights.shape[1] != start.shape[1]:
        raise ValueError(f"weights have {weights.shape[1]} vertices, start {start.shape[1]}")
    acc = np.zeros((years.shape[0], start.shape[1]))
    for j in range(len(phase_years)):
        lo = np.maximum(phase_years[j], start)
        hi = phase_years[j + 1] if j + 1 < len(phase_years) else np.inf
        acc += np.clip(np.minimum(years, hi) - lo, 0.0, None) * np.maximum(weights[j], 0.0)
    rate = np.asarray(strength, dtype=np.float64) / max(float(full_years), 1e-9)
    out = np.clip(acc * rate, 0.0, 1.0)
    out[~np.isfinite(out)] = 0.0
    return out.astype(np.float32)


def vertex_normals(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (unit; zero rows for unused vertices).

    points : (n, 3) float; triangles : (t, 3) int
    """
    n = np.zeros((len(points), 3))
    if len(triangles):
        p = points[triangles]
        fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        for k in range(3):
            for c in range(3):
                n[:, c] += np.bincount(triangles[:, k], weights=fn[:, c], minlength=len(points))
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, length, out=np.zeros_like(n), where=length > 0)


def fan_triangulate(face_counts: np.ndarray, face_indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan triangulation of every polygon, vectorised (enough for normals, rays and baking).

    Returns (triangles (t, 3) int64 into the points, corners (t, 3) int64 into face_indices,
    i.e. face-vertex positions, for faceVarying primvars).
    """
    counts = np.asarray(face_counts, dtype=np.int64)
    counts = np.where(counts >= 3, counts, 0) if len(counts) else counts
    raw = np.asarray(face_counts, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(raw)[:-1]]) if len(raw) else np.zeros(0, np.int64)
    ntri = np.maximum(counts - 2, 0)
    total = int(ntri.sum())
    if total == 0:
        return np.zeros((0, 3), np.int64), np.zeros((0, 3), np.int64)
    face = np.repeat(np.arange(len(counts)), ntri)
    k = np.arange(total) - np.repeat(np.cumsum(ntri) - ntri, ntri)
    s = starts[face]
    corners = np.stack([s, s + k + 1, s + k + 2], axis=1)
    idx = np.asarray(face_indices, dtype=np.int64)
    return idx[corners], corners


def hemisphere_directions(count: int) -> np.ndarray:
    """``count`` cosine-weighted unit directions about +Z (a Fibonacci spiral; deterministic).

    Returns (count, 3) float64.
    """
    i = np.arange(count) + 0.5
    r = np.sqrt(i / count)
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(1.0 - r * r, 0.0))], axis=1)


def tangent_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents per normal (n, 3) -> ((n, 3), (n, 3)); any basis, deterministic."""
    n = np.asarray(normals, dtype=np.float64)
    helper = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t = np.cross(n, helper)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    return t, np.cross(n, t)

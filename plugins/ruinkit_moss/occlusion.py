"""Ambient occlusion by ray casting through Embree (embreex): crevices and shade gather moss.

All rays of a call go to Embree in one batch. A ray budget caps the work: above it the rays
per vertex drop (down to 2), then occlusion is cast from a deterministic subset of vertices
and spread to the others from their nearest cast neighbour.
"""

from __future__ import annotations

import numpy as np

from ruinkit import rays
from ruinkit_moss.coverage import hemisphere_directions, tangent_frames

MIN_RAYS = 2


def have_embree() -> bool:
    return rays.available()


class Occluders:
    """An Embree scene of world-space triangles (:class:`ruinkit.rays.Triangles`).

    triangles : (t, 3, 3) float, world-space corner positions
    """

    def __init__(self, triangles: np.ndarray):
        if not rays.available():  # pragma: no cover
            raise ImportError("embreex is missing: pip install embreex (or set moss.occlusion=false)")
        self.bvh = rays.Triangles(triangles)
        self.count = self.bvh.count

    def hits(self, origins: np.ndarray, directions: np.ndarray, max_dist: float) -> np.ndarray:
        """Whether each ray hits something within ``max_dist``: (r,) bool."""
        return self.bvh.occluded(origins, directions, max_dist)


def ambient_occlusion(occluders: Occluders, points: np.ndarray, normals: np.ndarray, *,
                      rays: int, radius: float, offset: float, budget: int,
                      rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """Fraction of cosine-weighted hemisphere rays that hit within ``radius``.

    points, normals : (n, 3) float (world, unit normals; zero normals give 0)
    Returns ((n,) float in [0, 1], rays cast).
    """
    n = len(points)
    occ = np.zeros(n)
    valid = np.linalg.norm(normals, axis=1) > 0.5
    idx = np.nonzero(valid)[0]
    if not len(idx) or rays <= 0 or occluders.count == 0:
        return occ, 0
    k = int(min(rays, max(MIN_RAYS, budget // max(len(idx), 1))))
    cast = idx
    if len(idx) * k > budget:
        m = max(1, budget // k)
        cast = np.sort(rng.choice(idx, size=m, replace=False))
    base = hemisphere_directions(k)
    # a random spin of the spiral per vertex, so neighbours do not share the same ray pattern
    spin = rng.uniform(0, 2 * np.pi, size=len(cast))
    step = max(1, (1 << 21) // k)  # vertices per batch: about two million rays at a time
    for a in range(0, len(cast), step):
        sel = cast[a:a + step]
        nrm = normals[sel]
        t1, t2 = tangent_frames(nrm)
        c, s = np.cos(spin[a:a + step])[:, None], np.sin(spin[a:a + step])[:, None]
        a1, a2 = c * t1 + s * t2, -s * t1 + c * t2
        dirs = (base[None, :, 0:1] * a1[:, None, :] + base[None, :, 1:2] * a2[:, None, :]
                + base[None, :, 2:3] * nrm[:, None, :]).reshape(-1, 3)
        origins = np.repeat(points[sel] + nrm * offset, k, axis=0)
        occ[sel] = occluders.hits(origins, dirs, radius).reshape(len(sel), k).mean(axis=1)
    if len(cast) < len(idx):
        from scipy.spatial import cKDTree

        rest = np.setdiff1d(idx, cast, assume_unique=True)
        _, near = cKDTree(points[cast]).query(points[rest])
        occ[rest] = occ[cast][near]
    return occ, len(cast) * k

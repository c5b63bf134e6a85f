"""The ground of a physics world as a height field sampled from the scene's ground meshes.

Why: a plane at the buildings' base lets rubble sink under ground tiles, kerbs and terrain
that rise above it (the Kenney street's tiles: 210 fragments under the ground). The real
ground meshes are sampled on a regular grid (rays cast down, the highest hit per sample)
and handed to MuJoCo as a height field, so rubble lands on the surface a viewer sees.
Samples with no ground mesh above or below them take the plane's height.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pxr import Usd, UsdGeom

from ruinkit.arrays import matrix_to_numpy


@dataclass
class Terrain:
    """Heights on a grid in the physics frame (z up, see ``simulate.frame_zup``).

    x0, y0 : the first sample's position; cell : sample spacing (scene units);
    heights : (ny, nx) float, row k at y0 + k * cell, column j at x0 + j * cell.
    """

    x0: float
    y0: float
    cell: float
    heights: np.ndarray


def ground_triangles(stage: Usd.Stage, ground_paths) -> np.ndarray:
    """(t, 3, 3) world triangles of every mesh under the ground prims (fan-triangulated)."""
    tris = []
    for path in ground_paths:
        root = stage.GetPrimAtPath(path)
        if not root:
            continue
        for p in Usd.PrimRange(root):
            if not p.IsA(UsdGeom.Mesh):
                continue
            m = UsdGeom.Mesh(p)
            pts = np.asarray(m.GetPointsAttr().Get() or [], float).reshape(-1, 3)
            counts = np.asarray(m.GetFaceVertexCountsAttr().Get() or [], np.int64)
            idx = np.asarray(m.GetFaceVertexIndicesAttr().Get() or [], np.int64)
            if not len(pts) or not len(counts) or counts.sum() != len(idx) or (idx >= len(pts)).any():
                continue
            w = matrix_to_numpy(UsdGeom.Xformable(p).ComputeLocalToWorldTransform(Usd.TimeCode.Default()))
            wp = pts @ w[:3, :3] + w[3, :3]
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
            for c in np.unique(counts[counts >= 3]):  # fans of all faces with c corners at once
                s = starts[counts == c]
                for k in range(1, c - 1):
                    tris.append(wp[np.stack([idx[s], idx[s + k], idx[s + k + 1]], 1)])
    return np.concatenate(tris) if tris else np.zeros((0, 3, 3))


def sample(tris_world: np.ndarray, frame: np.ndarray, lo, hi, cell: float, floor: float) -> Terrain | None:
    """Height field over the physics-frame box ``lo``..``hi`` (x, y), ``cell`` apart, on a
    lattice aligned to multiples of ``cell`` (neighbouring blocks sample the same points):
    the highest ground hit per sample, ``floor`` where none. None when no ground lies there."""
    import trimesh

    if not len(tris_world):
        return None
    tris = tris_world @ frame.T
    x0 = np.floor(lo[0] / cell) * cell
    y0 = np.floor(lo[1] / cell) * cell
    nx = int(np.ceil((hi[0] - x0) / cell)) + 1
    ny = int(np.ceil((hi[1] - y0) / cell)) + 1
    tlo, thi = tris.min(1), tris.max(1)
    near = (thi[:, 0] >= x0) & (tlo[:, 0] <= x0 + nx * cell) & (thi[:, 1] >= y0) & (tlo[:, 1] <= y0 + ny * cell)
    tris = tris[near]
    if not len(tris) or nx < 2 or ny < 2:
        return None
    mesh = trimesh.Trimesh(vertices=tris.reshape(-1, 3), faces=np.arange(3 * len(tris)).reshape(-1, 3), process=False)
    gx, gy = np.meshgrid(x0 + cell * np.arange(nx), y0 + cell * np.arange(ny))
    top = float(tris[..., 2].max()) + 1.0
    origins = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, top)], 1)
    heights = np.full(gx.size, -np.inf)
    locs, ray, _ = mesh.ray.intersects_location(origins, np.repeat([[0.0, 0.0, -1.0]], len(origins), 0),
                                                multiple_hits=True)
    if len(ray):
        np.maximum.at(heights, ray, locs[:, 2])
    if not np.isfinite(heights).any():
        return None
    heights = np.where(np.isfinite(heights), np.maximum(heights, floor), floor)
    return Terrain(float(x0), float(y0), float(cell), _steps_kept_up(heights.reshape(ny, nx), cell))


def _steps_kept_up(h: np.ndarray, cell: float) -> np.ndarray:
    """Heights where a step steeper than 45 degrees between neighbouring samples (a tile's
    edge, a kerb, a plinth) gives the lower sample the higher height.

    MuJoCo draws a height field as triangles between the samples, so a vertical step becomes
    a ramp one cell wide; where the step's edge lies between two samples, part of the ramp
    lies under the upper surface, and rubble there sank up to the step's height under what a
    viewer sees (the Kenney street: 7 fragments, 4-39 cm under its tiles). Moving the ramp
    to the lower side keeps the upper surface whole; rubble within a cell of the step's foot
    may rest up to the step's height above the lower surface. Slopes under 45 degrees are
    drawn as sampled (a max filter everywhere would lift every slope by its rise over a cell)."""
    out = h.copy()
    ny, nx = h.shape
    for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)):
        reach = cell * np.hypot(dy, dx)
        ys, yd = slice(max(dy, 0), ny + min(dy, 0)), slice(max(-dy, 0), ny + min(-dy, 0))
        xs, xd = slice(max(dx, 0), nx + min(dx, 0)), slice(max(-dx, 0), nx + min(-dx, 0))
        nb = h[ys, xs]  # the neighbour (dy, dx) of each sample in out[yd, xd]
        step = nb - h[yd, xd] > reach
        out[yd, xd] = np.where(step, np.maximum(out[yd, xd], nb), out[yd, xd])
    return out


def height_at(terrain: Terrain, xy: np.ndarray) -> np.ndarray:
    """Bilinear height of the field at physics-frame points (k, 2) (clamped to the grid)."""
    h = terrain.heights
    ny, nx = h.shape
    u = np.clip((xy[:, 0] - terrain.x0) / terrain.cell, 0, nx - 1 - 1e-9)
    v = np.clip((xy[:, 1] - terrain.y0) / terrain.cell, 0, ny - 1 - 1e-9)
    j, k = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - j, v - k
    return ((h[k, j] * (1 - fu) + h[k, j + 1] * fu) * (1 - fv)
            + (h[k + 1, j] * (1 - fu) + h[k + 1, j + 1] * fu) * fv)

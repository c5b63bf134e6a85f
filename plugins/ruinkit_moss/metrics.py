"""Where the moss is, measured on a ruin as any reader sees it (the mask at the material's
year, see ``ruinkit.preview.moss_mask``): the figures the tests and ``bench_moss`` check.

Every figure is area-weighted over the face corners of the standing building meshes at a
year (meshes that moved since year 0 are rubble and left out, and so are the prototypes under a
PointInstancer: heap stones, ivy leaves and plants are drawn only as instances):

* ``up``: mean coverage of up-facing faces (``n . up > 0.7``: ledges, sills, roofs, tops);
* ``sunlit``: mean coverage of steep faces (``|n . up| < 0.3``) that look within 60 degrees of
  the sun's azimuth (the moss processor's sun: ``moss.sun`` or the scene's DistantLight);
* ``walls``: mean coverage of all steep faces; ``bottom``: of their corners less than a metre
  above the foot of their building;
* ``facade_std``: the standard deviation of coverage within each facade (a building's steep
  faces grouped by which of four directions they look), averaged over the facades;
* ``bare_walls``: the share of steep area whose coverage is under 0.5 (base colour shows);
* ``glass``: the largest coverage on any face bound to a glass material, standing or fallen
  (0 where none is written).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pxr import Usd, UsdGeom, UsdShade

from ruinkit.preview import moss_mask
from ruinkit.scene import visible_meshes
from ruinkit_moss.coverage import sun_facing

UP, STEEP, SUNLIT = 0.7, 0.3, 0.5


@dataclass
class MossFigures:
    year: float
    up: float
    sunlit: float
    walls: float
    bottom: float
    facade_std: float
    bare_walls: float
    glass: float
    glass_faces: int
    facades: int

    @property
    def up_over_sunlit(self) -> float:
        return self.up / max(self.sunlit, 1e-9)

    @property
    def bottom_over_walls(self) -> float:
        return self.bottom / max(self.walls, 1e-9)

    def lines(self) -> list[str]:
        return [f"up-facing {self.up:.3f} vs sunlit vertical {self.sunlit:.3f}: {self.up_over_sunlit:.2f}x (>= 2)",
                f"bottom metre {self.bottom:.3f} vs wall mean {self.walls:.3f}: {self.bottom_over_walls:.2f}x (>= 1.5)",
                f"std-dev within a facade {self.facade_std:.3f} over {self.facades} facades (>= 0.15)",
                f"walls under 0.5 coverage {self.bare_walls * 100:.1f} % of their area (>= 40 %)",
                f"glass: max coverage {self.glass:.3f} on {self.glass_faces} faces (= 0)"]


def figures(stage: Usd.Stage, year: float, timecode: float, sun: np.ndarray | None = None) -> MossFigures:
    """The figures above at ``year`` (shown at USD time ``timecode``); ``sun``: the direction
    sunlight travels, when the ruin was made with ``moss.sun`` (else the scene's light)."""
    from ruinkit.scene import discover
    from ruinkit_moss.processor import is_glass, sun_travel

    info = discover(stage)
    up_i = info.up_index
    up = np.eye(3)[up_i]
    mpu = info.meters_per_unit or 1.0
    sun = sun_travel(stage, up_i, (0.0, 0.0, 0.0) if sun is None else sun)
    tc, t0 = Usd.TimeCode(timecode), Usd.TimeCode(0.0)
    acc = {k: [0.0, 0.0] for k in ("up", "sunlit", "walls", "bottom", "bare")}
    facade: dict[tuple, list] = {}
    glass_max, glass_faces = 0.0, 0
    for b in info.buildings:
        root = stage.GetPrimAtPath(b.path)
        meshes = [p for p in visible_meshes(root)
                  if UsdGeom.Imageable(p).ComputeVisibility(tc) != UsdGeom.Tokens.invisible]
        rows = []
        for prim in meshes:
            m0 = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(t0))
            m1 = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(tc))
            rubble = not np.allclose(m0, m1, atol=1e-6)
            mesh = UsdGeom.Mesh(prim)
            pts = np.asarray(mesh.GetPointsAttr().Get(tc) or [], np.float64).reshape(-1, 3)
            counts = np.asarray(mesh.GetFaceVertexCountsAttr().Get(tc) or [], np.int64)
            idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get(tc) or [], np.int64)
            if not len(counts) or counts.sum() != len(idx):
                continue
            pts = pts @ m1[:3, :3] + m1[3, :3]
            face = np.repeat(np.arange(len(counts)), counts)
            # face normal and area from the fan of each face
            first = np.concatenate([[0], np.cumsum(counts)[:-1]])
            nrm = np.zeros((len(counts), 3))
            for k in range(1, int(counts.max()) - 1):
                ok = counts > k + 1
                a, bb, c = pts[idx[first[ok]]], pts[idx[first[ok] + k]], pts[idx[first[ok] + k + 1]]
                nrm[ok] += 0.5 * np.cross(bb - a, c - a)
            area = np.linalg.norm(nrm, axis=1) * mpu * mpu
            nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
            if UsdGeom.Mesh(prim).GetOrientationAttr().Get() == UsdGeom.Tokens.leftHanded:
                nrm = -nrm
            cov = moss_mask.prim_coverage(prim, tc)
            if cov is None:
                cov_c = np.zeros(len(idx), np.float32)
            elif len(cov) == len(idx):
                cov_c = cov
            elif len(cov) == len(pts):
                cov_c = cov[idx]
            else:
                continue
            glass = np.zeros(len(counts), bool)
            mat = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()[0]
            subsets = UsdShade.MaterialBindingAPI(prim).GetMaterialBindSubsets()
            if is_glass(mat if mat else None):
                glass[:] = True
                for s in subsets:
                    if not is_glass(UsdShade.MaterialBindingAPI(s.GetPrim()).ComputeBoundMaterial()[0] or None):
                        glass[np.asarray(s.GetIndicesAttr().Get() or [], np.int64)] = False
            for s in subsets:
                if is_glass(UsdShade.MaterialBindingAPI(s.GetPrim()).ComputeBoundMaterial()[0] or None):
                    glass[np.asarray(s.GetIndicesAttr().Get() or [], np.int64)] = True
            if glass.any():
                g = glass[face]
                glass_max = max(glass_max, float(cov_c[g].max()))
                glass_faces += int(glass.sum())
            if rubble:
                continue
            w = (area / np.maximum(counts, 1))[face] * ~glass[face]
            rows.append((pts[idx], nrm[face], cov_c.astype(np.float64), w))
        if not rows:
            continue
        p = np.concatenate([r[0] for r in rows])
        n = np.concatenate([r[1] for r in rows])
        c = np.concatenate([r[2] for r in rows])
        w = np.concatenate([r[3] for r in rows])
        facing = n @ up
        steep = np.abs(facing) < STEEP
        foot = float(p[:, up_i].min())
        sunny = sun_facing(n, up, sun)
        for key, sel in (("up", facing > UP), ("sunlit", steep & (sunny > SUNLIT)), ("walls", steep),
                         ("bottom", steep & ((p[:, up_i] - foot) * mpu < 1.0))):
            acc[key][0] += float((c[sel] * w[sel]).sum())
            acc[key][1] += float(w[sel].sum())
        acc["bare"][0] += float(w[steep & (c < 0.5)].sum())
        acc["bare"][1] += float(w[steep].sum())
        # facades: the steep faces of the building by the quadrant they look towards
        axes = [i for i in range(3) if i != up_i]
        quad = np.argmax(np.stack([n[:, axes[0]], -n[:, axes[0]], n[:, axes[1]], -n[:, axes[1]]], axis=1), axis=1)
        for q in range(4):
            sel = steep & (quad == q)
            if w[sel].sum() * 1.0 >= 4.0:  # at least 4 m2 of facade
                facade[(b.path, q)] = [c[sel], w[sel]]

    def mean(key):
        num, den = acc[key]
        return num / den if den > 0 else 0.0

    stds = []
    for cc, ww in facade.values():
        m = np.average(cc, weights=ww)
        stds.append(float(np.sqrt(np.average((cc - m) ** 2, weights=ww))))
    return MossFigures(year, mean("up"), mean("sunlit"), mean("walls"), mean("bottom"),
                       float(np.mean(stds)) if stds else 0.0, mean("bare"), glass_max, glass_faces, len(stds))

"""Rubble heaps as places for plants: collapse's ``B/RuinRubble/Heaps`` (docs/collapse.md,
"Rubble heaps") read back as discs that grow over the years.

A heap h is the disc of radius ``ruin:rubble:radius[h]`` around the mound instance
``positions[6 h]`` of the instancer (in the building's space), a paraboloid
``0.45 r (1 - (d / r)^2)`` high. Vegetation takes it over like other rubble: sites are drawn
on the mound's surface, each open once the heap has grown over it (and settled). Without heaps
(an older collapse layer, heaps turned off) nothing here applies.
"""

from __future__ import annotations

import itertools

from dataclasses import dataclass

import numpy as np
from pxr import Usd, UsdGeom

from ruinkit.arrays import matrix_to_numpy

HEAPS = "RuinRubble/Heaps"
INSTANCES_PER_HEAP = 6  # a mound and five stones
MOUND_HEIGHT = 0.45  # mound height over its footprint radius
#: a heap's gravel and dust settle within a year of the landing that brought them; unlike
#: coarse fragments (2 years, then 2 more for soil to gather) they take ruderals at once
SETTLE_YEARS = 1.0
RUBBLE_EXTRA_YEARS = 2.0  # the soil wait fragments' rubble has (trees.processor._species_for) and heaps do not


@dataclass
class Heaps:
    """Every heap of the ruin, world space.

    centre (h, 3): the centre of its base at the last time code; radius (h,): its footprint
    radius at the end (scene units); years (k,) and radii (k, h): the radius at each sample
    (stepwise: a heap grows at landings); home (h,): the building it belongs to.
    """

    centre: np.ndarray
    radius: np.ndarray
    years: np.ndarray
    radii: np.ndarray
    home: np.ndarray

    def __len__(self) -> int:
        return len(self.radius)

    def reaches(self, h: np.ndarray, d: np.ndarray) -> np.ndarray:
        """(n,) the first year heap ``h[i]`` covers distance ``d[i]`` from its centre (inf: never)."""
        over = self.radii[:, h] > d[None, :]  # (k, n)
        first = np.argmax(over, axis=0)
        return np.where(over.any(axis=0), self.years[first], np.inf)

    def height(self, h: np.ndarray, d: np.ndarray) -> np.ndarray:
        """(n,) the mound's height over its base at distance ``d`` (its shape at the end)."""
        r = self.radius[h]
        return MOUND_HEIGHT * r * np.clip(1.0 - (d / np.maximum(r, 1e-12)) ** 2, 0.0, 1.0)


def read(stage: Usd.Stage, buildings, timeline, up: np.ndarray) -> Heaps | None:
    """The heaps under every building (``<Building>/RuinRubble/Heaps``), or None when there are none."""
    end = Usd.TimeCode(timeline.end)
    centres, radius, series, home = [], [], [], []
    for b in buildings:
        prim = stage.GetPrimAtPath(f"{b}/{HEAPS}")
        if not prim or not prim.IsA(UsdGeom.PointInstancer):
            continue
        attr = prim.GetAttribute("ruin:rubble:radius")
        pos = np.asarray(UsdGeom.PointInstancer(prim).GetPositionsAttr().Get(end) or [], np.float64).reshape(-1, 3)
        r_end = np.asarray(attr.Get(end) or [], np.float64) if attr else np.zeros(0)
        n = min(len(r_end), len(pos) // INSTANCES_PER_HEAP)
        if not n:
            continue
        m = matrix_to_numpy(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(end))
        scale = float(np.cbrt(abs(np.linalg.det(m[:3, :3])))) or 1.0
        c = pos[::INSTANCES_PER_HEAP][:n] @ m[:3, :3] + m[3, :3]
        times = sorted(set(attr.GetTimeSamples()) | {timeline.timecode(0.0), timeline.end})
        rows = []
        for tc in times:
            v = np.asarray(attr.Get(Usd.TimeCode(tc)) or [], np.float64)
            rows.append(np.pad(v[:n], (0, max(0, n - len(v))))[:n] * scale)
        centres.append(c)
        radius.append(r_end[:n] * scale)
        series.append((np.array([timeline.year(tc) for tc in times]), np.array(rows)))
        home += [b] * n
    if not centres:
        return None
    # one time axis for all heaps: the union of their sample years, each held stepwise
    years = np.unique(np.concatenate([y for y, _ in series]))
    radii = np.concatenate([r[np.clip(np.searchsorted(y, years, side="right") - 1, 0, len(y) - 1)]
                            for y, r in series], axis=1)
    return Heaps(np.concatenate(centres), np.concatenate(radius), years, radii, np.array(home, dtype=object))


def sites(heaps: Heaps, per_m2: float, rng: np.random.Generator, up: np.ndarray, mpu: float, settle: float):
    """Candidate sites on the heaps at ``per_m2`` per square metre of footprint: (points (n, 3)
    on the mound's surface, opens (n,) the year the heap has covered the spot plus ``settle``,
    home (n,) its building)."""
    from ruinkit_trees.sites import horizontal_frame

    a, b = horizontal_frame(up)
    area_m2 = np.pi * (heaps.radius * mpu) ** 2
    count = rng.poisson(per_m2 * area_m2)
    h = np.repeat(np.arange(len(heaps)), count)
    if not len(h):
        return np.zeros((0, 3)), np.zeros(0), np.zeros(0, dtype=object)
    d = heaps.radius[h] * np.sqrt(rng.random(len(h)))
    ang = rng.uniform(0.0, 2.0 * np.pi, len(h))
    pts = heaps.centre[h] + (np.cos(ang) * d)[:, None] * a + (np.sin(ang) * d)[:, None] * b \
        + heaps.height(h, d)[:, None] * up
    opens = heaps.reaches(h, d) + settle
    ok = np.isfinite(opens)
    return pts[ok], opens[ok], heaps.home[h][ok]


def inside(heaps: Heaps | None, points: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(n,) bool: the point lies within a heap's final footprint (seen from above)."""
    if heaps is None or not len(points):
        return np.zeros(len(points), bool)
    from scipy.spatial import cKDTree

    from ruinkit_trees.sites import horizontal_frame

    a, b = horizontal_frame(up)
    c2 = np.stack([heaps.centre @ a, heaps.centre @ b], axis=1)
    p2 = np.stack([points @ a, points @ b], axis=1)
    near = cKDTree(c2).query_ball_point(p2, float(heaps.radius.max()))
    lens = np.fromiter((len(js) for js in near), np.int64, len(near))
    js = np.fromiter(itertools.chain.from_iterable(near), np.int64, int(lens.sum()))
    owner = np.repeat(np.arange(len(p2)), lens)  # (point, heap) pairs, all at once
    within = np.linalg.norm(c2[js] - p2[owner], axis=1) < heaps.radius[js]
    return np.bincount(owner[within], minlength=len(p2)) > 0


def cover(heaps: Heaps, plant_points: np.ndarray, plant_radius: np.ndarray, up: np.ndarray, mpu: float,
          step_m: float = 0.1) -> tuple[float, float]:
    """(heap area m² (the union of the final footprints), share of it under a plant's footprint)."""
    from scipy.spatial import cKDTree

    from ruinkit_trees.sites import horizontal_frame

    a, b = horizontal_frame(up)
    c2 = np.stack([heaps.centre @ a, heaps.centre @ b], axis=1)
    lo, hi = (c2 - heaps.radius[:, None]).min(axis=0), (c2 + heaps.radius[:, None]).max(axis=0)
    step = max(step_m / mpu, np.sqrt(max(np.prod(hi - lo), 0.0) / 4e6))
    ga, gb = np.meshgrid(np.arange(lo[0], hi[0], step), np.arange(lo[1], hi[1], step), indexing="ij")
    q = np.stack([ga.ravel(), gb.ravel()], axis=1)
    on = np.zeros(len(q), bool)
    for c, r in zip(c2, heaps.radius):
        on |= np.einsum("ij,ij->i", q - c, q - c) < r * r
    q = q[on]
    area = float(len(q)) * (step * mpu) ** 2
    if not len(q) or not len(plant_points):
        return area, 0.0
    p2 = np.stack([plant_points @ a, plant_points @ b], axis=1)
    covered = np.zeros(len(q), bool)
    for i, near in enumerate(cKDTree(p2).query_ball_point(q, float(plant_radius.max()))):
        if near:
            covered[i] = bool((np.linalg.norm(p2[near] - q[i], axis=1) <= plant_radius[near]).any())
    return area, float(covered.mean())

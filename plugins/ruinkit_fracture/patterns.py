"""Break patterns by material: where the Voronoi sites go and how the cells are measured.

Real materials do not break into the same random cells. Each pattern is a rule for the sites
plus, where needed, a stretched distance (``volume.Voronoi(stretch=A)``: cells of the sites
mapped by A, mapped back, so they stay convex and still fill the part exactly):

* **courses** (brick, stone, plaster over masonry): every site's height is snapped to the
  middle of its course (courses of ``courseHeight`` metres, counted from world height 0, so
  all parts of a building share them) and distances along the up axis count ``COURSE_STRETCH``
  times. Sites of one course are at one height, so their bisectors are exactly vertical; sites
  of different courses are far apart in the stretched distance, so their bisector lies within
  a small fraction of a degree of the course plane (about 1 mm off it over a wall). Each
  neighbour keeps its own plane, so the fracture's contacts (cut-face labels) stay right; an
  exact shared course plane would hide which cells above a cell touch it.
  A cell is one course tall and its vertical joints
  do not line up with those of the course above: stepped cracks. Along a course the sites are
  blue noise (candidates thinned in the stretched distance), so joints are evenly spread. Cells are about
  ``fragmentSize`` long and deep, so there are ``fragmentSize / courseHeight`` times as many.
* **chunky** (concrete): blue-noise sites (candidates thinned to a spacing of 0.8 x the mean
  site distance) and cells ``CHUNKY_SIZE`` times the fragment size: compact, even blocks.
* **planks** (wood): distances along the grain (the part's longest principal axis) count
  1/``grainStretch``: cells ``grainStretch`` times longer along the grain than across, and
  ``PLANK_FACTOR`` times as many as uniform cells (splinters are thin).
* **shards** (glass): sites on 12-16 rays from a random point of the pane, in the pane's plane,
  on rings whose radii grow geometrically from ``SHARD_CORE`` x fragmentSize around a small
  crushed centre: radial wedges ``SHARD_ASPECT`` times longer than wide, finest at the impact.
  The count follows the pane's extent, not its (tiny) volume; ``minFragmentSize`` does not
  thin the sites, and merges shards by their area (a shard of area under
  (2 minFragmentSize)² joins a neighbour), not their volume.
* **uniform**: the sites fill the part uniformly (the method's own sampling), no stretch.

No USD here.
"""

from __future__ import annotations

import numpy as np

PATTERNS = ("uniform", "courses", "chunky", "planks", "shards")

#: the pattern of each surface class (ruinkit.materials); classes not listed break uniformly
BY_MATERIAL = {"brick": "courses", "stone": "courses", "plaster": "courses", "concrete": "chunky",
               "wood": "planks", "glass": "shards"}

COURSE_STRETCH = 200.0
CHUNKY_SIZE = 1.25
CHUNKY_SPACING = 0.8
SHARD_ASPECT = 4.0
SHARD_CORE = 0.25  # radius of the innermost ring, fraction of fragmentSize
PLANK_FACTOR = 2.0
SHARD_RAYS = (12, 17)  # rays per pane (high exclusive): on the town, glass is 82 % of what falls at 16-24


def for_material(surface: str | None) -> str:
    return BY_MATERIAL.get(surface or "", "uniform")


def count_factor(pattern: str, dim: int, size: float, course_height: float) -> float:
    """How many sites the pattern wants per site of the uniform rule (same fragmentSize)."""
    if pattern == "courses" and course_height > 0:
        return max(size / course_height, 1.0)
    if pattern == "chunky":
        return CHUNKY_SIZE ** -dim
    if pattern == "planks":
        return PLANK_FACTOR
    return 1.0


def axes(V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Principal axes of points V (rows: largest spread first) and their spreads (std)."""
    c = V - V.mean(axis=0)
    _, s, vt = np.linalg.svd(c, full_matrices=False)
    return vt, s / max(len(V) ** 0.5, 1.0)


def stretch(pattern: str, up: np.ndarray | None, grain: np.ndarray | None, grain_stretch: float):
    """The Voronoi distance stretch A of a pattern (None: ordinary distances)."""
    if pattern == "courses" and up is not None:
        return np.eye(3) + (COURSE_STRETCH - 1.0) * np.outer(up, up)
    if pattern == "planks" and grain is not None and grain_stretch > 0:
        return np.eye(3) + (1.0 / grain_stretch - 1.0) * np.outer(grain, grain)
    return None


def snap_courses(X: np.ndarray, up: np.ndarray, origin: float, height: float) -> np.ndarray:
    """Sites moved along ``up`` to the middle of their course (courses start at ``origin``)."""
    t = X @ up - origin
    mid = (np.floor(t / height) + 0.5) * height
    return X + np.outer(mid - t, up)


def spans_courses(V: np.ndarray, up: np.ndarray, height: float) -> bool:
    """A part lower than 1.5 courses has no courses to break along."""
    h = V @ up
    return height > 0 and float(h.max() - h.min()) >= 1.5 * height


def blue_noise(X: np.ndarray, n: int, spacing: float) -> np.ndarray:
    """At most n of the candidate points X, none closer than ``spacing`` to an earlier one."""
    from scipy.spatial import cKDTree

    if len(X) < 2 or spacing <= 0:
        return X[:n]
    pairs = cKDTree(X).query_pairs(spacing, output_type="ndarray")
    drop = np.zeros(len(X), bool)
    if len(pairs):
        pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
        nb = [[] for _ in range(len(X))]
        for a, b in pairs.tolist():
            nb[a].append(b)
        for a in range(len(X)):
            if not drop[a]:
                drop[nb[a]] = True
    return X[~drop][:n]


def shards(V: np.ndarray, size: float, budget: int, rng: np.random.Generator) -> np.ndarray:
    """Radial shard sites for a pane made of the points V (see the module docstring).

    Sites sit on rings of geometric radii r0 q^j around the impact, one per ray on each ring;
    a cell then spans r (q - 1/q) / 2 radially and r dtheta across, so q is chosen for
    cells ``SHARD_ASPECT`` times longer than wide at every radius."""
    vt, _ = axes(V)
    u, v = vt[0], vt[1]
    centre = V.mean(axis=0)
    q2 = (V - centre) @ np.stack([u, v], axis=1)
    lo, hi = q2.min(axis=0), q2.max(axis=0)
    hit = lo + (0.25 + 0.5 * rng.random(2)) * (hi - lo)
    radius = float(np.linalg.norm(np.maximum(np.abs(lo - hit), np.abs(hi - hit))))
    rays = int(rng.integers(SHARD_RAYS[0], SHARD_RAYS[1]))
    dtheta = 2 * np.pi / rays
    c = 2 * SHARD_ASPECT * dtheta
    q = (c + (c * c + 4) ** 0.5) / 2
    r0 = SHARD_CORE * size
    rings = max(int(np.ceil(np.log(max(radius / r0, 1.0)) / np.log(q))) + 1, 1)
    j = np.arange(rings)
    r = r0 * q ** j[None, :] * (1 + 0.2 * (rng.random((rays, rings)) - 0.5))
    a = (np.arange(rays)[:, None] + 0.3 * (rng.random((rays, rings)) - 0.5)) * dtheta + rng.random() * dtheta
    # a site at the impact itself: the crushed centre (no wedge tips thinner than a finger)
    P2 = np.vstack([hit[None], hit + np.stack([r * np.cos(a), r * np.sin(a)], axis=-1).reshape(-1, 2)])
    # sites just outside the pane still shape the wedges at its edge; farther ones do nothing
    pad = 0.5 * r0 * q ** (rings - 1)
    P2 = P2[(P2 >= lo - pad).all(axis=1) & (P2 <= hi + pad).all(axis=1)][:budget]
    return centre + P2[:, :1] * u + P2[:, 1:] * v

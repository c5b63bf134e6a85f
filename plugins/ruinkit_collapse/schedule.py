"""The degradation schedule of one building, reproducible from its seed.

Rules (documented in docs/collapse.md):

- The building starts to fail at its **onset** year: ``ruin:destructible:onset`` when authored
  (>= 0), else drawn uniformly in ``[onsetFrom, onsetTo] x years``.
- Every **small** part (doors, windows, glass: discovery's category) is blown out whole at a
  year drawn in ``[onset, onset + smallYears]``, thrown outwards at ``smallSpeed``.
- Every **large** part suffers ``events`` partial failures at years drawn between
  ``onset + smallYears / 2`` and ``lastYear x years`` (capped so that a fall of
  ``maxFallSeconds`` still ends within the timeline). Each failure is a blast (point,
  radius, strength): the point is a still-standing fragment of that part, the radius takes
  about ``destruction / events`` of the part's fragments; a part stops failing once
  ``destruction`` of it is gone (blasts and what fell with them).
- **Explicit explosions** (the ``explosions`` parameter, and ``ruin:destructible:impactPoint``
  with ``impactRadius`` > 0 on a building or part, at the onset year) are added as given.

Events are sorted by (year, order of creation): the same seed gives the same events.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Event:
    """One failure. ``fragments`` set: exactly those go (small parts); else the blast sphere."""

    year: float
    kind: str  # "small", "blast", "explosion"
    point: np.ndarray | None = None
    radius: float = 0.0
    strength: float = 0.0  # peak throw speed, m/s, at the blast point
    part: int = -1
    fragments: np.ndarray | None = None
    order: int = 0
    extra: dict = field(default_factory=dict)


def check_explosions(value) -> str | None:
    """Param.check for the ``explosions`` list: a message naming the first bad entry, or None."""
    for i, item in enumerate(value):
        if not isinstance(item, dict):
            return f"explosion {i} must be a table with point, radius, strength and year, not {item!r}"
        unknown = set(item) - {"point", "radius", "strength", "year"}
        if unknown:
            return f"explosion {i} has unknown key(s) {', '.join(sorted(unknown))}; it takes point, radius, strength, year"
        missing = {"point", "radius", "year"} - set(item)
        if missing:
            return f"explosion {i} is missing {', '.join(sorted(missing))}"
        try:
            p = np.asarray(item["point"], float)
            r, y = float(item["radius"]), float(item["year"])
            s = float(item.get("strength", 5.0))
        except (TypeError, ValueError):
            return f"explosion {i}: point must be three numbers and radius, strength, year numbers"
        if p.shape != (3,) or not np.isfinite(p).all():
            return f"explosion {i}: point must be three finite numbers x, y, z"
        if not (np.isfinite(r) and r > 0):
            return f"explosion {i}: radius must be a positive number"
        if not (np.isfinite(s) and s >= 0):
            return f"explosion {i}: strength must be a number >= 0 (peak throw speed in m/s)"
        if not (np.isfinite(y) and y >= 0):
            return f"explosion {i}: year must be a number >= 0"
    return None


def draw_onset(rng: np.random.Generator, authored: float, years: float, lo: float, hi: float) -> float:
    """The building's onset year: the authored one (>= 0), else drawn in [lo, hi] x years."""
    if authored is not None and authored >= 0:
        return float(min(authored, years))
    a, b = sorted((lo, hi))
    return float(rng.uniform(a, b) * years)


def plan(rng: np.random.Generator, onset: float, years: float, small_parts: list[int], large_parts: list[int],
         part_members: list[np.ndarray], *, small_years: float, small_speed: float, events: int,
         last_year: float, explosions=()) -> list[Event]:
    """Events of one building; blast points and radii of large-part events are picked later
    (:func:`resolve_blast`), from what still stands when they happen."""
    out: list[Event] = []
    end = min(years, max(onset, last_year * years))
    for p in small_parts:
        y = min(end, onset + rng.uniform(0.0, small_years))
        out.append(Event(y, "small", strength=small_speed, part=p, fragments=part_members[p]))
    start = min(end, onset + small_years / 2)
    for p in large_parts:
        ys = np.sort(rng.uniform(start, end, size=events)) if events > 0 else []
        for y in ys:
            out.append(Event(float(y), "blast", part=p))
    for item in explosions:
        out.append(Event(float(item["year"]), "explosion", point=np.asarray(item["point"], float),
                         radius=float(item["radius"]), strength=float(item.get("strength", 5.0))))
    for i, e in enumerate(out):
        e.order = i
    out.sort(key=lambda e: (e.year, e.order))
    return out


def resolve_blast(rng: np.random.Generator, event: Event, centres: np.ndarray, members: np.ndarray,
                  standing: np.ndarray, gone_fraction: float, destruction: float, events: int,
                  strength: float) -> bool:
    """Pick the point and radius of a large-part blast; False when the part is done."""
    alive = members[standing[members]]
    if len(alive) == 0 or gone_fraction >= destruction:
        return False
    centre = centres[alive[rng.integers(len(alive))]]
    take = max(1, int(np.ceil(destruction / max(events, 1) * len(members))))
    # the sphere takes about ``take`` standing fragments of any part (parts interleave: walls,
    # floors, trims), so the blast removes what was meant, not a multiple of it
    dist = np.sort(np.linalg.norm(centres[standing] - centre, axis=1))
    event.point = centre
    event.radius = float(dist[min(take, len(dist)) - 1]) * 1.0001 + 1e-9
    event.strength = strength * float(rng.uniform(0.6, 1.2))
    return True

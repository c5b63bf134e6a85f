"""The degradation schedule of one building, reproducible from its seed.

Rules (documented in docs/collapse.md):

- The building starts to fail at its **onset** year: ``ruin:destructible:onset`` when authored
  (>= 0), else drawn uniformly in ``[onsetFrom, onsetTo] x years``.
- Every **small** part (doors, windows, glass: discovery's category) is blown out whole at a
  year drawn in ``[onset, onset + smallYears]``, thrown outwards at ``smallSpeed``.
- **Large** parts age (decay.py): roofs and floors give way whole, walls crumble from the top.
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
    kind: str  # "small", "explosion", "release" (a roof/floor gives way), "crumble"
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


def plan(rng: np.random.Generator, onset: float, years: float, small_parts: list[int],
         part_members: list[np.ndarray], *, small_years: float, small_speed: float, last_year: float,
         explosions=()) -> list[Event]:
    """Small-part and explosion events of one building (decay events come from decay.py)."""
    out: list[Event] = []
    end = min(years, max(onset, last_year * years))
    for p in small_parts:
        y = min(end, onset + rng.uniform(0.0, small_years))
        out.append(Event(y, "small", strength=small_speed, part=p, fragments=part_members[p]))
    for item in explosions:
        out.append(Event(float(item["year"]), "explosion", point=np.asarray(item["point"], float),
                         radius=float(item["radius"]), strength=float(item.get("strength", 5.0))))
    for i, e in enumerate(out):
        e.order = i
    out.sort(key=lambda e: (e.year, e.order))
    return out

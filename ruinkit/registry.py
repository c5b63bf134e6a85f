"""Discovery of processors through the ``ruinkit.processors`` entry-point group.

ruinkit's own processors register exactly like third-party ones, in pyproject.toml. A broken
plugin is reported by name and skipped; it never stops the others.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from typing import Iterable, Mapping

from ruinkit.errors import RuinkitError
from ruinkit.processor import Processor

GROUP = "ruinkit.processors"


@dataclass(frozen=True)
class BrokenPlugin:
    name: str
    distribution: str
    value: str
    problem: str

    def __str__(self) -> str:
        return f"processor plugin {self.name!r} ({self.value}, from {self.distribution}) is broken: {self.problem}"


def _load(ep: EntryPoint) -> type[Processor]:
    obj = ep.load()
    if not (isinstance(obj, type) and issubclass(obj, Processor)):
        raise TypeError(f"{ep.value} is not a ruinkit.Processor subclass")
    if obj.name != ep.name:
        raise TypeError(f"its class says name={obj.name!r} but the entry point is {ep.name!r}")
    return obj


def discover(eps: Iterable[EntryPoint] | None = None) -> tuple[dict[str, type[Processor]], list[BrokenPlugin]]:
    """Load every processor; return (name -> class, broken plugins)."""
    if eps is None:
        eps = entry_points(group=GROUP)
    found: dict[str, type[Processor]] = {}
    broken: list[BrokenPlugin] = []
    for ep in sorted(eps, key=lambda e: e.name):
        dist = getattr(getattr(ep, "dist", None), "name", None) or "unknown distribution"
        try:
            cls = _load(ep)
        except Exception as exc:  # a plugin may fail in any way; report it, keep the others
            broken.append(BrokenPlugin(ep.name, dist, ep.value, f"{type(exc).__name__}: {exc}"))
            continue
        if ep.name in found:
            broken.append(BrokenPlugin(ep.name, dist, ep.value, "another plugin already has this name"))
            continue
        found[ep.name] = cls
    return found, broken


def available(warn: bool = True) -> dict[str, type[Processor]]:
    """The installed processors, warning about broken ones."""
    found, broken = discover()
    if warn:
        for b in broken:
            warnings.warn(str(b), RuntimeWarning, stacklevel=2)
    return found


def order(processors: Mapping[str, type[Processor]], selected: Iterable[str]) -> list[str]:
    """Selected names in dependency order (``requires`` and ``after``), ties by name.

    Raises RuinkitError on an unknown name, a missing requirement or a cycle.
    """
    selected = list(dict.fromkeys(selected))
    for name in selected:
        if name not in processors:
            raise RuinkitError(f"unknown processor {name!r}; known: " + ", ".join(sorted(processors)))
    chosen = set(selected)
    deps = {}
    for name in chosen:
        cls = processors[name]
        deps[name] = {d for d in (*cls.requires, *cls.after) if d in chosen}
    result: list[str] = []
    ready = sorted(n for n in chosen if not deps[n])
    remaining = {n: set(d) for n, d in deps.items() if d}
    while ready:
        name = ready.pop(0)
        result.append(name)
        for other in sorted(remaining):
            remaining[other].discard(name)
            if not remaining[other]:
                del remaining[other]
                ready.append(other)
        ready.sort()
    if remaining:
        raise RuinkitError("processor dependency cycle among: " + ", ".join(sorted(remaining)))
    return result

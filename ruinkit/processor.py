"""The processor contract: the one file a plugin author reads.

A processor is one step of the ruin (fracture, collapse, ivy, ...). It declares a name, a
version, the processors it must run after, and typed parameters; ``run`` gets a
:class:`Context` whose stage composes the base scene with the layers of the processors
before it, and whose edit target is this processor's own layer. A processor writes only to
``ctx.layer``.

A whole plugin, in a package of its own::

    # my_dust/__init__.py
    from pxr import Sdf
    from ruinkit import Param, Processor

    class DustProcessor(Processor):
        '''Greys every building a little more each year.'''

        name = "dust"
        version = "1.0"
        requires = ("fracture",)      # must run after fracture, and needs its layer
        params = (
            Param("amount", float, 0.5, "Grey reached at the last year.", min=0, max=1),
        )

        def run(self, ctx):
            amount = ctx.params["amount"]
            with Sdf.ChangeBlock():
                for building in ctx.scene.buildings:
                    spec = Sdf.CreatePrimInLayer(ctx.layer, building.path)
                    ...  # Sdf-level writes only

    # pyproject.toml
    [project.entry-points."ruinkit.processors"]
    dust = "my_dust:DustProcessor"

Work that is independent per building goes through ``ctx.map(func, tasks, keys=paths)``:
``func`` is a module-level function of plain (picklable) data that never touches USD, so the
pipeline can run it in a local process pool (``--jobs N``) or on a Dask cluster
(``--executor dask``), one unit of work per block of ``keys``, and results come back in task
order so the layer stays deterministic. A block that keeps failing comes back as ``None``
results: skip them, leaving those buildings intact. Seed per-task randomness with
``ctx.seed_for(key)`` (key: usually a prim path), never from shared state.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, ClassVar, Iterable, Mapping, Sequence

import numpy as np

from ruinkit.errors import ParameterError

if TYPE_CHECKING:  # pragma: no cover
    from pathlib import Path

    from pxr import Sdf, Usd

    from ruinkit.blocks import Block, Blocks, SiteShare
    from ruinkit.progress import Progress
    from ruinkit.scene import SceneInfo
    from ruinkit.timeline import Timeline


class Vec3(tuple):
    """Parameter type of a 3-vector (written ``x,y,z`` on the command line)."""


_TYPE_NAMES = {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
               Vec3: "three numbers x,y,z", list: "a list (JSON/TOML)"}


@dataclass(frozen=True)
class Param:
    """A typed processor parameter with its default, range and documentation.

    ``schema_attr`` names the ``ruin:`` attribute that overrides it per prim (the nearest
    authored value on the prim or its ancestors wins over global settings).
    ``check`` validates composite values (``list``), returning an error message or None.
    """

    name: str
    type: type
    default: Any
    doc: str
    min: float | None = None
    max: float | None = None
    choices: tuple | None = None
    schema_attr: str | None = None
    check: Callable[[Any], str | None] | None = None

    def accepts(self) -> str:
        """What values are accepted, in words, for error messages and listings."""
        words = _TYPE_NAMES.get(self.type, self.type.__name__)
        if self.choices:
            words = "one of " + ", ".join(map(str, self.choices))
        if self.min is not None and self.max is not None:
            words += f" in [{self.min}, {self.max}]"
        elif self.min is not None:
            words += f" >= {self.min}"
        elif self.max is not None:
            words += f" <= {self.max}"
        return words

    def coerce(self, value: Any, where: str) -> Any:
        """Convert ``value`` (a string from --set, a TOML value, a USD value) and validate it."""
        label = f"{where}: {value!r} is not valid; it accepts {self.accepts()}"
        try:
            value = _convert(self.type, value)
        except (TypeError, ValueError, OverflowError, RecursionError):
            raise ParameterError(label) from None
        if self.choices and value not in self.choices:
            raise ParameterError(label)
        if self.type in (int, float):
            if not np.isfinite(value) or (self.min is not None and value < self.min) or (
                self.max is not None and value > self.max
            ):
                raise ParameterError(label)
        if self.check is not None:
            try:
                problem = self.check(value)
            except (TypeError, ValueError, KeyError, IndexError, OverflowError, RecursionError):
                raise ParameterError(label) from None
            if problem:
                raise ParameterError(f"{where}: {problem}")
        return value


#: Deepest nesting a list parameter may have (a deep JSON list is a mistake, not data).
MAX_LIST_NESTING = 16


def _nesting(value: Any, depth: int = 1) -> int:
    if depth > MAX_LIST_NESTING:
        return depth
    inner = [_nesting(v, depth + 1) for v in value if isinstance(v, (list, tuple, dict))] if isinstance(
        value, (list, tuple)) else [_nesting(v, depth + 1) for v in value.values() if isinstance(v, (list, tuple, dict))]
    return max(inner, default=depth)


def _convert(kind: type, value: Any) -> Any:
    if kind is bool:
        if isinstance(value, (bool, np.bool_)):
            return bool(value)
        text = str(value).strip().lower()
        if text in ("1", "true", "yes", "on"):
            return True
        if text in ("0", "false", "no", "off"):
            return False
        raise ValueError(value)
    if kind is int:
        if isinstance(value, bool):
            raise TypeError(value)
        if isinstance(value, (float, np.floating)) and not float(value).is_integer():
            raise ValueError(value)
        return int(str(value).strip()) if isinstance(value, str) else int(value)
    if kind is float:
        if isinstance(value, bool):
            raise TypeError(value)
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise TypeError(value)
        return value
    if kind is Vec3:
        if isinstance(value, str):
            value = value.replace("(", "").replace(")", "").split(",")
        items = [float(v) for v in value]
        if len(items) != 3 or not all(np.isfinite(items)):
            raise ValueError(value)
        return Vec3(items)
    if kind is list:
        if isinstance(value, str):
            import json

            value = json.loads(value)
        if not isinstance(value, (list, tuple)) or _nesting(value) > MAX_LIST_NESTING:
            raise TypeError(value)
        return list(value)
    raise TypeError(f"unsupported parameter type {kind}")


class Processor:
    """Base class of every processor. Subclass it, set the class attributes, write ``run``."""

    #: Unique name, used on the command line (``--only fracture``) and for the layer file.
    name: ClassVar[str] = ""
    #: Version of the processor's output; recorded in its layer.
    version: ClassVar[str] = "0"
    #: Processors that must run before this one and whose layers it reads.
    requires: ClassVar[tuple[str, ...]] = ()
    #: Processors that, when present, run before this one (ordering only).
    after: ClassVar[tuple[str, ...]] = ()
    #: Typed parameters with defaults.
    params: ClassVar[tuple[Param, ...]] = ()
    #: One line shown by ``ruinkit processors``; defaults to the first docstring line.
    summary: ClassVar[str] = ""
    #: ``"scene"``: ``run`` sees the whole scene at once. ``"block"``: ``run`` authors only under
    #: ``ctx.scene.buildings`` and on its share of the site (:meth:`Context.owns_site`), and reads
    #: only them, the ground and what is near them, so the core may run it once per block on a
    #: worker that reads just that block and writes its shards (:mod:`ruinkit.block_runs`; only
    #: with shards, and only for processors at the head of the run).
    scope: ClassVar[str] = "scene"

    @classmethod
    def scope_for(cls, params: Mapping[str, Any]) -> str:
        """The scope of a run with these (resolved) parameters: ``scope`` unless some setting
        reaches past the block (moss on the site-wide ground, say)."""
        return cls.scope

    def run(self, ctx: "Context") -> None:  # pragma: no cover - abstract
        """Write this processor's contribution into ``ctx.layer``."""
        raise NotImplementedError

    def describe(self, ctx: "Context") -> list[str]:
        """What ``run`` would do, for ``ruinkit apply --dry-run``; one line per item."""
        return [f"{len(ctx.scene.buildings)} building(s)"]

    @classmethod
    def param(cls, name: str) -> Param:
        for p in cls.params:
            if p.name == name:
                return p
        raise KeyError(name)

    @classmethod
    def one_line(cls) -> str:
        if cls.summary:
            return cls.summary
        doc = (cls.__doc__ or "").strip()
        return doc.splitlines()[0] if doc else ""


@dataclass
class Context:
    """Everything a processor's ``run`` gets. Read the composed ``stage``; write ``layer``."""

    processor: Processor
    stage: "Usd.Stage"
    layer: "Sdf.Layer"
    params: Mapping[str, Any]
    seed: int
    timeline: "Timeline"
    scene: "SceneInfo"
    progress: "Progress"
    mapper: Callable[[Callable, Sequence], list] = dataclasses.field(repr=False, default=None)
    #: Folder for side files such as baked textures: write them under it and reference them
    #: from the layer by paths relative to it, as if the layer were ``output_dir/<name>.usdc``.
    #: It is a staging folder: its files move beside the layer (``OUT_layers/``) only when the
    #: whole run succeeds, so a failed run leaves the previous outputs whole. None in a dry run.
    output_dir: "Path | None" = None
    #: The folder the layer itself will be written to (``OUT_layers/``): make paths to files
    #: outside ``output_dir`` (the base scene's textures) relative to this one. None in a dry run.
    layer_dir: "Path | None" = None
    #: The scene's blocks (:mod:`ruinkit.blocks`): groups of buildings whose ruin can touch,
    #: the units of work of ``map``. ``ctx.blocks.of(path)`` finds a prim's block.
    blocks: "Blocks | None" = None
    #: One dict for the whole run, shared by every processor's context: caches of reads that
    #: several processors need (:func:`ruinkit.standing.of` keeps the standing geometry here).
    shared: dict = dataclasses.field(default_factory=dict, repr=False)
    #: In a block job (:mod:`ruinkit.block_runs`): the prims its stage holds for it, the block's
    #: buildings, the ground and the trees, vegetation and props near it (what
    #: :func:`ruinkit.standing.of` reads). None: the whole scene.
    world: "tuple[str, ...] | None" = None
    #: In a block job: the part of the site it owns (:class:`ruinkit.blocks.SiteShare`), for
    #: :meth:`owns_site`. None: a whole run, which owns the whole site.
    site: "SiteShare | None" = dataclasses.field(default=None, repr=False)
    #: In a block job: the buildings of the blocks whose footprints overlap this one's; what
    #: lies under them is theirs, wherever it stands.
    foreign: "tuple[str, ...]" = ()

    def seed_for(self, key: str) -> int:
        """A 63-bit seed from the global seed, this processor's name and ``key`` (a prim path):
        adding or removing other buildings never changes this one's randomness."""
        from ruinkit.rng import derive_seed

        return derive_seed(self.seed, self.processor.name, key)

    def rng(self, key: str) -> np.random.Generator:
        """A deterministic random generator for ``key`` (see :meth:`seed_for`)."""
        return np.random.default_rng(self.seed_for(key))

    @property
    def block(self) -> "Block | None":
        """In a block job, its block (name its side files after it: every block job writes into
        the same folder); None in a whole run."""
        return self.blocks.blocks[0] if self.world is not None and self.blocks is not None else None

    def owns_site(self, points) -> np.ndarray:
        """``(m,)`` bool: site-level content at each world point (outside every building: a
        plant rooted in a square, new vegetation on a street) is this run's to author. Always in
        a whole run; in a block job only in the tiles of the site nearest to its block, so that
        exactly one block writes it (:class:`ruinkit.blocks.SiteShare`)."""
        pts = np.asarray(points, np.float64).reshape(-1, 3)
        if self.site is None:
            return np.ones(len(pts), bool)
        return self.site.contains(pts)

    def param_for(self, prim: "Usd.Prim", name: str) -> Any:
        """Parameter ``name`` for ``prim``: the nearest authored schema attribute on the prim
        or its ancestors, else the global value."""
        from ruinkit.params import resolve_for_prim

        return resolve_for_prim(self.processor, prim, name, self.params)

    def map(self, func: Callable, tasks: Iterable, keys: Iterable[str] | None = None) -> list:
        """``[func(t) for t in tasks]``, possibly on other processes or machines; results in
        task order.

        ``keys`` (one prim path per task: its building, or a part of it) let the tasks of one
        block run together as one unit of work. A unit that keeps failing after its retries
        gives ``None`` for each of its tasks: leave what those tasks stand for untouched (the
        run completes, reports the unit and exits non-zero).
        """
        tasks = list(tasks)
        if self.mapper is None:
            return [func(t) for t in tasks]
        return self.mapper(func, tasks, keys=None if keys is None else list(keys), progress=self.progress)

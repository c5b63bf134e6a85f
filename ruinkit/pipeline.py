"""``apply``: run processors over a base scene, each into its own layer, and write the ruin.

The composition, strongest first::

    OUT.usda (root: timing, up axis, units, default prim; no prims of its own)
      OUT_layers/trees.usdc
      OUT_layers/moss.usdc
      OUT_layers/ivy.usdc
      OUT_layers/collapse.usdc
      OUT_layers/collapse.physics.usdc
      OUT_layers/fracture.usdc
      ../scene.usda        (the base, opened read-only, never written)

Each processor runs with its own layer as the edit target, on a stage that composes the base
with the layers of the processors before it. Everything is computed in memory and written into
a new, hidden layers folder beside the output; the switch from the old ruin to the new one is
one rename of the root (see :func:`_commit`), so a run killed at any moment leaves the old ruin
or the new one whole, never a mix. Nothing the base scene uses is ever written.
"""

from __future__ import annotations

import errno
import json
import math
import os
import secrets
import shutil
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

from pxr import Sdf, Tf, Usd, UsdGeom

import ruinkit
from ruinkit import layers as L
from ruinkit import params as P
from ruinkit import blocks as B
from ruinkit import registry
from ruinkit import shards as S
from ruinkit import standing
from ruinkit.asset_info import mark_new_prims
from ruinkit.constant_samples import fold_constant_samples
from ruinkit.errors import RuinkitError
from ruinkit.executors import Mapper, UnitRecord, make_executor
from ruinkit.finite import first_non_finite
from ruinkit.processor import Context, Processor
from ruinkit.progress import Progress, ProgressCallback
from ruinkit.discovery.split import discover_split
from ruinkit.scene import SceneInfo
from ruinkit.timeline import Timeline
from ruinkit.tokens import LAYER_DATA_KEY

OUT_SUFFIXES = (".usda", ".usd", ".usdc")
LAYER_FORMATS = ("usdc", "usda")

#: Limits on the input (docs/limits.md); beyond them ``apply`` refuses with a message.
MAX_BUILDING_SIZE_M = 5_000.0   # largest extent of one building
MAX_MESH_FACES = 2_000_000      # faces of any one mesh
MAX_PART_FACES = 50_000         # faces of one building part when fracture runs (its memory grows
                                # faster than linearly: 20k faces 0.5 GB, 50k 1.2 GB, 200k > 7.7 GB)
MAX_SEED = 2**63 - 1


@dataclass
class StepRecord:
    processor: str
    files: list[str]
    seconds: float = 0.0
    peak_rss_mb: float = 0.0
    kept: bool = False  # True when an earlier run's layer was kept (--only/--skip)
    units: list[UnitRecord] = field(default_factory=list)  # ctx.map's units of work
    map_seconds: float = 0.0  # of ``seconds``, the wall time spent waiting on ctx.map
    cpu_seconds: float = 0.0  # CPU time (user + system) of this process during the step (not ctx.map's workers)
    folded: int = 0  # attributes whose never-changing samples became a default
    shards: list[str] = field(default_factory=list)  # shard files (relative to the output's folder)
    #: of ``seconds``, the core's shared reads this step made first (the standing geometry,
    #: ruinkit.standing): later processors reuse them, so they are not this processor's own work
    shared_seconds: float = 0.0
    in_blocks: bool = False  # run per block on the workers, its shards written by them (ruinkit.block_runs)


@dataclass
class RunResult:
    out: Path | None
    steps: list[StepRecord] = field(default_factory=list)
    scene: SceneInfo | None = None
    plan: list[str] = field(default_factory=list)  # dry-run lines
    seconds: float = 0.0
    notes: list[str] = field(default_factory=list)  # what ruinkit changed of the request, and why
    blocks: B.Blocks | None = None
    executor: dict = field(default_factory=dict)
    shards: str = "none"  # "block": per-building content in per-block payload shards
    leaks: list[str] = field(default_factory=list)  # relationships leaving their building, kept local
    shard_seconds: float = 0.0  # the split of the layers into shards
    block_runs: dict = field(default_factory=dict)  # processors run per block on the workers (ruinkit.block_runs)

    @property
    def failed(self) -> list[UnitRecord]:
        """Units of work given up after their retries: what they stand for was left intact."""
        return [u for s in self.steps for u in s.units if u.error is not None]

    @property
    def layer_files(self) -> list[Path]:
        base = self.out.parent if self.out else Path(".")
        return [base / f for s in self.steps for f in s.files]


def layers_dir(out: Path) -> Path:
    """Folder beside ``out`` holding the processor layers: ``town.ruin.usda`` -> ``town.ruin_layers``."""
    return out.parent / f"{out.stem}_layers"


def run_record_path(out: Path) -> Path:
    return out.parent / f"{out.stem}.run.json"


def _layer_file(out: Path, processor: str, extra: str | None, fmt: str) -> Path:
    name = processor if extra is None else f"{processor}.{extra}"
    return layers_dir(out) / f"{name}.{fmt}"


def open_base(scene: str | Path, *, contain: bool = False) -> Sdf.Layer:
    """Open the base scene's root layer, with one clear error when that is impossible.

    ``contain=True`` first opens the composed scene in a child process with time and memory
    limits (:mod:`ruinkit.contain`): for files from others, whose parsing may crash.
    """
    path = Path(scene)
    if not path.exists():
        raise RuinkitError(f"scene not found: {path}")
    if path.is_dir():
        raise RuinkitError(f"scene is a folder, not a USD file: {path}")
    if not os.access(path, os.R_OK):
        raise RuinkitError(f"cannot read {path}: permission denied")
    if contain:
        from ruinkit.contain import probe

        probe(path)
    try:
        layer = Sdf.Layer.FindOrOpen(str(path.resolve()))
    except Tf.ErrorException as exc:
        raise RuinkitError(f"{path} is not a readable USD file ({tf_message(exc)})") from None
    if layer is None:
        raise RuinkitError(f"{path} is not a readable USD file")
    return layer


def tf_message(exc: Exception) -> str:
    """The human part of a Tf.ErrorException ("Error in 'pxr::...' at line N in file F : 'msg'"),
    preferring the error that names a location (``file.usda:4:1: ...``)."""
    import re

    messages = []
    for part in re.split(r"\n\s*Error in ", "\n" + str(exc)):
        part = part.strip()
        if not part:
            continue
        if " : '" in part:
            part = part.split(" : '", 1)[1]
        messages.append(part.strip().rstrip("'").strip())
    located = [m for m in messages if re.match(r"^\S+:\d+:\d+: ", m)]
    text = (located or messages or ["unknown error"])[0]
    text = re.sub(r"parse error matching .*?(?= at '|$)", "syntax error", text)  # PEGTL rule names
    return re.sub(r"pxrInternal_v\w+?__pxrReserved__::", "", text)


def _check_stage(stage: Usd.Stage, path) -> None:
    """Refuse scenes no processor can work on, before any work."""
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    if not (math.isfinite(mpu) and mpu > 0):
        raise RuinkitError(f"{path}: metersPerUnit is {mpu!r}; it must be a positive number (1 = metres, 0.01 = cm)")
    if UsdGeom.GetStageUpAxis(stage) not in ("Y", "Z"):
        raise RuinkitError(f"{path}: upAxis must be Y or Z")
    for prim in stage.Traverse(Usd.TraverseInstanceProxies()):
        if prim.IsA(UsdGeom.Mesh):
            return
    raise RuinkitError(f"{path} has no meshes: nothing to ruin")


def _check_geometry(stage: Usd.Stage, info: SceneInfo, fracturing: bool = True) -> None:
    """Every mesh the processors read has finite points and transforms and a bounded size.

    A NaN in an unused point or a transform, a 2^40 points count or a building a million km
    wide cannot give a ruin; say which prim it is instead of failing deep in a processor.
    """
    from ruinkit.scene import visible_meshes

    xf = UsdGeom.XformCache(Usd.TimeCode.Default())
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    building_of = {p.path: b.path for b in info.buildings for p in b.parts}
    for prim in visible_meshes(stage.GetPseudoRoot()):
        try:
            _check_mesh(prim, xf, mpu, building_of.get(str(prim.GetPath())), fracturing)
        except Tf.ErrorException as exc:
            raise RuinkitError(f"{prim.GetPath()}: USD cannot read it ({tf_message(exc)}); the file is malformed") \
                from None
    for b in info.buildings:
        p = stage.GetPrimAtPath(b.path).GetParent()
        while p and not p.IsPseudoRoot():
            if p.IsA(UsdGeom.PointInstancer):
                raise RuinkitError(f"{b.path} is a prototype of the PointInstancer {p.GetPath()}: every instance would "
                                   "fall the same way; make the instances prims of their own, or --exclude it")
            p = p.GetParent()


def _check_mesh(prim: Usd.Prim, xf: UsdGeom.XformCache, mpu: float, building: str | None,
                fracturing: bool) -> None:
    import numpy as np

    path = str(prim.GetPath())
    hint = "fix the mesh, or leave it out with --exclude"
    mesh = UsdGeom.Mesh(prim)
    world = np.array(xf.GetLocalToWorldTransform(prim), dtype=np.float64)
    if not np.all(np.isfinite(world)):
        raise RuinkitError(f"{path}: its transform is not finite (NaN or inf); {hint}")
    counts = mesh.GetFaceVertexCountsAttr().Get()
    if counts is not None and len(counts) > MAX_MESH_FACES:
        raise RuinkitError(f"{path} has {len(counts):,} faces; ruinkit takes at most {MAX_MESH_FACES:,} per mesh "
                           "(docs/limits.md): decimate it, or --exclude it")
    if counts is not None and building is not None and fracturing and len(counts) > MAX_PART_FACES:
        raise RuinkitError(f"{path} (in building {building}) has {len(counts):,} faces; fracture takes at most "
                           f"{MAX_PART_FACES:,} per part (docs/limits.md): decimate it, --exclude the building, "
                           "or --skip fracture")
    points = mesh.GetPointsAttr().Get()
    if points is None or len(points) == 0:
        return
    pts = np.asarray(points, dtype=np.float64)
    if not np.all(np.isfinite(pts)):
        bad = int(np.flatnonzero(~np.isfinite(pts).all(axis=1))[0])
        raise RuinkitError(f"{path}: point {bad} is not finite (NaN or inf); {hint}")
    if building is not None:
        world_pts = pts @ world[:3, :3] + world[3, :3]
        size = float(np.max(world_pts.max(axis=0) - world_pts.min(axis=0))) * mpu
        if not np.isfinite(size) or size > MAX_BUILDING_SIZE_M:
            raise RuinkitError(f"{path} (in building {building}) is {size:.3g} m across; ruinkit takes "
                               f"buildings up to {MAX_BUILDING_SIZE_M:g} m (docs/limits.md): check metersPerUnit "
                               "and the model's scale, or --exclude it")


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, float)) or (
            isinstance(seed, float) and not (math.isfinite(seed) and seed.is_integer())):
        raise RuinkitError(f"the seed must be an integer, not {seed!r}")
    seed = int(seed)
    if abs(seed) > MAX_SEED:
        raise RuinkitError(f"the seed must be an integer of at most 63 bits (|seed| <= {MAX_SEED}), not {seed}")
    return seed


def _base_files(scene: Path) -> set[Path]:
    """Every file the base scene uses (layers, references, payloads, textures), resolved."""
    from pxr import UsdUtils

    try:
        layers, assets, _ = UsdUtils.ComputeAllDependencies(str(scene))
    except Tf.ErrorException as exc:
        raise RuinkitError(f"{scene}: cannot list the files it uses ({tf_message(exc)})") from None
    files = {Path(scene).resolve()}
    for lyr in layers:
        if lyr.realPath:
            files.add(Path(lyr.realPath).resolve())
    for a in assets:
        files.add(Path(a).resolve())
    return files


def _check_output(out: Path, base_files: set[Path]) -> None:
    """Nothing the base uses may be written: not the root, the run record, or the layers folder."""
    written = {out.resolve(), run_record_path(out).resolve()}
    folder = layers_dir(out).resolve()
    for f in sorted(base_files):
        if f in written:
            raise RuinkitError(f"the output would overwrite {f}, which the base scene uses; choose another output path")
        if f == folder or folder in f.parents:
            raise RuinkitError(f"the output's layers folder {folder} holds {f}, which the base scene uses; "
                               "choose another output path")


def _peak_rss_reset() -> None:
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass


def _peak_rss_mb() -> float:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class _ProcessorContext(Context):
    """Context with the extra-layer hook; built by the pipeline only."""

    def __init__(self, *args, extra_layers: dict, make_layer: Callable, **kwargs):
        super().__init__(*args, **kwargs)
        self._extra_layers = extra_layers
        self._make_layer = make_layer

    def sublayer(self, name: str) -> Sdf.Layer:
        """A second layer of this processor (``<processor>.<name>.usdc``), just below its
        main layer, for content a host may want to mute on its own (e.g. physics)."""
        if name not in self._extra_layers:
            self._extra_layers[name] = self._make_layer()
            root = self.stage.GetRootLayer()
            paths = list(root.subLayerPaths)
            paths.insert(paths.index(self.layer.identifier) + 1, self._extra_layers[name].identifier)
            root.subLayerPaths = paths
        return self._extra_layers[name]


def _select(available: Mapping[str, type[Processor]], only, skip) -> list[str]:
    names = list(only) if only else sorted(available)
    for n in list(names) + list(skip):
        if n not in available:
            raise RuinkitError(f"unknown processor {n!r}; known: " + ", ".join(sorted(available)))
    return [n for n in names if n not in set(skip)]


def apply(
    scene: str | Path,
    out: str | Path | None = None,
    *,
    only: Iterable[str] = (),
    skip: Iterable[str] = (),
    settings: Mapping[str, Mapping[str, Any]] | None = None,
    seed: int = 0,
    timeline: Timeline | None = None,
    include: Iterable[str] = (),
    exclude: Iterable[str] = (),
    jobs: int = 1,
    executor: str = "local",
    scheduler: str | None = None,
    local_cluster: int | None = None,
    retries: int = 2,
    block_distance: float = B.DEFAULT_DISTANCE_M,
    shards: str = "auto",
    dry_run: bool = False,
    layer_format: str = "usdc",
    progress: ProgressCallback | None = None,
    processors: Mapping[str, type[Processor]] | None = None,
    contain: bool = False,
    workers_write: bool = False,
) -> RunResult:
    """Ruin ``scene`` into ``out`` (a root .usda) plus one layer per processor.

    ``only`` re-runs just the named processors and keeps the other layers of an earlier run
    (processors that build on a re-run one are re-run too: their old layers would be stale);
    ``skip`` leaves processors out. ``settings`` maps processor -> {param: value}.
    ``processors`` replaces the installed set (tests, embedding). ``contain=True`` opens the
    scene in a child process first (files from others; the CLI does). See the module docstring.
    ``executor`` runs ``ctx.map``'s work: ``"local"`` (``jobs`` processes) or ``"dask"``
    (``scheduler`` address or a ``local_cluster`` of N workers), see :mod:`ruinkit.executors`;
    ``block_distance`` (metres) groups buildings into blocks, its units of work
    (:mod:`ruinkit.blocks`). Units that keep failing are listed in ``RunResult.failed``.
    ``shards`` (``"block"``, ``"none"``, or ``"auto"``: block above
    :data:`ruinkit.shards.AUTO_MIN_BUILDINGS` buildings) moves each building's content into
    per-block files composed by payloads (:mod:`ruinkit.shards`); with shards, the processors
    of ``scope = "block"`` at the head of the run run per block on the executor's workers, which
    send back their shards, or write them into the output's folder themselves with
    ``workers_write`` (a folder they see at the same path) (:mod:`ruinkit.block_runs`).
    """
    t_start = time.perf_counter()
    timeline = timeline or Timeline()
    available = dict(processors) if processors is not None else registry.available()
    if layer_format not in LAYER_FORMATS:
        raise RuinkitError(f"layer format must be one of {', '.join(LAYER_FORMATS)}, not {layer_format!r}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise RuinkitError(f"--jobs must be a positive integer, not {jobs!r}")
    notes: list[str] = []
    cpus = _cpu_count()
    if jobs > cpus:
        notes.append(f"--jobs {jobs} capped to {cpus}, the CPUs this process may use")
        jobs = cpus
    only, skip = list(only), list(skip)
    if not isinstance(block_distance, (int, float)) or not block_distance >= 0:
        raise RuinkitError(f"--block-distance must be a number of metres >= 0, not {block_distance!r}")
    S.resolve_mode(shards, 0)  # a bad value is refused before any work
    work = make_executor(executor, jobs=jobs, scheduler=scheduler, local_cluster=local_cluster, retries=retries)
    selected = _select(available, only, skip)
    resolved = P.resolve(available, settings or {})
    seed = _check_seed(seed)

    base_layer = open_base(scene, contain=contain)
    out_path = None
    current = None  # the layers folder the existing ruin at out_path uses
    if not dry_run:
        if out is None:
            raise RuinkitError("an output path is needed (-o OUT.usda)")
        out_path = Path(out).absolute()
        if out_path.suffix not in OUT_SUFFIXES:
            raise RuinkitError(f"output must end in {', '.join(OUT_SUFFIXES)}: {out_path.name}")
        if out_path.resolve() == Path(base_layer.realPath).resolve():
            raise RuinkitError("the output would overwrite the base scene; choose another path")
        _check_output(out_path, _base_files(Path(base_layer.realPath)))
        L.check_writable(out_path)
        L.check_writable(layers_dir(out_path) / "probe")
        current = _current_layers(out_path)

    # Which layers come from this run and which are kept from an earlier one.
    kept: dict[str, list[Path]] = {}
    if only and current is not None:
        for name in available:
            if name in selected:
                continue
            main = current / f"{name}.{layer_format}"
            files = ([main] if main.exists() else []) + sorted(current.glob(f"{name}.*.{layer_format}"))
            if files:
                kept[name] = files
        stale = _dependents(available, selected, kept)
        if stale:
            notes.append(f"re-running {', '.join(stale)} too: built on {', '.join(selected)}, "
                         "their earlier layers would be stale")
            for name in stale:
                del kept[name]
            selected += stale
    running = registry.order(available, selected + list(kept))
    for name in selected:
        for dep in available[name].requires:
            if dep not in selected and dep not in kept:
                raise RuinkitError(f"processor {name!r} needs {dep!r}: run it too"
                                   + (" (no earlier layer of it was found)" if only else ""))

    stage_base = Usd.Stage.Open(base_layer)
    _check_stage(stage_base, scene)

    root = Sdf.Layer.CreateAnonymous("ruin-root.usda")
    root.subLayerPaths = [base_layer.identifier]
    _copy_stage_metadata(stage_base, root)
    L.set_timing(root, timeline)
    stage = Usd.Stage.Open(root)
    # discovery; where a merged block or an instancer of buildings must be split first, its own
    # layer (the weakest of ours, just above the base: ruinkit.discovery.split)
    include, exclude = list(include), list(exclude)
    split_layer = L.new_layer(timeline, {"processor": "discovery", "ruinkitVersion": ruinkit.__version__, "seed": seed,
                                         "parameters": {"include": include, "exclude": exclude},
                                         "timeline": timeline.to_metadata()}, "." + layer_format)
    info, split = discover_split(stage, include=include, exclude=exclude, layer=split_layer)
    _check_geometry(stage, info, fracturing="fracture" in selected)
    blocks = B.compute(stage, info, block_distance)
    shard_mode = S.resolve_mode(shards, len(info.buildings))
    locked = [lyr for lyr in stage.GetUsedLayers() if lyr is not root and lyr is not split_layer
              and lyr.permissionToEdit]
    for lyr in locked:
        lyr.SetPermissionToEdit(False)
    mapper = Mapper(work, blocks)
    result = RunResult(out=out_path, scene=info, notes=notes, blocks=blocks, executor=work.describe(),
                       shards=shard_mode)
    kept_layers: dict[str, list[Sdf.Layer]] = {}
    block_layers: list[Sdf.Layer] = []  # the client's copies of the block-run layers, composed in its stage
    written: list[tuple[Sdf.Layer, Path]] = []
    if split is not None:
        notes.extend(split.notes)
        if dry_run:
            result.plan.extend(f"discovery: {n}" for n in split.notes)
        else:
            path = _layer_file(out_path, "discovery", None, layer_format)
            written.append((split.layer, path))
            result.steps.append(StepRecord("discovery", [L.relative_path(path, out_path.parent)]))
    staging = None
    if not dry_run:
        staging = _hidden_dir(out_path, "new")
        staging.mkdir(parents=True)
    reporter = Progress(progress)
    shared: dict = {}  # the run's shared reads (ruinkit.standing), one dict for every processor
    commit_state = {"root_uses_staging": False}
    try:
        if not dry_run:
            work.start()
        in_blocks = [] if dry_run or shard_mode != "block" else _block_steps(available, running, kept, resolved)
        if in_blocks:
            # the client composes the city's shards only when a processor after them runs here
            later = any(n not in in_blocks and n not in kept for n in running)
            block_layers = _run_in_blocks(in_blocks, available, resolved, seed, timeline, root, split, base_layer,
                                          stage_base, info, blocks, work, reporter, staging, out_path, layer_format,
                                          workers_write, written, result, compose=later)
        for name in running:
            if name in in_blocks:
                continue
            cls = available[name]
            if name in kept:
                files = kept[name]
                for f in reversed(files):  # main layer strongest
                    lyr = Sdf.Layer.OpenAsAnonymous(str(f))
                    _anchor_asset_paths(lyr, f.parent)  # its shards' payloads resolve from its folder
                    kept_layers.setdefault(name, []).insert(0, lyr)
                    root.subLayerPaths = [lyr.identifier] + list(root.subLayerPaths)
                result.steps.append(StepRecord(name, [L.relative_path(layers_dir(out_path) / f.name, out_path.parent)
                                                      for f in files], kept=True))
                continue
            proc = cls()
            record = _layer_record(name, cls, resolved, seed, timeline)

            def make_layer(record=record):
                return L.new_layer(timeline, record, "." + layer_format)

            layer = make_layer()
            root.subLayerPaths = [layer.identifier] + list(root.subLayerPaths)
            stage.SetEditTarget(Usd.EditTarget(layer))
            extra: dict[str, Sdf.Layer] = {}
            ctx = _ProcessorContext(proc, stage, layer, dict(resolved[name]), seed, timeline, info,
                                    reporter.child(f"{name}: "), mapper, extra_layers=extra, make_layer=make_layer,
                                    output_dir=staging,
                                    layer_dir=None if dry_run else layers_dir(out_path), blocks=blocks,
                                    shared=shared)
            if dry_run:
                result.plan.extend(f"{name}: {line}" for line in proc.describe(ctx))
                continue
            _peak_rss_reset()
            mapper.processor = name
            done_before, map_before = len(mapper.records), mapper.map_seconds
            shared_before = shared.get(standing.SECONDS_KEY, 0.0)
            t0 = time.perf_counter()
            c0 = time.process_time()
            try:
                proc.run(ctx)
            except (RuinkitError, KeyboardInterrupt, MemoryError):
                raise
            except OSError as exc:
                if exc.errno in _USER_ERRNOS:
                    raise  # disk full, file-size limit, name too long: the CLI says which
                raise RuinkitError(f"processor {name!r} failed: {type(exc).__name__}: {exc}") from exc
            except Exception as exc:
                raise RuinkitError(f"processor {name!r} failed: {type(exc).__name__}: {exc}") from exc
            step = StepRecord(name, [], seconds=time.perf_counter() - t0, peak_rss_mb=_peak_rss_mb(),
                              cpu_seconds=time.process_time() - c0,
                              units=mapper.records[done_before:], map_seconds=mapper.map_seconds - map_before,
                              shared_seconds=shared.get(standing.SECONDS_KEY, 0.0) - shared_before)
            step.folded = finish_layers(stage, name, cls, layer, extra)
            for extra_name, lyr, in [(None, layer)] + sorted(extra.items()):
                path = _layer_file(out_path, name, extra_name, layer_format)
                written.append((lyr, path))
                step.files.append(L.relative_path(path, out_path.parent))
            result.steps.append(step)
        if dry_run:
            return result
        if shard_mode == "block":
            t_shard = time.perf_counter()
            written = _shard(written, result, stage, stage_base, root, blocks, info, kept_layers, timeline, out_path,
                             layer_format)
            result.shard_seconds = time.perf_counter() - t_shard
        result.seconds = time.perf_counter() - t_start
        result.executor = work.describe()
        _write_outputs(out_path, root, base_layer, written, result, timeline, seed, staging,
                       current if kept else None, [n for n in running if n not in kept] + ["discovery"],
                       commit_state)
    finally:
        mapper.close()
        if staging is not None and not commit_state["root_uses_staging"]:
            shutil.rmtree(staging, ignore_errors=True)
        for lyr in locked:
            lyr.SetPermissionToEdit(True)
    return result


def _layer_record(name: str, cls: type[Processor], resolved, seed: int, timeline: Timeline) -> dict:
    return {"processor": name, "processorVersion": str(cls.version), "ruinkitVersion": ruinkit.__version__,
            "seed": seed, "parameters": resolved[name], "timeline": timeline.to_metadata()}


def _block_steps(available, running: list[str], kept, resolved) -> list[str]:
    """The processors at the head of the run that may run per block: scope "block" with their
    settings, not kept."""
    steps = []
    for name in running:
        if name in kept or available[name].scope_for(resolved[name]) != "block":
            break
        steps.append(name)
    return steps


def _run_in_blocks(names, available, resolved, seed, timeline, root, split, base_layer, stage_base, info, blocks,
                   work, reporter, staging, out_path, fmt, workers_write, written, result,
                   compose: bool = True) -> list[Sdf.Layer]:
    """Run ``names`` per block on the executor (ruinkit.block_runs); put their layers (what stays
    local, and a payload per building to its block's shard) into the run and, with ``compose``
    (a processor runs on the client after them), into the client's stage, which then loads
    the city's shards: without it the client never holds a fragment."""
    from ruinkit import block_runs as BR

    records = {n: _layer_record(n, available[n], resolved, seed, timeline) for n in names}
    steps = [BR.BlockStep(n, available[n], dict(resolved[n]), records[n]) for n in names]
    clean = Sdf.Layer.CreateAnonymous("root.usda")
    clean.TransferContent(root)
    clean.subLayerPaths = []
    discovery = split.layer.ExportToString() if split is not None else None
    layer_dir = layers_dir(out_path)
    jobs = [BR.BlockJob(blk, blocks.distance, BR.block_info(info, blk, view.around), base_layer.realPath,
                        clean.ExportToString(), discovery, steps, seed, timeline, fmt, str(layer_dir),
                        str(staging) if workers_write else None, view.share, view.foreign)
            for blk, view in zip(blocks, BR.site_views(stage_base, info, blocks))]
    done = BR.run_jobs(jobs, work, staging, reporter.child("blocks: "))
    composed: list[Sdf.Layer] = []
    result.block_runs = {"processors": list(names), "jobs": len(jobs), "seconds": done.seconds,
                         "workersWrite": bool(workers_write)}
    for name in names:
        step = StepRecord(name, [], in_blocks=True, map_seconds=done.seconds)
        main = L.new_layer(timeline, records[name], "." + fmt)
        extras: dict[str, Sdf.Layer] = {}
        for job in jobs:  # block order: the same bytes whichever worker finished first
            blk = job.block
            out = done.outputs.get(blk.name)
            if out is None:
                error = done.errors[blk.name]
                if BR.job_error_step(error, names) == name:
                    step.units.append(UnitRecord(name, blk.name, len(blk.buildings), 0.0, "",
                                                 done.attempts.get(blk.name), error, list(blk.buildings)))
                continue
            part = next(s for s in out.steps if s.name == name)
            step.seconds += part.seconds
            step.folded += part.folded
            step.units.append(UnitRecord(name, blk.name, len(blk.buildings), part.seconds, out.worker,
                                         done.attempts.get(blk.name)))
            for stem, text in sorted(part.remainders.items()):
                if stem == name:
                    lyr = main
                else:
                    extra = stem[len(name) + 1:]
                    if extra not in extras:
                        extras[extra] = L.new_layer(timeline, records[name], "." + fmt)
                    lyr = extras[extra]
                BR.merge_into(lyr, BR.remainder_layer(text), f"{name} ({blk.name})")
            step.shards.extend(L.relative_path(layer_dir / rel, out_path.parent) for rel in sorted(part.shards))
            result.leaks.extend(part.leaks)
        for extra_name, lyr in [(None, main)] + sorted(extras.items()):
            path = _layer_file(out_path, name, extra_name, fmt)
            written.append((lyr, path))
            step.files.append(L.relative_path(path, out_path.parent))
            if not compose:
                continue
            # the client's stage composes the block's shards from the staging folder
            copy = Sdf.Layer.CreateAnonymous(f"{path.stem}.{fmt}")
            copy.TransferContent(lyr)
            _anchor_asset_paths(copy, staging)
            composed.append(copy)  # kept alive while the stage uses it
            paths = list(root.subLayerPaths)
            paths.insert(0 if extra_name is None else 1, copy.identifier)  # extras just below their main
            root.subLayerPaths = paths
        result.steps.append(step)
    return composed


def finish_layers(stage: Usd.Stage, name: str, cls: type[Processor], layer: Sdf.Layer, extra: dict) -> int:
    """What the core does to a processor's layers after its run (on the client, or on a worker
    for a block): mark its new prims, fold never-changing samples, refuse non-finite values.
    Returns how many attributes were folded."""
    with Sdf.ChangeBlock():
        mark_new_prims(stage, [layer] + [lyr for _, lyr in sorted(extra.items())], name, cls.version)
    folded = 0
    for lyr in [layer] + [lyr for _, lyr in sorted(extra.items())]:
        folded += len(fold_constant_samples(lyr))
        _check_finite(lyr, name)
    return folded


_USER_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.ENAMETOOLONG, errno.EACCES, errno.EROFS}


def _anchor_asset_paths(layer: Sdf.Layer, folder: Path) -> None:
    """Relative asset paths of an anonymous copy of a layer file, made absolute from its folder."""
    from pxr import UsdUtils

    def anchor(asset: str) -> str:
        if asset.startswith(("./", "../")):
            return str((folder / asset).resolve())
        return asset

    UsdUtils.ModifyAssetPaths(layer, anchor)


def _shard(written, result: RunResult, stage: Usd.Stage, stage_base: Usd.Stage, root: Sdf.Layer, blocks, info,
           kept_layers, timeline: Timeline, out: Path, fmt: str):
    """Split every written layer into itself (what must stay) and per-block shard files, weakest
    layer first (a layer's local part is what the stronger ones must not undercut)."""
    buildings = [b.path for b in info.buildings]
    instanced = {b for b in buildings if stage.GetPrimAtPath(b).IsInstance()}
    # the stage stops following the layers we cut; the discovery layer stays whole (it defines what
    # an unloaded building looks like) and counts as the base for what must stay local
    discovery_layers = [lyr for lyr, path in written if path.name.split(".")[0] == "discovery"]
    root.subLayerPaths = [lyr.identifier for lyr in discovery_layers] + list(root.subLayerPaths)[-1:]
    held = S.Held(stage_base)
    by_layer = dict((id(lyr), path) for lyr, path in written)
    step_layers: dict[str, list[Sdf.Layer]] = {}
    for lyr, path in written:
        step_layers.setdefault(path.name.split(".")[0], []).append(lyr)
    out_written = list(written)
    held.weaker.extend(discovery_layers)
    for step in result.steps:  # weakest first
        if step.processor == "discovery":
            continue
        if step.kept:
            held.weaker.extend(reversed(kept_layers.get(step.processor, [])))
            continue
        if step.in_blocks:  # cut on the workers already: what stays local is all they hold
            held.weaker.extend(reversed(step_layers.get(step.processor, [])))
            continue
        for lyr in reversed(step_layers.get(step.processor, [])):  # extras are weaker than the main layer
            path = by_layer[id(lyr)]
            stem = path.name[: -len(path.suffix)]
            record = L.layer_record(lyr)

            def new_shard(block: str, record=record, stem=stem) -> Sdf.Layer:
                return L.new_layer(timeline, {**record, "shardOf": stem, "block": block}, "." + fmt)

            split = S.split_layer(lyr, held, blocks, [b for b in buildings if b not in instanced], stage,
                                  new_shard, lambda block, stem=stem: f"./{stem}/{block}.{fmt}")
            for block, shard in sorted(split.shards.items()):
                shard_path = layers_dir(out) / stem / f"{block}.{fmt}"
                out_written.append((shard, shard_path))
                step.shards.append(L.relative_path(shard_path, out.parent))
            result.leaks.extend(split.leaks)
            held.weaker.append(lyr)
    if result.leaks:
        result.notes.append(f"{len(result.leaks)} relationship(s) point outside their building and stay in the "
                            f"processor layer, not its shard (first: {result.leaks[0]})")
    return out_written


def _cpu_count() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _dependents(available, selected, kept) -> list[str]:
    """Kept processors that build, directly or not, on a processor being re-run."""
    changed, stale = set(selected), []
    grew = True
    while grew:
        grew = False
        for name in sorted(kept):
            if name in changed:
                continue
            cls = available[name]
            if any(d in changed for d in (*cls.requires, *cls.after)):
                changed.add(name)
                stale.append(name)
                grew = True
    return stale


def _check_finite(layer: Sdf.Layer, processor: str) -> None:
    """No NaN or inf reaches a file: a processor that computed one has a bug or met a case
    it does not handle, and a viewer would show garbage or nothing (ruinkit.finite)."""
    bad = first_non_finite(layer)
    if bad is not None:
        raise RuinkitError(f"processor {processor!r} computed a non-finite value (NaN or inf) for {bad}; "
                           "nothing was written. Please report it with the scene")


def _hidden_dir(out: Path, kind: str) -> Path:
    """A hidden folder beside ``out`` for one stage of the commit: ``.town.ruin_layers.new-PID-XXXX``."""
    return out.parent / f".{out.stem}_layers.{kind}-{os.getpid()}-{secrets.token_hex(4)}"


def _current_layers(out: Path) -> Path | None:
    """The layers folder the ruin at ``out`` uses now (its first sublayer's folder), or None.

    Raises when ``out`` or its layers folder exists but is not a ruin: a run would replace it.
    """
    folder = layers_dir(out)
    if not out.exists():
        if folder.is_dir() and any(folder.iterdir()):
            raise RuinkitError(f"{folder} exists but no ruin at {out.name} uses it; remove it or choose "
                               "another output path")
        return None
    if out.is_dir():
        raise RuinkitError(f"cannot write {out}: it is a folder")
    try:
        old = Sdf.Layer.OpenAsAnonymous(str(out), True)
    except Tf.ErrorException:
        old = None
    if old is None or LAYER_DATA_KEY not in old.customLayerData:
        raise RuinkitError(f"{out} exists and is not a ruin written by ruinkit; it would be replaced: "
                           "remove it or choose another output path")
    subs = list(old.subLayerPaths)
    if subs:
        first = (out.parent / subs[0]).parent
        ours = first.name == folder.name or first.name.startswith(f".{out.stem}_layers.new-")
        if ours and first.is_dir() and first.resolve().parent == out.parent.resolve():
            return first
    return folder if folder.is_dir() else None


class _HeldSignals:
    """Ctrl-C and SIGTERM wait until the commit has finished (in the main thread)."""

    SIGNALS = {signal.SIGINT, signal.SIGTERM}

    def __enter__(self):
        self.active = threading.current_thread() is threading.main_thread()
        if self.active:
            signal.pthread_sigmask(signal.SIG_BLOCK, self.SIGNALS)
        return self

    def __exit__(self, *exc):
        if self.active:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, self.SIGNALS)
        return False


class _FolderLock:
    """An exclusive lock on the output folder for the commit: two writers of one output
    take turns, and the last one's ruin is the one left, whole."""

    def __init__(self, folder: Path):
        self.folder = folder

    def __enter__(self):
        import fcntl

        self.fd = os.open(self.folder, os.O_RDONLY)
        fcntl.flock(self.fd, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc):
        os.close(self.fd)  # releases the lock
        return False


def _copy_stage_metadata(stage: Usd.Stage, root: Sdf.Layer) -> None:
    """Stage metadata is read from the root layer only: carry the base's over."""
    base = stage.GetRootLayer()
    root.pseudoRoot.SetInfo(UsdGeom.Tokens.upAxis, UsdGeom.GetStageUpAxis(stage))
    root.pseudoRoot.SetInfo(UsdGeom.Tokens.metersPerUnit, UsdGeom.GetStageMetersPerUnit(stage))
    if base.defaultPrim:
        root.defaultPrim = base.defaultPrim
    # the physics layers' masses and densities are in kilograms (UsdPhysics' fallback): say so
    kg = base.pseudoRoot.GetInfo("kilogramsPerUnit") if base.pseudoRoot.HasInfo("kilogramsPerUnit") else 1.0
    root.pseudoRoot.SetInfo("kilogramsPerUnit", kg)


def _write_outputs(out: Path, root: Sdf.Layer, base: Sdf.Layer, written, result: RunResult,
                   timeline: Timeline, seed: int, staging: Path, kept_from: Path | None,
                   rerun: list[str], state: dict) -> None:
    """Write the ruin and switch to it atomically.

    All layers (and, with --only, the kept files) go into ``staging``, a hidden folder beside
    the output. Then, under a lock on the output folder and with Ctrl-C held:

    1. the root is replaced (one rename) by one that uses ``staging``: the new ruin, whole;
    2. ``staging`` is linked into a fresh folder that replaces ``OUT_layers`` (the old one is
       renamed away first; the root does not use it at that moment);
    3. the root is replaced by the final one, which uses ``OUT_layers``.

    Each moment the root uses a complete folder, so a kill anywhere leaves the old ruin or
    the new one. Leftover hidden folders of dead runs are removed at the end.
    """
    final_dir = layers_dir(out)
    for lyr, path in written:
        L.copy_stage_metadata(root, lyr)
        L.export(lyr, staging / path.relative_to(final_dir))
    if kept_from is not None:
        _link_kept(kept_from, staging, rerun)

    def root_layer(folder_name: str) -> Sdf.Layer:
        disk_root = Sdf.Layer.CreateAnonymous(".usda")
        for key in (UsdGeom.Tokens.upAxis, UsdGeom.Tokens.metersPerUnit, "kilogramsPerUnit"):
            if root.pseudoRoot.HasInfo(key):
                disk_root.pseudoRoot.SetInfo(key, root.pseudoRoot.GetInfo(key))
        if root.defaultPrim:
            disk_root.defaultPrim = root.defaultPrim
        L.set_timing(disk_root, timeline)
        # strongest first: the step order reversed, each step's main layer above its extras
        subs = [f for step in reversed(result.steps) for f in step.files]
        subs = [folder_name + f[len(final_dir.name):] if f.startswith(final_dir.name + "/") else f for f in subs]
        subs.append(L.relative_path(base.realPath, out.parent))
        disk_root.subLayerPaths = subs
        disk_root.customLayerData = {LAYER_DATA_KEY: L.plain_value({
            "ruinkitVersion": ruinkit.__version__,
            "seed": seed,
            "timeline": timeline.to_metadata(),
            "processors": [s.processor for s in result.steps],
        })}
        disk_root.comment = "A ruin made by ruinkit: processor layers over the untouched base scene."
        return disk_root

    interim = L.export_to_temp(root_layer(staging.name), out)
    final = None
    try:
        final = L.export_to_temp(root_layer(final_dir.name), out)
        with _FolderLock(out.parent), _HeldSignals():
            os.replace(interim, out)  # 1: the new ruin, from the hidden folder
            state["root_uses_staging"] = True
            swap = _hidden_dir(out, "swap")
            _link_tree(staging, swap)
            if final_dir.exists():
                os.rename(final_dir, _hidden_dir(out, "old"))
            os.rename(swap, final_dir)
            os.replace(final, out)  # 3: the same ruin, from OUT_layers
            state["root_uses_staging"] = False
            _remove_leftovers(out)
    except OSError as exc:
        if state["root_uses_staging"]:
            raise RuinkitError(f"the new ruin is complete at {out} but still uses the folder {staging.name} "
                               f"({exc.strerror or exc}); run again to tidy it") from None
        raise
    finally:
        Path(interim).unlink(missing_ok=True)
        if final is not None:
            Path(final).unlink(missing_ok=True)
    record = {
        "ruinkitVersion": ruinkit.__version__,
        "scene": str(Path(base.realPath)),
        "output": str(out),
        "seed": seed,
        "timeline": timeline.to_metadata(),
        "seconds": round(result.seconds, 4),
        "executor": result.executor,
        "blocks": {"count": len(result.blocks) if result.blocks is not None else 0,
                   "distance": result.blocks.distance if result.blocks is not None else None},
        "steps": [{"processor": s.processor, "files": s.files, "kept": s.kept,
                   "seconds": round(s.seconds, 4), "cpu_seconds": round(s.cpu_seconds, 4),
                   "peak_rss_mb": round(s.peak_rss_mb, 1),
                   "map_seconds": round(s.map_seconds, 4), "shared_seconds": round(s.shared_seconds, 4),
                   "folded": s.folded, "shards": s.shards, "inBlocks": s.in_blocks,
                   "units": [u.to_json() for u in s.units]}
                  for s in result.steps],
        "shards": result.shards,
        "shardSeconds": round(result.shard_seconds, 4),
        "blockRuns": {k: (round(v, 4) if isinstance(v, float) else v) for k, v in result.block_runs.items()},
        "leaks": result.leaks,
        "notes": result.notes,
        "failed": [u.to_json() for u in result.failed],
    }
    L.write_text_atomic(run_record_path(out), json.dumps(record, indent=2) + "\n")


def _link_kept(current: Path, staging: Path, rerun: list[str]) -> None:
    """--only: the files of the earlier run that this one keeps (layers of processors not
    re-run, side files not written again), hard-linked into the new folder."""
    try:
        for f in sorted(current.rglob("*")):
            if not f.is_file():
                continue
            rel = f.relative_to(current)
            first = rel.parts[0]
            if len(rel.parts) == 1 and first.split(".")[0] in rerun and first.endswith(LAYER_FORMATS):
                continue  # a layer of a processor this run re-made (or dropped)
            if (len(rel.parts) == 2 and first.split(".")[0] in rerun and rel.name.startswith("block_")
                    and rel.name.endswith(LAYER_FORMATS)):
                continue  # the shards of such a layer (OUT_layers/<layer>/<block>.usdc)
            target = staging / rel
            if not target.exists():
                target.parent.mkdir(parents=True, exist_ok=True)
                _link_or_copy(f, target)
    except FileNotFoundError as exc:
        raise RuinkitError(f"the earlier ruin changed while this run worked ({exc.filename} is gone; another "
                           "ruinkit writing the same output?); run again") from None


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError as exc:
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            raise
        shutil.copy2(src, dst)


def _link_tree(src: Path, dst: Path) -> None:
    dst.mkdir()
    for f in sorted(src.rglob("*")):
        target = dst / f.relative_to(src)
        if f.is_dir():
            target.mkdir(exist_ok=True)
        else:
            target.parent.mkdir(parents=True, exist_ok=True)
            _link_or_copy(f, target)


def _remove_leftovers(out: Path) -> None:
    """Hidden commit folders of this run and of runs that died (their pid is gone)."""
    prefix = f".{out.stem}_layers."
    for d in sorted(p for p in out.parent.iterdir() if p.name.startswith(prefix) and p.is_dir()):
        try:
            pid = int(d.name.rsplit("-", 2)[1])
        except (ValueError, IndexError):
            continue
        if pid != os.getpid() and _alive(pid):
            continue  # another run, still working
        shutil.rmtree(d, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True

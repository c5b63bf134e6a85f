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
with the layers of the processors before it. Everything is computed in memory; files are
written under temporary names and renamed into place at the end, root last, so a failed run
leaves the previous outputs as they were.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

from pxr import Sdf, Tf, Usd, UsdGeom

import ruinkit
from ruinkit import layers as L
from ruinkit import params as P
from ruinkit import blocks as B
from ruinkit import registry
from ruinkit.errors import RuinkitError
from ruinkit.executors import Mapper, UnitRecord, make_executor
from ruinkit.processor import Context, Processor
from ruinkit.progress import Progress, ProgressCallback
from ruinkit.scene import SceneInfo, discover
from ruinkit.timeline import Timeline
from ruinkit.tokens import LAYER_DATA_KEY

OUT_SUFFIXES = (".usda", ".usd", ".usdc")
LAYER_FORMATS = ("usdc", "usda")


@dataclass
class StepRecord:
    processor: str
    files: list[str]
    seconds: float = 0.0
    peak_rss_mb: float = 0.0
    kept: bool = False  # True when an earlier run's layer was kept (--only/--skip)
    units: list[UnitRecord] = field(default_factory=list)  # ctx.map's units of work
    map_seconds: float = 0.0  # of ``seconds``, the wall time spent waiting on ctx.map


@dataclass
class RunResult:
    out: Path | None
    steps: list[StepRecord] = field(default_factory=list)
    scene: SceneInfo | None = None
    plan: list[str] = field(default_factory=list)  # dry-run lines
    seconds: float = 0.0
    blocks: B.Blocks | None = None
    executor: dict = field(default_factory=dict)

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


def open_base(scene: str | Path) -> Sdf.Layer:
    """Open the base scene's root layer, with one clear error when that is impossible."""
    path = Path(scene)
    if not path.exists():
        raise RuinkitError(f"scene not found: {path}")
    if path.is_dir():
        raise RuinkitError(f"scene is a folder, not a USD file: {path}")
    try:
        layer = Sdf.Layer.FindOrOpen(str(path.resolve()))
    except Tf.ErrorException as exc:
        raise RuinkitError(f"{path} is not a readable USD file ({tf_message(exc)})") from None
    if layer is None:
        raise RuinkitError(f"{path} is not a readable USD file")
    return layer


def tf_message(exc: Exception) -> str:
    """The human part of a Tf.ErrorException ("Error in 'pxr::...' at line N in file F : 'msg'")."""
    lines = [ln.strip() for ln in str(exc).strip().splitlines() if ln.strip()]
    text = lines[-1] if lines else "unknown error"
    if " : '" in text:
        text = text.split(" : '", 1)[1].rstrip("'")
    return text


def _check_stage(stage: Usd.Stage, path) -> None:
    for prim in stage.Traverse(Usd.TraverseInstanceProxies()):
        if prim.IsA(UsdGeom.Mesh):
            return
    raise RuinkitError(f"{path} has no meshes: nothing to ruin")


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
    dry_run: bool = False,
    layer_format: str = "usdc",
    progress: ProgressCallback | None = None,
    processors: Mapping[str, type[Processor]] | None = None,
) -> RunResult:
    """Ruin ``scene`` into ``out`` (a root .usda) plus one layer per processor.

    ``only`` re-runs just the named processors and keeps the other layers of an earlier run;
    ``skip`` leaves processors out. ``settings`` maps processor -> {param: value}.
    ``processors`` replaces the installed set (tests, embedding). See the module docstring.
    ``executor`` runs ``ctx.map``'s work: ``"local"`` (``jobs`` processes) or ``"dask"``
    (``scheduler`` address or a ``local_cluster`` of N workers), see :mod:`ruinkit.executors`;
    ``block_distance`` (metres) groups buildings into blocks, its units of work
    (:mod:`ruinkit.blocks`). Units that keep failing are listed in ``RunResult.failed``.
    """
    t_start = time.perf_counter()
    timeline = timeline or Timeline()
    available = dict(processors) if processors is not None else registry.available()
    if layer_format not in LAYER_FORMATS:
        raise RuinkitError(f"layer format must be one of {', '.join(LAYER_FORMATS)}, not {layer_format!r}")
    if not isinstance(jobs, int) or jobs < 1:
        raise RuinkitError(f"--jobs must be a positive integer, not {jobs!r}")
    only, skip = list(only), list(skip)
    if not isinstance(block_distance, (int, float)) or not block_distance >= 0:
        raise RuinkitError(f"--block-distance must be a number of metres >= 0, not {block_distance!r}")
    work = make_executor(executor, jobs=jobs, scheduler=scheduler, local_cluster=local_cluster, retries=retries)
    selected = _select(available, only, skip)
    resolved = P.resolve(available, settings or {})
    seed = int(seed)

    base_layer = open_base(scene)
    out_path = None
    if not dry_run:
        if out is None:
            raise RuinkitError("an output path is needed (-o OUT.usda)")
        out_path = Path(out).absolute()
        if out_path.suffix not in OUT_SUFFIXES:
            raise RuinkitError(f"output must end in {', '.join(OUT_SUFFIXES)}: {out_path.name}")
        if out_path.resolve() == Path(base_layer.realPath).resolve():
            raise RuinkitError("the output would overwrite the base scene; choose another path")
        L.check_writable(out_path)
        L.check_writable(layers_dir(out_path) / "probe")

    # Which layers come from this run and which are kept from an earlier one.
    kept: dict[str, list[Path]] = {}
    if only and out_path is not None:
        for name in available:
            if name in selected:
                continue
            main = layers_dir(out_path) / f"{name}.{layer_format}"
            files = ([main] if main.exists() else []) + sorted(layers_dir(out_path).glob(f"{name}.*.{layer_format}"))
            if files:
                kept[name] = files
    running = registry.order(available, selected + list(kept))
    for name in selected:
        for dep in available[name].requires:
            if dep not in selected and dep not in kept:
                raise RuinkitError(f"processor {name!r} needs {dep!r}: run it too"
                                   + (" (no earlier layer of it was found)" if only else ""))

    stage_base = Usd.Stage.Open(base_layer)
    _check_stage(stage_base, scene)
    info = discover(stage_base, include=include, exclude=exclude)
    blocks = B.compute(stage_base, info, block_distance)

    root = Sdf.Layer.CreateAnonymous("ruin-root.usda")
    root.subLayerPaths = [base_layer.identifier]
    _copy_stage_metadata(stage_base, root)
    L.set_timing(root, timeline)
    stage = Usd.Stage.Open(root)
    locked = [lyr for lyr in stage.GetUsedLayers() if lyr is not root and lyr.permissionToEdit]
    for lyr in locked:
        lyr.SetPermissionToEdit(False)
    mapper = Mapper(work, blocks)
    result = RunResult(out=out_path, scene=info, blocks=blocks, executor=work.describe())
    staging = created_dir = None
    if not dry_run:
        created_dir = None if layers_dir(out_path).exists() else layers_dir(out_path)
        layers_dir(out_path).mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=".staging-", dir=layers_dir(out_path)))
    written: list[tuple[Sdf.Layer, Path]] = []
    reporter = Progress(progress)
    try:
        if not dry_run:
            work.start()
        for name in running:
            cls = available[name]
            if name in kept:
                files = kept[name]
                for f in reversed(files):  # main layer strongest
                    lyr = Sdf.Layer.OpenAsAnonymous(str(f))
                    root.subLayerPaths = [lyr.identifier] + list(root.subLayerPaths)
                result.steps.append(StepRecord(name, [L.relative_path(f, out_path.parent) for f in files], kept=True))
                continue
            proc = cls()
            record = {"processor": name, "processorVersion": str(cls.version),
                      "ruinkitVersion": ruinkit.__version__, "seed": seed,
                      "parameters": resolved[name], "timeline": timeline.to_metadata()}

            def make_layer(record=record):
                return L.new_layer(timeline, record, "." + layer_format)

            layer = make_layer()
            root.subLayerPaths = [layer.identifier] + list(root.subLayerPaths)
            stage.SetEditTarget(Usd.EditTarget(layer))
            extra: dict[str, Sdf.Layer] = {}
            ctx = _ProcessorContext(proc, stage, layer, dict(resolved[name]), seed, timeline, info,
                                    reporter.child(f"{name}: "), mapper, extra_layers=extra, make_layer=make_layer,
                                    output_dir=staging,
                                    layer_dir=None if dry_run else layers_dir(out_path), blocks=blocks)
            if dry_run:
                result.plan.extend(f"{name}: {line}" for line in proc.describe(ctx))
                continue
            _peak_rss_reset()
            mapper.processor = name
            done_before, map_before = len(mapper.records), mapper.map_seconds
            t0 = time.perf_counter()
            try:
                proc.run(ctx)
            except RuinkitError:
                raise
            except Exception as exc:
                raise RuinkitError(f"processor {name!r} failed: {type(exc).__name__}: {exc}") from exc
            step = StepRecord(name, [], seconds=time.perf_counter() - t0, peak_rss_mb=_peak_rss_mb(),
                              units=mapper.records[done_before:], map_seconds=mapper.map_seconds - map_before)
            for extra_name, lyr, in [(None, layer)] + sorted(extra.items()):
                path = _layer_file(out_path, name, extra_name, layer_format)
                written.append((lyr, path))
                step.files.append(L.relative_path(path, out_path.parent))
            result.steps.append(step)
        if dry_run:
            return result
        result.seconds = time.perf_counter() - t_start
        result.executor = work.describe()
        _write_outputs(out_path, root, base_layer, written, result, timeline, seed, staging)
        created_dir = None
    finally:
        mapper.close()
        if staging is not None:
            shutil.rmtree(staging, ignore_errors=True)
        if created_dir is not None and created_dir.exists() and not any(created_dir.iterdir()):
            created_dir.rmdir()
        for lyr in locked:
            lyr.SetPermissionToEdit(True)
    return result


def _copy_stage_metadata(stage: Usd.Stage, root: Sdf.Layer) -> None:
    """Stage metadata is read from the root layer only: carry the base's over."""
    base = stage.GetRootLayer()
    root.pseudoRoot.SetInfo(UsdGeom.Tokens.upAxis, UsdGeom.GetStageUpAxis(stage))
    root.pseudoRoot.SetInfo(UsdGeom.Tokens.metersPerUnit, UsdGeom.GetStageMetersPerUnit(stage))
    if base.defaultPrim:
        root.defaultPrim = base.defaultPrim
    if base.pseudoRoot.HasInfo("kilogramsPerUnit"):
        root.pseudoRoot.SetInfo("kilogramsPerUnit", base.pseudoRoot.GetInfo("kilogramsPerUnit"))


def _write_outputs(out: Path, root: Sdf.Layer, base: Sdf.Layer, written, result: RunResult,
                   timeline: Timeline, seed: int, staging: Path) -> None:
    pending: list[tuple[Path, Path]] = []
    try:
        for lyr, path in written:
            pending.append((L.export_to_temp(lyr, path), path))
        disk_root = Sdf.Layer.CreateAnonymous(".usda")
        for key in (UsdGeom.Tokens.upAxis, UsdGeom.Tokens.metersPerUnit, "kilogramsPerUnit"):
            if root.pseudoRoot.HasInfo(key):
                disk_root.pseudoRoot.SetInfo(key, root.pseudoRoot.GetInfo(key))
        if root.defaultPrim:
            disk_root.defaultPrim = root.defaultPrim
        L.set_timing(disk_root, timeline)
        # strongest first: the step order reversed, each step's main layer above its extras
        subs = [f for step in reversed(result.steps) for f in step.files]
        subs.append(L.relative_path(base.realPath, out.parent))
        disk_root.subLayerPaths = subs
        disk_root.customLayerData = {LAYER_DATA_KEY: L.plain_value({
            "ruinkitVersion": ruinkit.__version__,
            "seed": seed,
            "timeline": timeline.to_metadata(),
            "processors": [s.processor for s in result.steps],
        })}
        disk_root.comment = "A ruin made by ruinkit: processor layers over the untouched base scene."
        pending.append((L.export_to_temp(disk_root, out), out))
    except BaseException:
        L.discard(pending)
        raise
    side_files = [(f, layers_dir(out) / f.relative_to(staging)) for f in sorted(staging.rglob("*")) if f.is_file()]
    for _, final in side_files:
        final.parent.mkdir(parents=True, exist_ok=True)
    L.commit(side_files + pending)  # side files first, so no layer points at a missing file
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
                   "seconds": round(s.seconds, 4), "peak_rss_mb": round(s.peak_rss_mb, 1),
                   "map_seconds": round(s.map_seconds, 4),
                   "units": [u.to_json() for u in s.units]}
                  for s in result.steps],
        "failed": [u.to_json() for u in result.failed],
    }
    L.write_text_atomic(run_record_path(out), json.dumps(record, indent=2) + "\n")

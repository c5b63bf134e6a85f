"""Block runs: each block's processors run where the work runs, read that block, write its shards.

With shards (``--shards block``), the processors at the head of the run that declare
``scope = "block"`` (they author only under the buildings they are given, and read only those
and the site's ground) do not run once over the whole city on the client. Instead each block
of :mod:`ruinkit.blocks` becomes **one job** (:class:`BlockJob`, plain data: paths, the
block's part of the discovery, parameters): the worker opens the base scene with only that
block's buildings and the ground loaded, runs the processors one after the other over that
block, each into its own layer, cuts each layer into the block's shard and what must stay in
the processor layer (:func:`ruinkit.shards.split_layer`), and sends back the shard files (or
writes them into the output's staging folder itself, when workers see it: ``workers_write``)
and the small remainder.

The client then only discovers, cuts blocks, writes each shard as it arrives (it never holds
the city's fragments) and builds each processor layer from the remainders, merged in block
order, so the bytes do not depend on which worker finished first. Processors of scope
``"scene"`` (the default) run after, on the client, over the composed ruin, as without shards.

A block job that raises is retried by the executor; one that keeps failing leaves its
buildings intact (no shard, no payload) and is reported like any unit of work.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
import numpy as np
from pxr import Sdf, Usd

from ruinkit import layers as L
from ruinkit import shards as S
from ruinkit.blocks import Block, Blocks, SiteShare
from ruinkit.scene import SceneInfo
from ruinkit.timeline import Timeline


@dataclass
class BlockStep:
    """One processor of a block job."""

    name: str
    cls: type
    params: dict
    record: dict  # the layer record (processor, version, seed, parameters, timeline)


@dataclass
class BlockJob:
    """Everything a worker needs for one block: plain, picklable data, no USD objects."""

    block: Block
    distance: float
    info: SceneInfo  # the block's buildings; the site's ground (read, never written)
    scene: str  # the base scene's file: workers read it at the same path
    root_text: str  # the run's root layer (timing, up axis, units), as text
    discovery_text: str | None  # the discovery layer (splits of merged buildings), as text
    steps: list[BlockStep]
    seed: int
    timeline: Timeline
    fmt: str  # "usdc" or "usda"
    layer_dir: str  # where the processor layers will lie (for paths to the base's files)
    write_dir: str | None = None  # workers write the shards here themselves (a shared folder)
    site: "SiteShare | None" = None  # the part of the site this block owns, for ctx.owns_site
    foreign: tuple[str, ...] = ()  # buildings of the blocks whose footprints overlap this one's


@dataclass
class StepOutput:
    """One processor's part of a finished block."""

    name: str
    remainders: dict[str, str]  # layer stem ("collapse", "collapse.physics") -> what stays, as text
    shards: dict[str, bytes | None]  # shard path under the layers folder -> bytes (None: written there)
    leaks: list[str] = field(default_factory=list)
    seconds: float = 0.0
    folded: int = 0


@dataclass
class BlockOutput:
    block: str
    steps: list[StepOutput]
    files: dict[str, bytes]  # side files (textures), relative to the staging folder
    worker: str = ""


class BlockStepError(RuntimeError):
    """A processor failed on a block (the text names the processor first: ``NAME: ...``)."""


def block_info(info: SceneInfo, block: Block, around=()) -> SceneInfo:
    """The discovery of one block: its buildings, the site's ground, and the trees, vegetation
    and props among ``around`` (those near the block, and the trees on its share of the site:
    read, and only the trees processor writes the trees it owns); no splits (they are in the
    discovery layer already)."""
    mine, near = set(block.buildings), set(around)
    return replace(info, buildings=[b for b in info.buildings if b.path in mine],
                   trees=[t for t in info.trees if t in near], vegetation=[v for v in info.vegetation if v in near],
                   props=[p for p in info.props if p in near], splits=[], skipped=[], warnings=[], notes=[],
                   reasons={})


@dataclass
class SiteView:
    """What one block job sees of the site beyond its buildings and what of it is its own."""

    around: list[str]  # trees, vegetation, props near the block, and the trees on its share
    share: SiteShare  # its tiles of the site (ctx.owns_site)
    foreign: tuple[str, ...]  # buildings of the blocks whose footprints overlap its own


def site_views(stage: Usd.Stage, info: SceneInfo, blocks: Blocks) -> list[SiteView]:
    """One :class:`SiteView` per block: the site (ground, trees, props) shared out in tiles of a
    quarter of the block distance, each to the block nearest to it; the plants and props within
    the block distance of each block; a tree goes to the block whose share holds its centre."""
    from ruinkit import blocks as B

    around = list(info.trees) + list(info.vegetation) + list(info.props)
    around_fp = B.footprints_of(stage, around, info.up_index)
    near = B.near_blocks(blocks, around_fp)
    ground_fp = B.footprints_of(stage, info.ground, info.up_index)
    shares = B.site_shares(blocks, np.concatenate([ground_fp, around_fp]), info.up_index, blocks.distance / 4)
    centres = B.footprint_centres(around_fp, info.up_index)
    placed = np.isfinite(centres).all(axis=1)
    overlaps = blocks.overlapping()
    views = []
    for row, share in enumerate(shares):
        owned = np.nonzero(share.contains(centres) & placed)[0]
        seen = sorted(set(near[row]) | {int(i) for i in owned})
        views.append(SiteView([around[i] for i in seen], share,
                              tuple(b for j in overlaps[row] for b in blocks.blocks[j].buildings)))
    return views


#: The base scene's layer, kept open between the jobs a worker runs (a city's root can be tens
#: of megabytes of streets and props: parsed once per worker process, not once per block).
_OPEN_BASES: dict[tuple[str, int], Sdf.Layer] = {}


def _base(path: str) -> Sdf.Layer:
    key = (path, os.stat(path).st_mtime_ns)
    layer = _OPEN_BASES.get(key)
    if layer is None:
        layer = Sdf.Layer.FindOrOpen(path)
        if layer is None:
            raise OSError(f"cannot open the base scene {path} on this worker (workers read it at the same path)")
        _OPEN_BASES.clear()
        _OPEN_BASES[key] = layer
    return layer


def run_block(job: BlockJob) -> BlockOutput:
    """A worker's whole job for one block: run, finish and cut every block processor's layer."""
    from ruinkit.executors import worker_name
    from ruinkit.pipeline import _ProcessorContext, finish_layers  # the pipeline imports us lazily
    from ruinkit.progress import Progress

    base = _base(job.scene)
    root = Sdf.Layer.CreateAnonymous("block-root.usda")
    root.ImportFromString(job.root_text)
    discovery = None
    if job.discovery_text is not None:
        discovery = Sdf.Layer.CreateAnonymous("discovery.usda")
        discovery.ImportFromString(job.discovery_text)
    root.subLayerPaths = ([discovery.identifier] if discovery is not None else []) + [base.identifier]
    around = tuple(job.info.trees) + tuple(job.info.vegetation) + tuple(job.info.props)
    load = set(job.block.buildings) | set(job.info.ground) | set(around)
    stage = Usd.Stage.Open(root, load=Usd.Stage.LoadNone)
    stage.LoadAndUnload(load, set())
    stage_base = Usd.Stage.Open(base, load=Usd.Stage.LoadNone)
    stage_base.LoadAndUnload(load, set())
    blocks = Blocks([job.block], job.distance)
    shared: dict = {}
    staging = tempfile.mkdtemp(prefix="ruinkit-block-") if job.write_dir is None else job.write_dir
    made: list[tuple[BlockStep, Sdf.Layer, dict, float, int]] = []
    try:
        for step in job.steps:
            def make_layer(record=step.record):
                return L.new_layer(job.timeline, record, "." + job.fmt)

            layer = make_layer()
            root.subLayerPaths = [layer.identifier] + list(root.subLayerPaths)
            stage.SetEditTarget(Usd.EditTarget(layer))
            extra: dict[str, Sdf.Layer] = {}
            ctx = _ProcessorContext(step.cls(), stage, layer, dict(step.params), job.seed, job.timeline, job.info,
                                    Progress(None), None, extra_layers=extra, make_layer=make_layer,
                                    output_dir=Path(staging), layer_dir=Path(job.layer_dir), blocks=blocks,
                                    shared=shared, world=tuple(job.block.buildings) + tuple(job.info.ground) + around,
                                    site=job.site, foreign=job.foreign)
            t0 = time.perf_counter()
            try:
                ctx.processor.run(ctx)
            except Exception as exc:
                raise BlockStepError(f"{step.name}: {type(exc).__name__}: {exc}") from None
            folded = finish_layers(stage, step.name, step.cls, layer, extra)
            made.append((step, layer, extra, time.perf_counter() - t0, folded))
        buildings = [b for b in job.block.buildings if not stage.GetPrimAtPath(b).IsInstance()]
        root.subLayerPaths = list(root.subLayerPaths)[-2 if discovery is not None else -1:]  # the stage lets go
        outputs = _cut(job, made, buildings, stage_base, discovery, root)
        files = {} if job.write_dir is not None else _side_files(Path(staging))
    finally:
        if job.write_dir is None:
            shutil.rmtree(staging, ignore_errors=True)
    return BlockOutput(job.block.name, outputs, files, worker_name())


def _cut(job: BlockJob, made, buildings, stage_base: Usd.Stage, discovery, root) -> list[StepOutput]:
    """Each layer, weakest first, into the block's shard and what must stay local."""
    held = S.Held(stage_base)
    if discovery is not None:
        held.weaker.append(discovery)
    outputs = []
    for step, layer, extra, seconds, folded in made:
        out = StepOutput(step.name, {}, {}, seconds=seconds, folded=folded)
        # extras are weaker than their main layer
        for stem, lyr in [(f"{step.name}.{n}", x) for n, x in sorted(extra.items(), reverse=True)] + [(step.name, layer)]:
            block = job.block.name
            record = L.plain_value({**L.layer_record(lyr), "shardOf": stem, "block": block})
            stay, shard, leaks = S.split_block_layer(lyr, held, buildings, record, f"./{stem}/{block}.{job.fmt}")
            if shard is not None:
                L.copy_stage_metadata(root, shard)
                rel = f"{stem}/{block}.{job.fmt}"
                if job.write_dir is not None:
                    target = Path(job.write_dir) / rel
                    tmp = L.export_to_temp(shard, target)
                    os.replace(tmp, target)
                    out.shards[rel] = None
                else:
                    out.shards[rel] = _layer_bytes(shard, job.fmt)
            out.leaks.extend(leaks)
            out.remainders[stem] = stay.ExportToString()
            held.weaker.append(stay)
        outputs.append(out)
    return outputs


def _layer_bytes(layer: Sdf.Layer, fmt: str) -> bytes:
    fd, tmp = tempfile.mkstemp(suffix="." + fmt)
    os.close(fd)
    try:
        L.export(layer, Path(tmp))
        return Path(tmp).read_bytes()
    finally:
        Path(tmp).unlink(missing_ok=True)


def _side_files(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def merge_into(dst: Sdf.Layer, src: Sdf.Layer, where: str) -> None:
    """Copy ``src``'s prims into ``dst`` field by field in sorted order (deterministic bytes).
    Two blocks authoring the same opinion is a processor breaking the block contract: refused."""
    with Sdf.ChangeBlock():
        for spec in src.rootPrims:
            _merge_prim(dst, spec, src, where)


def _merge_prim(dst: Sdf.Layer, spec: Sdf.PrimSpec, src: Sdf.Layer, where: str) -> None:
    out = dst.GetPrimAtPath(spec.path) or Sdf.CreatePrimInLayer(dst, spec.path)
    if spec.specifier != Sdf.SpecifierOver:
        if out.specifier != Sdf.SpecifierOver and out.specifier != spec.specifier:
            raise _clash(spec.path, "specifier", where)
        out.specifier = spec.specifier
    for key in sorted(spec.ListInfoKeys()):
        if key == "specifier":
            continue
        value = spec.GetInfo(key)
        if out.HasInfo(key) and out.GetInfo(key) != value:
            raise _clash(spec.path, key, where)
        out.SetInfo(key, value)
    for prop in spec.properties:
        have = out.properties.get(prop.name)
        if have is None:
            S._copy_property(prop, out, src, dst, ".")
        elif not _same_property(have, dst, prop, src):
            raise _clash(prop.path, "the property", where)
    for child in spec.nameChildren:
        _merge_prim(dst, child, src, where)


def _same_property(a: Sdf.PropertySpec, a_layer: Sdf.Layer, b: Sdf.PropertySpec, b_layer: Sdf.Layer) -> bool:
    """The same opinion from two blocks (a site-wide prim every block writes alike, such as
    collapse's physics scene) is one opinion, not a clash."""
    keys = sorted(a.ListInfoKeys())
    if keys != sorted(b.ListInfoKeys()) or any(a.GetInfo(k) != b.GetInfo(k) for k in keys):
        return False
    times = a_layer.ListTimeSamplesForPath(a.path)
    return list(times) == list(b_layer.ListTimeSamplesForPath(b.path)) and all(
        a_layer.QueryTimeSample(a.path, t) == b_layer.QueryTimeSample(b.path, t) for t in times)


def _clash(path, what: str, where: str) -> Exception:
    from ruinkit.errors import RuinkitError

    return RuinkitError(f"{where}: two blocks author {what} of {path}: a block-scope processor wrote outside "
                        "its block's buildings")


def job_error_step(error: str, names: list[str]) -> str:
    """The processor a failed block job names first (``NAME: ...``), else the first one."""
    head = error.split(":", 2)
    for part in head[:2]:
        part = part.strip()
        if part in names:
            return part
    return names[0]


def remainder_layer(text: str) -> Sdf.Layer:
    layer = Sdf.Layer.CreateAnonymous("remainder.usda")
    layer.ImportFromString(text)
    return layer



@dataclass
class Finished:
    """What the client keeps of all block jobs: the remainders by block, and each job's fate."""

    outputs: dict[str, BlockOutput] = field(default_factory=dict)  # block name -> output (shard bytes dropped)
    errors: dict[str, str] = field(default_factory=dict)  # block name -> error
    attempts: dict[str, int | None] = field(default_factory=dict)
    seconds: float = 0.0  # wall time of all jobs


def run_jobs(jobs: list[BlockJob], executor, staging: Path, progress) -> Finished:
    """Run every block job on ``executor``; write each shard and side file into ``staging`` as
    its job comes back (then drop the bytes: the client never holds the city)."""
    done = Finished()
    t0 = time.perf_counter()
    bar = progress.task(f"{len(jobs)} block job(s) ({', '.join(s.name for s in jobs[0].steps)}), {executor.kind}",
                        total=len(jobs)) if jobs else None
    try:
        for i, outcome in executor.run(run_block, [[job] for job in jobs], "blocks"):
            name = jobs[i].block.name
            done.attempts[name] = outcome.attempts
            if outcome.results is None:
                done.errors[name] = outcome.error or "failed"
                if jobs[i].write_dir is not None:  # what a worker wrote before it failed goes with it
                    for stale in sorted(staging.glob(f"*/{name}.{jobs[i].fmt}")):
                        stale.unlink(missing_ok=True)
                    for stale in sorted(p for p in staging.rglob(name) if p.is_dir()):  # its side files
                        shutil.rmtree(stale, ignore_errors=True)
            else:
                [out] = outcome.results
                out.worker = outcome.worker
                _write_files(out, staging)
                done.outputs[name] = out
            if bar is not None:
                bar.advance()
    finally:
        if bar is not None:
            bar.close()
        _OPEN_BASES.clear()  # jobs run in this process (--jobs 1) must not keep the scene open after the run
    done.seconds = time.perf_counter() - t0
    return done


def _write_files(out: BlockOutput, staging: Path) -> None:
    for step in out.steps:
        for rel, data in step.shards.items():
            if data is not None:
                L.write_bytes_atomic(staging / rel, data)
                step.shards[rel] = None
    for rel, data in out.files.items():
        L.write_bytes_atomic(staging / rel, data)
    out.files = {}

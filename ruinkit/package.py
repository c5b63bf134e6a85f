"""``ruinkit package``: a ruin as a self-contained, relocatable folder or ``.usdz``.

A ruin written by ``apply`` sublayers the base scene by a relative path and never copies it
(the base is never touched), so it opens wherever the output folder and the scene move together.
A package holds everything: the root, the processor layers, the base scene with every layer it
references and every texture, with relative asset paths only, so it opens from any folder.

* ``copy`` (default): every file is copied, with its own layers, so the layer stack stays
  editable (mute a processor, re-run one); paths are rewritten to point inside the package.
* ``flatten``: the composed stage becomes one layer (all time samples kept) plus its textures.
* ``FILE.usdz``: the copied package zipped by ``UsdUtils.CreateNewUsdzPackage``.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from ruinkit.errors import RuinkitError

MODES = ("copy", "flatten")


@dataclass
class PackageResult:
    output: Path
    mode: str
    layers: list[str] = field(default_factory=list)   # package-relative paths
    assets: list[str] = field(default_factory=list)
    unresolved: list[str] = field(default_factory=list)


def package(ruin: str | Path, output: str | Path, mode: str = "copy") -> PackageResult:
    """Write ``ruin`` and all it depends on to ``output`` (a folder, or a ``.usdz`` file)."""
    from pxr import Sdf, UsdUtils

    import ruinkit  # noqa: F401  (registers the schema)

    ruin, output = Path(ruin).resolve(), Path(output)
    if mode not in MODES:
        raise RuinkitError(f"package mode must be one of {', '.join(MODES)}, not {mode!r}")
    if not ruin.is_file():
        raise RuinkitError(f"{ruin} does not exist")
    if Sdf.Layer.FindOrOpen(str(ruin)) is None:
        raise RuinkitError(f"{ruin} is not a USD file")
    if output.suffix.lower() == ".usdz":
        output.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix=".ruinkit-package-", dir=output.parent) as tmp:
            inner = package(ruin, Path(tmp) / "pkg", mode)
            root = Path(tmp) / "pkg" / inner.layers[0]
            staged = Path(tmp) / output.name
            if not UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(root)), str(staged)):
                raise RuinkitError(f"could not write {output}")
            os.replace(staged, output)
        inner.output = output
        return inner
    if output.exists() and (not output.is_dir() or any(output.iterdir())):
        raise RuinkitError(f"{output} exists and is not an empty folder")
    parent = output.resolve().parent
    parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{output.name}.", dir=parent))
    try:
        result = _flatten(ruin, staging) if mode == "flatten" else _copy(ruin, staging)
        if output.exists():
            output.rmdir()
        os.replace(staging, output)  # the package appears whole or not at all
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    result.output = output
    return result


def _copy(ruin: Path, dst: Path) -> PackageResult:
    """Every layer and asset the ruin uses, laid out below ``dst`` with the root on top."""
    from pxr import Sdf, UsdUtils

    layers, assets, unresolved = UsdUtils.ComputeAllDependencies(Sdf.AssetPath(str(ruin)))
    files = [Path(lyr.realPath) for lyr in layers if lyr.realPath] + [Path(a) for a in assets]
    root = ruin.resolve()
    files = sorted({f.resolve() for f in files} - {root})
    # the ruin's own files (its layers, baked textures) keep their places beside the root;
    # the rest (the base scene and all it uses) go under base/, in their own layout
    own = [f for f in files if f.is_relative_to(root.parent)]
    others = [f for f in files if not f.is_relative_to(root.parent)]
    where = {root: dst / root.name}
    for f in own:
        where[f] = dst / f.relative_to(root.parent)
    if others:
        common = Path(os.path.commonpath([str(p.parent) for p in others]))
        for f in others:
            where[f] = dst / "base" / f.relative_to(common)
    if len(set(where.values())) != len(where):
        raise RuinkitError("two files of the ruin would land on the same package path")
    result = PackageResult(dst, "copy", unresolved=sorted(str(u) for u in unresolved))
    layer_files = {Path(lyr.realPath).resolve(): lyr for lyr in layers if lyr.realPath}
    for src, target in sorted(where.items(), key=lambda kv: str(kv[1])):
        target.parent.mkdir(parents=True, exist_ok=True)
        if src in layer_files:
            copy = Sdf.Layer.FindOrOpen(str(src))
            out = Sdf.Layer.CreateNew(str(target), args=copy.GetFileFormatArguments())
            if out is None:
                raise RuinkitError(f"cannot write {target}")
            out.TransferContent(copy)
            UsdUtils.ModifyAssetPaths(out, lambda p, s=src, t=target: _remap(p, s, t, where))
            if not out.Save():
                raise RuinkitError(f"cannot write {target}")
            result.layers.append(target.relative_to(dst).as_posix())
        else:
            shutil.copy2(src, target)
            result.assets.append(target.relative_to(dst).as_posix())
    # the root first
    result.layers.sort(key=lambda p: (p != root.name, p))
    return result


def _remap(path: str, src: Path, target: Path, where: dict) -> str:
    """An asset path of the layer ``src`` (now at ``target``), pointing at the package copy."""
    if not path or "<UDIM>" in path:
        return path
    resolved = Path(path) if os.path.isabs(path) else (src.parent / path)
    try:
        resolved = resolved.resolve()
    except OSError:
        return path
    new = where.get(resolved)
    if new is None:
        return path  # not a file of the ruin (unresolved): left as authored
    rel = Path(os.path.relpath(new, target.parent)).as_posix()
    return rel if rel.startswith("..") else "./" + rel


def _flatten(ruin: Path, dst: Path) -> PackageResult:
    """The composed ruin as one layer, all samples kept, with its textures beside it."""
    from pxr import Usd

    from ruinkit.preview.export import _anchor_sampled_assets, _relink_assets

    stage = Usd.Stage.Open(str(ruin))
    flat = stage.Flatten()
    _anchor_sampled_assets(stage, flat)
    result = PackageResult(dst, "flatten")
    name = f"{ruin.stem}.usdc"
    used = _relink_assets(flat, dst)  # absolute paths of the textures, for now relative from dst
    tex_dir = dst / "textures"
    where = {}
    taken = set()
    for k, f in enumerate(sorted(used)):
        name_k = Path(f).name if Path(f).name not in taken else f"{k:03d}_{Path(f).name}"
        taken.add(name_k)
        target = tex_dir / name_k
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(f, target)
        where[Path(f).resolve()] = target
        result.assets.append(target.relative_to(dst).as_posix())
    from pxr import UsdUtils

    UsdUtils.ModifyAssetPaths(flat, lambda p: _remap(p, dst / name, dst / name, where))
    if not flat.Export(str(dst / name)):
        raise RuinkitError(f"cannot write {dst / name}")
    result.layers.append(name)
    return result

"""``ruinkit export``: the ruin at one moment (or its whole time range) as one file.

- ``.usd`` / ``.usda`` / ``.usdc``: ``Usd.Stage.Flatten()`` of the composed ruin; without
  ``animated`` every time-sampled attribute is replaced by its value at the year (a static
  layer), with it the samples stay. Asset paths (textures) are made relative to the output
  file when they lie beside or below it, absolute otherwise, so the file opens from anywhere.
- ``.usdz``: the same layer packaged with its textures (``UsdUtils.CreateNewUsdzPackage``).
- ``.glb`` / ``.gltf`` / ``.obj``: through trimesh, one node per mesh prim (and material
  subset) with the world transform of that year baked into the vertices, PBR materials with
  base colour and texture (packed in ``.glb``; files beside ``.gltf``/``.obj``), vertex colours
  where ``displayColor`` or moss vary over the surface (over a texture, moss is a COLOR_0
  factor the texture is multiplied by); PointInstancer leaves expanded into
  geometry, ivy stems as crossed ribbons. glTF is Y-up in metres: Z-up stages are rotated and
  scaled to that unless ``keep_axes``; OBJ follows the same convention.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ruinkit.errors import RuinkitError
from ruinkit.progress import Progress, ProgressCallback

USD_SUFFIXES = (".usd", ".usda", ".usdc", ".usdz")
MESH_SUFFIXES = (".glb", ".gltf", ".obj")
SUFFIXES = USD_SUFFIXES + MESH_SUFFIXES

# Z-up (USD row-vector convention p @ M) -> Y-up: (x, y, z) -> (x, z, -y)
Z_TO_Y = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float64)


@dataclass
class ExportResult:
    output: Path
    year: float | None
    timecode: float | None
    nodes: int = 0
    vertices: int = 0
    triangles: int = 0
    textures: list[str] = field(default_factory=list)
    animated: bool = False


def _check_output(path: Path, source: Path) -> Path:
    from ruinkit.layers import check_writable

    if path.suffix.lower() not in SUFFIXES:
        raise RuinkitError(f"unknown export type {path.suffix or '(none)'!r} for {path.name}; use one of "
                           + ", ".join(SUFFIXES))
    if path.exists() and source.exists() and path.resolve() == source.resolve():
        raise RuinkitError("the export would overwrite the ruin itself; choose another path")
    check_writable(path)
    return path


def export(ruin: str | Path, output: str | Path, *, year: float | None = None, animated: bool = False,
           keep_axes: bool = False, progress: ProgressCallback | None = None) -> ExportResult:
    """Write the ruin at ``year`` (default 0) into ``output``; the type follows the suffix."""
    from ruinkit.preview.frames import check_year, open_ruin, timeline_of

    output = _check_output(Path(output), Path(ruin))
    suffix = output.suffix.lower()
    if animated and suffix not in USD_SUFFIXES:
        raise RuinkitError(f"--animated needs a USD output (.usd, .usda, .usdc, .usdz), not {suffix}")
    if animated and year is not None:
        raise RuinkitError("--animated keeps the whole time range; leave out --time")
    stage = open_ruin(ruin)
    timeline = timeline_of(stage)
    y = None if animated else check_year(0.0 if year is None else float(year), timeline)
    tc = None if y is None else float(timeline.timecode(y))
    task = Progress(progress).task(f"exporting {output.name}", total=1)
    if suffix in USD_SUFFIXES:
        result = export_usd(stage, output, tc, year=y)
    else:
        result = export_mesh(stage, output, tc, year=y, keep_axes=keep_axes)
    task.advance()
    task.close()
    return result


# --------------------------------------------------------------------------------------------
# USD


def flatten_at(stage, timecode: float | None):
    """The flattened stage as an Sdf.Layer; with ``timecode``, every sampled attribute baked to it."""
    from pxr import Sdf, Usd

    flat = stage.Flatten()
    if timecode is None:
        _anchor_sampled_assets(stage, flat)
        return flat
    tc = Usd.TimeCode(timecode)
    sampled: list[Sdf.Path] = []

    def visit(path):
        if path.IsPropertyPath():
            spec = flat.GetPropertyAtPath(path)
            if isinstance(spec, Sdf.AttributeSpec) and flat.GetNumTimeSamplesForPath(path):
                sampled.append(path)

    flat.Traverse(Sdf.Path.absoluteRootPath, visit)
    values = []
    for path in sampled:
        attr = stage.GetAttributeAtPath(path)
        values.append(_anchored(attr.Get(tc)) if attr else None)
    with Sdf.ChangeBlock():
        for path, value in zip(sampled, values):
            spec = flat.GetAttributeAtPath(path)
            spec.ClearInfo("timeSamples")
            if value is not None:
                spec.default = value
        flat.ClearStartTimeCode()
        flat.ClearEndTimeCode()
    return flat


def _anchored(value):
    """An asset value as its resolved, absolute path (a time-sampled asset path read from the
    composed stage is relative to the layer that wrote it, not to the flattened file)."""
    from pxr import Sdf

    if isinstance(value, Sdf.AssetPath) and value.resolvedPath:
        return Sdf.AssetPath(value.resolvedPath)
    return value


def _anchor_sampled_assets(stage, flat) -> None:
    """Flatten leaves time-sampled asset paths as authored: anchor them (``--animated``)."""
    from pxr import Sdf, Usd

    edits = []

    def visit(path):
        if path.IsPropertyPath():
            spec = flat.GetAttributeAtPath(path)
            if isinstance(spec, Sdf.AttributeSpec) and spec.typeName == Sdf.ValueTypeNames.Asset \
                    and flat.GetNumTimeSamplesForPath(path):
                edits.append(path)

    flat.Traverse(Sdf.Path.absoluteRootPath, visit)
    resolved = []
    for path in edits:
        attr = stage.GetAttributeAtPath(path)
        resolved.append([(t, _anchored(attr.Get(Usd.TimeCode(t)))) for t in flat.ListTimeSamplesForPath(path)])
    with Sdf.ChangeBlock():
        for path, samples in zip(edits, resolved):
            for t, value in samples:
                flat.SetTimeSample(path, t, value)


def _relative_asset(resolved: str, out_dir: Path, outside: bool):
    """``resolved`` as an asset path relative to ``out_dir`` (``./x`` below it, ``../x`` beside
    it when ``outside``), or None to leave it as it is."""
    from pxr import Sdf

    rel = Path(os.path.relpath(resolved, out_dir)).as_posix()
    if not rel.startswith(".."):
        return Sdf.AssetPath("./" + rel)
    return Sdf.AssetPath(rel) if outside else None


def _relink_assets(layer, out_dir: Path, outside: bool = True) -> list[str]:
    """Asset paths relative to ``out_dir`` (also for files outside it, with ``..``, unless not
    ``outside``: a written file holds no absolute paths and moves with its textures); returns
    the files used."""
    from pxr import Sdf

    used: list[str] = []
    edits = []

    def visit(path):
        if not path.IsPropertyPath():
            return
        spec = layer.GetAttributeAtPath(path)
        if not isinstance(spec, Sdf.AttributeSpec) or spec.typeName not in (Sdf.ValueTypeNames.Asset,):
            return
        value = spec.default
        if isinstance(value, Sdf.AssetPath) and value.path:
            resolved = value.resolvedPath or value.path
            if os.path.isabs(resolved) and Path(resolved).exists():
                used.append(resolved)
                new = _relative_asset(resolved, out_dir, outside)
                if new is not None:
                    edits.append((spec, new))

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    for spec, value in edits:
        spec.default = value
    sample_edits = []

    def visit_samples(path):
        if path.IsPropertyPath() and layer.GetNumTimeSamplesForPath(path):
            spec = layer.GetAttributeAtPath(path)
            if isinstance(spec, Sdf.AttributeSpec) and spec.typeName == Sdf.ValueTypeNames.Asset:
                for t in layer.ListTimeSamplesForPath(path):
                    v = layer.QueryTimeSample(path, t)
                    if isinstance(v, Sdf.AssetPath) and os.path.isabs(v.path) and Path(v.path).exists():
                        used.append(v.path)
                        new = _relative_asset(v.path, out_dir, outside)
                        if new is not None:
                            sample_edits.append((path, t, new))

    layer.Traverse(Sdf.Path.absoluteRootPath, visit_samples)
    for path, t, value in sample_edits:
        layer.SetTimeSample(path, t, value)
    return sorted(set(used))


def export_usd(stage, output: Path, timecode: float | None, year: float | None = None) -> ExportResult:
    from pxr import Sdf, UsdUtils

    flat = flatten_at(stage, timecode)
    data = dict(flat.customLayerData)
    record = dict(data.get("ruinkit", {}))
    record["export"] = {"year": -1.0 if year is None else float(year), "animated": timecode is None}
    data["ruinkit"] = record
    flat.customLayerData = data
    suffix = output.suffix.lower()
    output.parent.mkdir(parents=True, exist_ok=True)
    result = ExportResult(output, year, timecode, animated=timecode is None)
    if suffix == ".usdz":
        with tempfile.TemporaryDirectory(prefix=".ruinkit-usdz-", dir=output.parent) as tmp:
            inner = Path(tmp) / f"{output.stem}.usdc"
            result.textures = _relink_assets(flat, Path(tmp), outside=False)  # the package takes them in
            if not flat.Export(str(inner)):
                raise RuinkitError(f"USD could not write {inner}")
            staged = Path(tmp) / output.name
            if not UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(inner)), str(staged)):
                raise RuinkitError(f"could not package {output}")
            shutil.move(str(staged), str(output))
        return result
    result.textures = _relink_assets(flat, output.parent.resolve())
    tmp = output.with_name(f".{output.stem}.tmp{output.suffix}")
    if not flat.Export(str(tmp)):
        raise RuinkitError(f"USD could not write {output}")
    tmp.replace(output)
    return result


# --------------------------------------------------------------------------------------------
# glTF / OBJ through trimesh


def _curve_ribbons(curve) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two crossed quads per curve segment: (vertices (v, 3), faces (f, 3), colours (v, 3))."""
    ends = np.cumsum(curve.counts)
    valid = np.ones(len(curve.points), bool)
    valid[ends - 1] = False
    i0 = np.nonzero(valid)[0]
    p0, p1 = curve.points[i0], curve.points[i0 + 1]
    t = p1 - p0
    tl = np.linalg.norm(t, axis=1, keepdims=True)
    ok = (tl[:, 0] > 1e-12) & (np.maximum(curve.widths[i0], curve.widths[i0 + 1]) > 0)
    i0, p0, p1, t = i0[ok], p0[ok], p1[ok], t[ok] / tl[ok]
    helper = np.where(np.abs(t[:, 2:3]) < 0.9, np.array([[0, 0, 1.0]]), np.array([[1.0, 0, 0]]))
    a = np.cross(t, helper)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.cross(t, a)
    verts, faces, cols = [], [], []
    w0, w1 = curve.widths[i0][:, None] / 2, curve.widths[i0 + 1][:, None] / 2
    n = len(i0)
    for side in (a, b):
        quad = np.stack([p0 - side * w0, p0 + side * w0, p1 + side * w1, p1 - side * w1], axis=1)  # (n, 4, 3)
        base = len(verts) * 4 * n
        idx = base + np.arange(n)[:, None] * 4
        faces.append(np.concatenate([idx + [0, 1, 2], idx + [0, 2, 3]]))
        verts.append(quad.reshape(-1, 3))
        c = curve.colors[i0]
        cols.append(np.repeat(c, 4, axis=0))
    return np.concatenate(verts), np.concatenate(faces), np.concatenate(cols)


def _axes(stage, keep_axes: bool) -> np.ndarray:
    from pxr import UsdGeom

    m = np.eye(3)
    if keep_axes:
        return m
    if UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z:
        m = Z_TO_Y.copy()
    return m * float(UsdGeom.GetStageMetersPerUnit(stage) or 1.0)


def scene_meshes(stage, timecode: float, keep_axes: bool = False) -> list[tuple[str, object]]:
    """(node name, trimesh.Trimesh) for everything drawn at ``timecode``, world space of that time."""
    import trimesh
    from PIL import Image

    from ruinkit.preview.scene_data import SceneReader

    data = SceneReader(stage).read(timecode)
    if data.is_empty():
        raise RuinkitError("nothing to export: the stage has no visible meshes, curves or point instancers")
    axes = _axes(stage, keep_axes)
    images: dict[str, object] = {}
    materials: dict[tuple, object] = {}
    out = []

    def material(piece, with_texture):
        key = (piece.material, piece.texture if with_texture else None)
        if key not in materials:
            image = None
            if with_texture:
                if piece.texture not in images:
                    images[piece.texture] = Image.open(piece.texture).convert("RGB")
                image = images[piece.texture]
            color = [float(c) for c in piece.diffuse] + [float(piece.opacity)]
            name = Path(piece.material).name if piece.material else "default"
            materials[key] = trimesh.visual.material.PBRMaterial(
                name=name, baseColorFactor=[1, 1, 1, 1] if image is not None else color,
                baseColorTexture=image, metallicFactor=0.0, roughnessFactor=0.8)
        return materials[key]

    for piece in data.all_meshes():
        if not len(piece.triangles):
            continue
        points = piece.points @ axes
        colors = piece.shaded_colors().reshape(-1, 3)
        uniform = np.allclose(colors, np.asarray(piece.diffuse, np.float32), atol=1e-4)
        if piece.texture and piece.corner_uvs is not None:
            verts = points[piece.triangles].reshape(-1, 3)
            faces = np.arange(len(verts)).reshape(-1, 3)
            visual = trimesh.visual.TextureVisuals(uv=piece.corner_uvs.reshape(-1, 2), material=material(piece, True))
            if piece.corner_moss is not None and piece.corner_moss.max() > 0:
                # moss over a texture: glTF multiplies COLOR_0 into the base colour texture, so
                # the mix c = tex + (moss - tex) * f becomes tex * ((1 - f) + f * moss / mean(tex)),
                # exact where the texture shows its mean colour
                mean = _mean_linear(images[piece.texture]) * np.asarray(piece.corner_colors[0, 0], np.float64)
                f = piece.corner_moss.reshape(-1, 1).astype(np.float64)
                factor = (1.0 - f) + f * np.asarray(piece.moss_color, np.float64) / np.maximum(mean, 1e-3)
                rgba = np.concatenate([np.clip(factor, 0, 1) * 255, np.full((len(factor), 1), 255)], axis=1)
                visual.vertex_attributes["color"] = rgba.round().astype(np.uint8)
        else:
            used = np.unique(piece.triangles)
            remap = np.full(len(points), -1, np.int64)
            remap[used] = np.arange(len(used))
            verts, faces = points[used], remap[piece.triangles]
            if uniform:
                visual = trimesh.visual.TextureVisuals(material=material(piece, False))
            else:
                vc = np.zeros((len(verts), 3), np.float32)
                vc[faces.ravel()] = colors
                rgba = np.concatenate([np.clip(vc, 0, 1) * 255, np.full((len(vc), 1), 255)], axis=1)
                visual = trimesh.visual.ColorVisuals(vertex_colors=rgba.round().astype(np.uint8))
        out.append((piece.path, trimesh.Trimesh(verts, faces, visual=visual, process=False)))
    for curve in data.curves:
        if len(curve.points) < 2:
            continue
        verts, faces, cols = _curve_ribbons(curve)
        if not len(faces):
            continue
        rgba = np.concatenate([np.clip(cols, 0, 1) * 255, np.full((len(cols), 1), 255)], axis=1)
        out.append((curve.path, trimesh.Trimesh(verts @ axes, faces,
                                                visual=trimesh.visual.ColorVisuals(vertex_colors=rgba.round().astype(np.uint8)),
                                                process=False)))
    return out


def _mean_linear(image) -> np.ndarray:
    """(3,) the mean linear colour of a PIL image in sRGB."""
    a = np.asarray(image.convert("RGB").resize((64, 64)), np.float64) / 255.0
    return (a ** 2.2).reshape(-1, 3).mean(axis=0)


def export_mesh(stage, output: Path, timecode: float, year: float | None = None, keep_axes: bool = False) -> ExportResult:
    import trimesh

    meshes = scene_meshes(stage, timecode, keep_axes)
    scene = trimesh.Scene()
    for name, mesh in meshes:
        scene.add_geometry(mesh, node_name=name, geom_name=name)
    result = ExportResult(output, year, timecode, nodes=len(meshes),
                          vertices=int(sum(len(m.vertices) for _, m in meshes)),
                          triangles=int(sum(len(m.faces) for _, m in meshes)))
    suffix = output.suffix.lower()
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = output.with_name(f".{output.stem}.tmp{output.suffix}")
    if suffix == ".glb":
        tmp.write_bytes(scene.export(file_type="glb"))
        tmp.replace(output)
    elif suffix == ".gltf":
        files = scene.export(file_type="gltf", merge_buffers=True)
        _write_files(files, output, "model.gltf")
    else:
        from trimesh.exchange.obj import export_obj

        text, extra = export_obj(scene, include_texture=True, return_texture=True, mtl_name=f"{output.stem}.mtl")
        _write_files(dict(extra), output, None)
        tmp.write_text(text)
        tmp.replace(output)
    return result


def _write_files(files: dict, output: Path, main_name: str | None) -> None:
    """Write trimesh's {name: bytes} next to ``output``; ``main_name`` becomes ``output`` itself."""
    for name, blob in files.items():
        target = output if name == main_name else output.parent / name
        tmp = target.with_name(f".{target.name}.tmp")
        tmp.write_bytes(blob if isinstance(blob, (bytes, bytearray)) else str(blob).encode())
        tmp.replace(target)

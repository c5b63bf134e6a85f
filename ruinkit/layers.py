"""Processor layers: creation with the metadata every layer carries, and atomic writes.

Every layer ruinkit writes carries ``timeCodesPerSecond`` and ``framesPerSecond`` (USD
retimes a sublayer without them as 24 fps), the stage's ``upAxis``, ``metersPerUnit``,
``kilogramsPerUnit`` and ``defaultPrim`` (so one layer opens alone with the right units) and a ``customLayerData["ruinkit"]`` record of
who wrote it with which parameters, so a ruin explains itself. Nothing time- or
machine-dependent goes into a layer: the same inputs give the same bytes.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from pxr import Sdf, Vt

from ruinkit.errors import RuinkitError
from ruinkit.timeline import Timeline
from ruinkit.tokens import LAYER_DATA_KEY


_VECTOR_ARRAYS = {2: Vt.Vec2dArray, 3: Vt.Vec3dArray, 4: Vt.Vec4dArray}


def plain_value(value: Any) -> Any:
    """A parameter value as something a USD dictionary holds (tuples become lists)."""
    if isinstance(value, dict):
        return {str(k): plain_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        items = [plain_value(v) for v in value]
        if items and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in items):
            return Vt.DoubleArray([float(v) for v in items])
        if all(isinstance(v, str) for v in items):
            return Vt.StringArray(items)
        rows = {len(v) if isinstance(v, Vt.DoubleArray) else 0 for v in items}
        if len(rows) == 1 and (n := rows.pop()) in _VECTOR_ARRAYS:  # points: a Vec3dArray
            return _VECTOR_ARRAYS[n].FromNumpy(np.array([list(v) for v in items], np.float64))
        return Vt.StringArray([repr(v) for v in value])  # anything else: readable, if not typed
    if value is None:
        return ""
    return value


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()  # what open() would give; mkstemp makes 0600


def new_layer(timeline: Timeline, record: Mapping[str, Any], ext: str = ".usdc") -> Sdf.Layer:
    """An anonymous layer with the timing metadata and the ``ruinkit`` record."""
    layer = Sdf.Layer.CreateAnonymous(ext)
    set_timing(layer, timeline)
    data = dict(layer.customLayerData)
    data[LAYER_DATA_KEY] = plain_value(dict(record))
    layer.customLayerData = data
    return layer


def set_timing(layer: Sdf.Layer, timeline: Timeline) -> None:
    layer.timeCodesPerSecond = timeline.fps
    layer.framesPerSecond = timeline.fps
    layer.startTimeCode = timeline.start
    layer.endTimeCode = timeline.end


STAGE_METADATA = ("upAxis", "metersPerUnit", "kilogramsPerUnit")


def copy_stage_metadata(root: Sdf.Layer, layer: Sdf.Layer) -> None:
    """Make ``layer`` self-describing: the ruin root's upAxis, metersPerUnit and
    kilogramsPerUnit, and its defaultPrim where the layer has that prim, so the layer opens,
    sublayers or references alone with the right units (timing comes from :func:`new_layer`)."""
    for key in STAGE_METADATA:
        if root.pseudoRoot.HasInfo(key):
            layer.pseudoRoot.SetInfo(key, root.pseudoRoot.GetInfo(key))
    if root.defaultPrim and layer.GetPrimAtPath(Sdf.Path.absoluteRootPath.AppendChild(root.defaultPrim)):
        layer.defaultPrim = root.defaultPrim


def layer_record(layer: Sdf.Layer) -> dict:
    """The ``ruinkit`` record of a layer (empty when it has none)."""
    return dict(layer.customLayerData.get(LAYER_DATA_KEY, {}))


def relative_path(target: str | Path, start_dir: str | Path) -> str:
    """``target`` relative to ``start_dir``, with forward slashes (USD asset paths)."""
    return Path(os.path.relpath(Path(target).resolve(), Path(start_dir).resolve())).as_posix()


def check_writable(path: Path) -> None:
    """Fail early, before any work, if ``path`` cannot be created."""
    folder = path.parent
    probe_dir = folder
    while not probe_dir.exists():
        probe_dir = probe_dir.parent
    if not os.access(probe_dir, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise RuinkitError(f"cannot write {path}: permission denied")
    if path.exists() and path.is_dir():
        raise RuinkitError(f"cannot write {path}: it is a folder")


def write_failure(path: Path, detail: str = "") -> RuinkitError:
    """The one-line reason a write failed: USD says only "failed to save"; the disk says why."""
    import resource
    import shutil

    folder = Path(path).parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        free = None
    if free is not None and free < 1 << 20:
        return RuinkitError(f"no space left on device writing {path}; free some space or write elsewhere")
    soft, _ = resource.getrlimit(resource.RLIMIT_FSIZE)
    if soft != resource.RLIM_INFINITY:
        return RuinkitError(f"file too large writing {path}: the file-size limit (ulimit -f) is {soft} bytes; "
                            "raise it or write elsewhere")
    if len(Path(path).name.encode()) > 255 or len(str(path).encode()) > 4000:
        return RuinkitError(f"the file name {path} is too long for this file system; shorten the output path")
    return RuinkitError(f"USD could not write {path}" + (f" ({detail})" if detail else ""))


def export(layer: Sdf.Layer, path: Path) -> None:
    """Export ``layer`` to ``path`` (inside a folder no reader uses yet), with a clear error."""
    from pxr import Tf

    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        ok = layer.Export(str(path))
    except Tf.ErrorException as exc:
        path.unlink(missing_ok=True)
        raise write_failure(path, " ".join(str(exc).split())[-200:]) from None
    if not ok:
        path.unlink(missing_ok=True)
        raise write_failure(path)
    os.chmod(path, _FILE_MODE)


def export_to_temp(layer: Sdf.Layer, final: Path) -> Path:
    """Export ``layer`` next to ``final`` under a temporary name; return that name.

    The caller renames it into place, so readers never see half a file.
    """
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{final.stem}.", suffix=final.suffix, dir=final.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        export(layer, tmp_path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    return tmp_path


def write_text_atomic(path: Path, text: str) -> None:
    write_bytes_atomic(path, text.encode())


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``path`` through a temporary file and a rename: readers never see half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise

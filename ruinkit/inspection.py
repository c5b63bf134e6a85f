"""What a ruin holds: its layers, who wrote each, what each added, its time range."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from pxr import Sdf, Usd

from ruinkit.errors import RuinkitError
from ruinkit.layers import layer_record
from ruinkit.pipeline import open_base


@dataclass
class LayerSummary:
    path: str
    processor: str | None
    version: str | None
    seed: int | None
    prims_defined: int = 0
    prims_over: int = 0
    time_sampled_attributes: int = 0
    time_samples: int = 0
    types: Counter = field(default_factory=Counter)
    size_bytes: int = 0
    shards: int = 0  # per-block payload files of this layer (counted into the figures above)


@dataclass
class RuinSummary:
    root: str
    start: float
    end: float
    fps: float
    years: float | None
    layers: list[LayerSummary]

    def lines(self) -> list[str]:
        out = [f"ruin {self.root}",
               f"time codes {self.start:g}..{self.end:g} at {self.fps:g} fps"
               + (f", {self.years:g} years" if self.years else "")]
        for s in self.layers:
            who = f"{s.processor} {s.version} (seed {s.seed})" if s.processor else "base scene"
            types = ", ".join(f"{n} {t}" for t, n in s.types.most_common(6))
            out.append(f"  {s.path}: {who}")
            out.append(f"    {s.prims_defined} prims defined ({types or 'none'}), {s.prims_over} overrides, "
                       f"{s.time_sampled_attributes} animated attributes, {s.time_samples} time samples, "
                       f"{s.size_bytes / 1024:.1f} KiB"
                       + (f", in {s.shards} block shards" if s.shards else ""))
        return out


def summarise_layer(layer: Sdf.Layer, shown_path: str) -> LayerSummary:
    rec = layer_record(layer)
    s = LayerSummary(shown_path, rec.get("processor"), rec.get("processorVersion"), rec.get("seed"))
    real = layer.realPath
    s.size_bytes = Path(real).stat().st_size if real and Path(real).exists() else 0

    def visit(path: Sdf.Path) -> None:
        if path.IsPrimPath():
            spec = layer.GetPrimAtPath(path)
            if spec is None:
                return
            if spec.specifier == Sdf.SpecifierDef:
                s.prims_defined += 1
                s.types[spec.typeName or "untyped"] += 1
            else:
                s.prims_over += 1
        elif path.IsPropertyPath():
            n = layer.GetNumTimeSamplesForPath(path)
            if n:
                s.time_sampled_attributes += 1
                s.time_samples += n

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    return s


def _add_shards(summary: LayerSummary, layer: Sdf.Layer) -> None:
    """Fold the layer's payload shards (``<layer>/<block>.usdc``, :mod:`ruinkit.shards`) into its summary."""
    folder = Path(layer.realPath).with_suffix("") if layer.realPath else None
    if folder is None or not folder.is_dir():
        return
    for f in sorted(folder.glob("block_*.usd*")):
        part = summarise_layer(Sdf.Layer.FindOrOpen(str(f)), str(f))
        summary.shards += 1
        summary.size_bytes += part.size_bytes
        summary.prims_defined += part.prims_defined
        summary.prims_over += part.prims_over
        summary.time_sampled_attributes += part.time_sampled_attributes
        summary.time_samples += part.time_samples
        summary.types.update(part.types)


def inspect_ruin(path: str | Path, contain: bool = False) -> RuinSummary:
    """``contain=True`` opens ``path`` in a child process first (see ruinkit.contain)."""
    root = open_base(path, contain=contain)
    try:
        stage = Usd.Stage.Open(root)
    except Exception as exc:  # composition errors surface as Tf.ErrorException
        raise RuinkitError(f"cannot open {path}: {exc}") from None
    data = dict(root.customLayerData.get("ruinkit", {}))
    years = dict(data.get("timeline", {})).get("years")
    layers = []
    for sub in root.subLayerPaths:
        lyr = Sdf.Layer.FindOrOpenRelativeToLayer(root, sub)
        if lyr is None:
            raise RuinkitError(f"{path}: sublayer {sub} is missing")
        summary = summarise_layer(lyr, sub)
        _add_shards(summary, lyr)
        layers.append(summary)
    return RuinSummary(str(path), stage.GetStartTimeCode(), stage.GetEndTimeCode(),
                       stage.GetTimeCodesPerSecond(), years, layers)

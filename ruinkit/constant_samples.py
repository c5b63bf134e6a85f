"""Time samples that never change become defaults, so viewers see the attribute as static.

A viewer's scene delegate re-reads every attribute that *might* vary in time on every frame
(``Usd.Attribute.ValueMightBeTimeVarying``): a fragment whose points are sampled at 40 times
with the same value costs as much per frame as one that moves. Processors write what they
compute; this pass, run by the pipeline on each processor layer before it is written, turns
an attribute whose samples in that layer are all equal into a default with that value.

Value resolution is unchanged: within one layer time samples beat the default (we replace
both), and across layers the strongest layer with any opinion (default or samples) wins, so
the folded default still beats weaker layers' samples and still loses to stronger ones. A
constant stays the same constant under any layer offset (retiming) and vanishes with its
layer when the layer is muted, as its samples did. The one difference is at the *Default* time
code (``attr.Get()`` without a time), which reads defaults only: it now gives the constant.
"""

from __future__ import annotations

from pxr import Sdf


def fold_constant_samples(layer: Sdf.Layer) -> list[str]:
    """Replace every attribute's all-equal time samples in ``layer`` by a default; return the
    folded attribute paths (in traversal order)."""
    folded: list[str] = []
    if not layer.ListAllTimeSamples():
        return folded
    candidates: list[Sdf.Path] = []

    def visit(path: Sdf.Path) -> None:
        if path.IsPropertyPath() and layer.GetNumTimeSamplesForPath(path):
            candidates.append(path)

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    with Sdf.ChangeBlock():
        for path in candidates:
            spec = layer.GetAttributeAtPath(path)
            if spec is None:
                continue
            samples = spec.GetInfo("timeSamples")
            values = iter(samples.values())
            first = next(values)
            if not all(_same(first, v) for v in values):
                continue
            spec.ClearInfo("timeSamples")
            if isinstance(first, Sdf.ValueBlock):
                spec.default = Sdf.ValueBlock()
            else:
                spec.default = first
            folded.append(str(path))
    return folded


def _same(a, b) -> bool:
    if type(a) is not type(b):
        return False
    try:
        return bool(a == b)
    except (TypeError, ValueError):  # values without a plain equality: keep them sampled
        return False

"""Never-changing time samples become defaults, and composed values stay what they were."""

from __future__ import annotations

import json

from pxr import Sdf, Usd, Vt

import ruinkit
from ruinkit.constant_samples import fold_constant_samples
from ruinkit.pipeline import layers_dir, run_record_path

from ruin_test_processors import ALL

TIMES = [0.0, 3.0, 5.5, 10.0, 20.0, 24.0, 30.0]


def _attr(layer, prim, name, type_=Sdf.ValueTypeNames.Double, samples=None, default=None):
    spec = Sdf.CreatePrimInLayer(layer, prim)
    spec.specifier = Sdf.SpecifierDef if layer.identifier.endswith("base.usda") else spec.specifier
    attr = spec.attributes.get(name) or Sdf.AttributeSpec(spec, name, type_)
    for t, v in (samples or {}).items():
        layer.SetTimeSample(attr.path, t, v)
    if default is not None:
        attr.default = default
    return attr


def _layers():
    """base (varying samples) < mid (constant samples: the one folded) < top (a default on one
    attribute, constant samples on another)."""
    base = Sdf.Layer.CreateAnonymous("base.usda")
    mid = Sdf.Layer.CreateAnonymous("mid.usda")
    top = Sdf.Layer.CreateAnonymous("top.usda")
    for name in ("a", "b", "c", "d"):
        _attr(base, "/W", name, samples={0.0: 1.0, 10.0: 2.0, 20.0: 7.0})
    _attr(mid, "/W", "a", samples={0.0: 5.0, 10.0: 5.0, 20.0: 5.0})           # constant: folded
    _attr(mid, "/W", "b", samples={0.0: 5.0, 10.0: 5.0}, default=9.0)          # samples beat its default
    _attr(mid, "/W", "c", samples={0.0: 5.0, 10.0: 6.0})                       # varies: kept
    _attr(mid, "/W", "d", samples={0.0: 5.0, 20.0: 5.0})
    _attr(top, "/W", "d", default=3.0)                                          # a stronger default wins
    _attr(mid, "/W", "pts", Sdf.ValueTypeNames.Float3Array,
          samples={0.0: Vt.Vec3fArray([(1, 2, 3)]), 10.0: Vt.Vec3fArray([(1, 2, 3)])})                        # arrays too
    _attr(mid, "/W", "blocked", samples={0.0: Sdf.ValueBlock(), 10.0: Sdf.ValueBlock()})
    _attr(base, "/W", "blocked", default=4.0)
    return base, mid, top


def _stage(base, mid, top, offset=Sdf.LayerOffset()):
    root = Sdf.Layer.CreateAnonymous("root.usda")
    root.subLayerPaths = [top.identifier, mid.identifier, base.identifier]
    root.subLayerOffsets[1] = offset
    return Usd.Stage.Open(root)


def _values(stage, times=TIMES):
    prim = stage.GetPrimAtPath("/W")
    out = {}
    for attr in sorted(prim.GetAttributes(), key=lambda a: a.GetName()):
        out[attr.GetName()] = [attr.Get(Usd.TimeCode(t)) for t in times]
    return out


def test_constant_samples_become_a_default_and_composed_values_do_not_change():
    layers = _layers()
    for offset in (Sdf.LayerOffset(), Sdf.LayerOffset(offset=7.0, scale=0.5)):  # also retimed
        before = _values(_stage(*layers, offset))
        mid = Sdf.Layer.CreateAnonymous("mid2.usda")
        mid.TransferContent(layers[1])
        folded = fold_constant_samples(mid)
        assert sorted(folded) == ["/W.a", "/W.b", "/W.blocked", "/W.d", "/W.pts"]
        assert mid.GetAttributeAtPath("/W.c").GetInfo("timeSamples") == {0.0: 5.0, 10.0: 6.0}
        assert mid.GetAttributeAtPath("/W.a").default == 5.0
        assert not mid.GetAttributeAtPath("/W.b").HasInfo("timeSamples")
        assert mid.GetAttributeAtPath("/W.b").default == 5.0  # the samples' value, not the old default
        stage = _stage(layers[0], mid, layers[2], offset)
        assert _values(stage) == before
        # the folded default still beats the base's samples and still loses to top's default
        assert stage.GetPrimAtPath("/W").GetAttribute("a").Get(Usd.TimeCode(20)) == 5.0
        assert stage.GetPrimAtPath("/W").GetAttribute("d").Get(Usd.TimeCode(20)) == 3.0
        assert not stage.GetPrimAtPath("/W").GetAttribute("a").ValueMightBeTimeVarying()
        # the one change: at the Default time code the constant is now there too (it was none)
        assert stage.GetPrimAtPath("/W").GetAttribute("a").Get() == 5.0
        assert stage.GetPrimAtPath("/W").GetAttribute("blocked").Get() is None
        # muted, the folded layer takes its constants with it, as it took its samples
        stage.MuteLayer(mid.identifier)
        base_only = _stage(layers[0], Sdf.Layer.CreateAnonymous("empty.usda"), layers[2])
        assert _values(stage) == _values(base_only)


def test_a_layer_without_constant_samples_is_left_as_it_is():
    layer = Sdf.Layer.CreateAnonymous("x.usda")
    _attr(layer, "/W", "c", samples={0.0: 1.0, 1.0: 2.0})
    text = layer.ExportToString()
    assert fold_constant_samples(layer) == []
    assert layer.ExportToString() == text


def test_pipeline_folds_never_changing_samples_before_writing(small_town, tmp_path):
    """Lift with height 0 samples the same translate at the start and the end: the written
    layer holds a default instead, the run record counts it, and the ruin reads the same."""
    out = tmp_path / "out" / "town.ruin.usda"
    ruinkit.apply(small_town, out, processors=ALL, only=["lift"], settings={"lift": {"height": 0.0}})
    lift = Sdf.Layer.FindOrOpen(str(layers_dir(out) / "lift.usdc"))
    attr = lift.GetAttributeAtPath("/World/House_0.xformOp:translate:lift")
    assert not attr.HasInfo("timeSamples") and tuple(attr.default) == (0.0, 0.0, 0.0)
    record = json.loads(run_record_path(out).read_text())
    assert record["steps"][0]["folded"] == 2  # both houses
    moving = tmp_path / "moving" / "town.ruin.usda"
    ruinkit.apply(small_town, moving, processors=ALL, only=["lift"], settings={"lift": {"height": 2.0}})
    lift = Sdf.Layer.FindOrOpen(str(layers_dir(moving) / "lift.usdc"))
    assert lift.GetAttributeAtPath("/World/House_0.xformOp:translate:lift").GetInfo("timeSamples")
    assert json.loads(run_record_path(moving).read_text())["steps"][0]["folded"] == 0

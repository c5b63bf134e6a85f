"""No NaN or infinity reaches a file: ruinkit.finite on real layers, and the pipeline's refusal."""

from __future__ import annotations

import pytest
from pxr import Gf, Sdf, Vt

import ruinkit
from ruinkit.errors import RuinkitError
from ruinkit.finite import first_non_finite

NAN, INF = float("nan"), float("inf")


def _layer():
    """A layer with a value of every kind a processor writes, all finite."""
    layer = Sdf.Layer.CreateAnonymous(".usda")
    prim = Sdf.CreatePrimInLayer(layer, "/World/Thing")
    prim.specifier = Sdf.SpecifierDef

    def attr(name, tname, default=None, samples=()):
        a = Sdf.AttributeSpec(prim, name, tname)
        if default is not None:
            a.default = default
        for t, v in samples:
            layer.SetTimeSample(a.path, t, v)
        return a

    attr("f", Sdf.ValueTypeNames.Float, 1.5)
    attr("d3", Sdf.ValueTypeNames.Double3, Gf.Vec3d(1, 2, 3))
    attr("h3", Sdf.ValueTypeNames.Half3, Gf.Vec3h(1, 2, 3))
    attr("q", Sdf.ValueTypeNames.Quatf, Gf.Quatf(1, 0, 0, 0))
    attr("qd", Sdf.ValueTypeNames.Quatd, samples=[(0.0, Gf.Quatd(1, 0, 0, 0)), (5.0, Gf.Quatd(0, 1, 0, 0))])
    attr("m", Sdf.ValueTypeNames.Matrix4d, samples=[(0.0, Gf.Matrix4d(1)), (7.0, Gf.Matrix4d(2))])
    attr("pts", Sdf.ValueTypeNames.Point3fArray, samples=[(1.0, Vt.Vec3fArray([Gf.Vec3f(0, 1, 2)]))])
    attr("qs", Sdf.ValueTypeNames.QuathArray, Vt.QuathArray([Gf.Quath(1, 0, 0, 0)]))
    attr("idx", Sdf.ValueTypeNames.IntArray, Vt.IntArray([0, 1, 2]))
    attr("tok", Sdf.ValueTypeNames.Token, "linear")
    attr("tex", Sdf.ValueTypeNames.Asset, Sdf.AssetPath("./moss.png"))
    attr("tc", Sdf.ValueTypeNames.TimeCode, Sdf.TimeCode(3.0))
    Sdf.RelationshipSpec(prim, "material:binding").targetPathList.Prepend(Sdf.Path("/World/Mat"))
    variant = Sdf.VariantSetSpec(prim, "look")
    alt = Sdf.VariantSpec(variant, "old")
    Sdf.AttributeSpec(alt.primSpec, "v", Sdf.ValueTypeNames.Float).default = 2.0
    return layer, prim, alt


def test_a_finite_layer_passes():
    layer, _, _ = _layer()
    assert first_non_finite(layer) is None


@pytest.mark.parametrize("name, where, value", [
    ("f", None, NAN),
    ("d3", None, Gf.Vec3d(1, INF, 3)),
    ("h3", None, Gf.Vec3h(1, NAN, 3)),
    ("q", None, Gf.Quatf(1, 0, NAN, 0)),  # numpy reads a quaternion as an opaque object
    ("qd", 5.0, Gf.Quatd(NAN, 1, 0, 0)),
    ("m", 7.0, Gf.Matrix4d(1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, INF, 0, 1)),
    ("pts", 1.0, Vt.Vec3fArray([Gf.Vec3f(0, 1, 2), Gf.Vec3f(NAN, 0, 0)])),
    ("qs", None, Vt.QuathArray([Gf.Quath(1, 0, 0, 0), Gf.Quath(0, 0, INF, 0)])),
    ("tc", None, Sdf.TimeCode(NAN)),
    ("v", None, -INF),  # inside a variant
])
def test_every_kind_of_value_is_checked(name, where, value):
    layer, prim, alt = _layer()
    spec = (alt.primSpec if name == "v" else prim).attributes[name]
    if where is None:
        spec.default = value
    else:
        layer.SetTimeSample(spec.path, where, value)
    found = first_non_finite(layer)
    assert found is not None and found.startswith(str(spec.path))
    if where is not None:
        assert found.endswith(f"at time {where:g}")


def test_a_processor_that_computes_a_nan_writes_nothing(small_town, tmp_path):
    from ruin_test_processors import NotANumber

    out = tmp_path / "out" / "ruin.usda"
    with pytest.raises(RuinkitError, match=r"'nan' computed a non-finite value .*ruin:test:turn at time 12"):
        ruinkit.apply(small_town, out, processors={"nan": NotANumber})
    assert not out.exists()
    assert not out.parent.exists() or not any(out.parent.iterdir())  # no layer, no hidden staging left

"""The layer stack: composition, metadata, determinism, re-runs and atomic writes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from pxr import Sdf, Usd, UsdGeom

import ruinkit
from ruinkit import RuinkitError
from ruinkit.pipeline import layers_dir, run_record_path
from ruinkit.timeline import Timeline

from ruin_test_processors import ALL, Boom, Lift, Paint


def _apply(scene, out, **kw):
    kw.setdefault("processors", ALL)
    return ruinkit.apply(scene, out, **kw)


def test_root_lists_processor_layers_strongest_first_then_base(small_town, tmp_path, assert_base_untouched,
                                                              assert_valid_usd):
    snapshot = assert_base_untouched([small_town])
    out = tmp_path / "out" / "town.ruin.usda"
    _apply(small_town, out, seed=7)
    snapshot.check()
    root = Sdf.Layer.FindOrOpen(str(out))
    assert list(root.subLayerPaths) == [
        "town.ruin_layers/paint.usdc",
        "town.ruin_layers/paint.physics.usdc",
        "town.ruin_layers/lift.usdc",
        "../scene/town.usda",
    ]
    stage = Usd.Stage.Open(str(out))
    assert [Path(lyr.realPath).name for lyr in stage.GetLayerStack(includeSessionLayers=False)] == [
        "town.ruin.usda", "paint.usdc", "paint.physics.usdc", "lift.usdc", "town.usda"]
    # paint saw lift's layer: it ran on the composed result of the processors before it
    assert stage.GetPrimAtPath("/World/House_0").GetAttribute("ruin:test:sawLift").Get() == 2
    assert stage.GetPrimAtPath("/PhysicsScene").GetTypeName() == "PhysicsScene"
    assert_valid_usd(stage)


def test_root_carries_stage_metadata_and_every_layer_its_timing(small_town, tmp_path):
    out = tmp_path / "ruin.usda"
    _apply(small_town, out, timeline=Timeline(years=80, seconds=8, fps=30))
    stage = Usd.Stage.Open(str(out))
    assert UsdGeom.GetStageUpAxis(stage) == "Z"
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetDefaultPrim().GetPath() == Sdf.Path("/World")
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode(), stage.GetTimeCodesPerSecond()) == (0, 240, 30)
    assert dict(stage.GetRootLayer().customLayerData["ruinkit"]["timeline"])["yearsPerSecond"] == 10
    for f in layers_dir(out).glob("*.usdc"):
        layer = Sdf.Layer.FindOrOpen(str(f))
        assert layer.timeCodesPerSecond == 30 and layer.framesPerSecond == 30, f
    # the last year plays at the last time code: no 24 fps retiming of the sublayer
    z = stage.GetPrimAtPath("/World/House_0").GetAttribute("xformOp:translate:lift").Get(240)[2]
    assert z > 0


def test_layers_record_processor_version_parameters_and_seed(small_town, tmp_path):
    out = tmp_path / "ruin.usda"
    _apply(small_town, out, seed=11, settings={"lift": {"height": "2.5", "mode": "step"}})
    rec = dict(Sdf.Layer.FindOrOpen(str(layers_dir(out) / "lift.usdc")).customLayerData["ruinkit"])
    assert rec["processor"] == "lift" and rec["processorVersion"] == "1.2"
    assert rec["seed"] == 11 and rec["ruinkitVersion"] == ruinkit.__version__
    params = dict(rec["parameters"])
    assert params["height"] == 2.5 and params["mode"] == "step" and params["enabled"] is True
    run = json.loads(run_record_path(out).read_text())
    assert [s["processor"] for s in run["steps"]] == ["lift", "paint"]
    assert all(s["seconds"] >= 0 and s["peak_rss_mb"] > 0 for s in run["steps"])


def _layer_bytes(out):
    return {f.name: f.read_bytes() for f in sorted(layers_dir(out).glob("*.usdc"))} | {
        out.name: out.read_bytes()}


def test_same_inputs_give_identical_bytes_and_another_seed_differs(small_town, tmp_path):
    a, b, c = tmp_path / "a" / "r.usda", tmp_path / "b" / "r.usda", tmp_path / "c" / "r.usda"
    _apply(small_town, a, seed=1)
    _apply(small_town, b, seed=1)
    _apply(small_town, c, seed=2)
    assert _layer_bytes(a) == _layer_bytes(b)
    assert _layer_bytes(a)["lift.usdc"] != _layer_bytes(c)["lift.usdc"]


def test_parallel_jobs_give_the_same_layers(small_town, tmp_path):
    a, b = tmp_path / "a" / "r.usda", tmp_path / "b" / "r.usda"
    _apply(small_town, a, seed=5, jobs=1)
    _apply(small_town, b, seed=5, jobs=2)
    assert _layer_bytes(a) == _layer_bytes(b)


def test_adding_a_building_does_not_change_the_others(tmp_path):
    from conftest import write_small_town

    two = write_small_town(tmp_path / "two" / "s.usda", buildings=2)
    three = write_small_town(tmp_path / "three" / "s.usda", buildings=3)
    _apply(two, tmp_path / "o2" / "r.usda", seed=3)
    _apply(three, tmp_path / "o3" / "r.usda", seed=3)
    s2 = Usd.Stage.Open(str(tmp_path / "o2" / "r.usda"))
    s3 = Usd.Stage.Open(str(tmp_path / "o3" / "r.usda"))
    for p in ("/World/House_0", "/World/House_1"):
        a = s2.GetPrimAtPath(p).GetAttribute("xformOp:translate:lift").Get(240)
        b = s3.GetPrimAtPath(p).GetAttribute("xformOp:translate:lift").Get(240)
        assert a == b


def test_order_comes_from_dependencies_not_the_command_line(small_town, tmp_path):
    out = tmp_path / "r.usda"
    result = _apply(small_town, out, only=["paint", "lift"])
    assert [s.processor for s in result.steps] == ["lift", "paint"]


def test_only_replaces_the_named_layer_and_keeps_the_others(small_town, tmp_path):
    out = tmp_path / "r.usda"
    _apply(small_town, out, seed=1)
    lift_before = (layers_dir(out) / "lift.usdc").read_bytes()
    paint_before = (layers_dir(out) / "paint.usdc").stat().st_mtime_ns
    result = _apply(small_town, out, seed=1, only=["paint"], settings={"paint": {"color": "1,0,0"}})
    assert [(s.processor, s.kept) for s in result.steps] == [("lift", True), ("paint", False)]
    assert (layers_dir(out) / "lift.usdc").read_bytes() == lift_before
    assert (layers_dir(out) / "paint.usdc").stat().st_mtime_ns != paint_before
    root = Sdf.Layer.FindOrOpen(str(out))
    root.Reload()
    assert "town.ruin_layers" not in "".join(root.subLayerPaths)  # output is r.usda
    assert list(root.subLayerPaths)[:3] == ["r_layers/paint.usdc", "r_layers/paint.physics.usdc", "r_layers/lift.usdc"]
    params = dict(dict(Sdf.Layer.OpenAsAnonymous(str(layers_dir(out) / "paint.usdc")).customLayerData["ruinkit"])["parameters"])
    assert tuple(params["color"]) == (1.0, 0.0, 0.0)


def test_only_without_earlier_dependency_layer_is_refused(small_town, tmp_path):
    with pytest.raises(RuinkitError, match="needs 'lift'"):
        _apply(small_town, tmp_path / "r.usda", only=["paint"])


def test_skip_leaves_a_processor_out(small_town, tmp_path):
    out = tmp_path / "r.usda"
    result = _apply(small_town, out, skip=["paint"])
    assert [s.processor for s in result.steps] == ["lift"]
    with pytest.raises(RuinkitError, match="needs 'lift'"):
        _apply(small_town, tmp_path / "x.usda", skip=["lift"])


def test_failed_run_leaves_previous_outputs_intact(small_town, tmp_path):
    out = tmp_path / "r.usda"
    _apply(small_town, out, seed=1)
    before = _layer_bytes(out)
    with pytest.raises(RuinkitError, match="boom.*kaboom"):
        _apply(small_town, out, seed=2, processors={**ALL, "boom": Boom})
    assert _layer_bytes(out) == before
    assert not [p for p in out.parent.rglob(".*") if p.is_file()], "temporary files left behind"


def test_side_files_land_beside_the_layer_only_when_the_run_succeeds(small_town, tmp_path):
    out = tmp_path / "r.usda"
    _apply(small_town, out, settings={"paint": {"color": "1,0,0"}})
    swatch = layers_dir(out) / "paint_textures" / "swatch.txt"
    assert swatch.read_text() == "(1.0, 0.0, 0.0)"
    stage = Usd.Stage.Open(str(out))
    attr = stage.GetPrimAtPath("/World").GetAttribute("ruin:test:swatch")
    assert Path(attr.Get().resolvedPath) == swatch.resolve()
    with pytest.raises(RuinkitError):
        _apply(small_town, out, settings={"paint": {"color": "0,1,0"}}, processors={**ALL, "boom": Boom})
    assert swatch.read_text() == "(1.0, 0.0, 0.0)"
    assert [p.name for p in layers_dir(out).iterdir()] and not list(layers_dir(out).glob(".staging-*"))


def test_failed_first_run_leaves_no_folder(small_town, tmp_path):
    out = tmp_path / "r.usda"
    with pytest.raises(RuinkitError):
        _apply(small_town, out, processors={**ALL, "boom": Boom})
    assert not out.exists() and not layers_dir(out).exists()


def test_base_layers_are_read_only_while_processors_run(small_town, tmp_path):
    class Vandal(Lift):
        name = "vandal"

        def run(self, ctx):
            base = ctx.stage.GetRootLayer().subLayerPaths[-1]
            Sdf.Layer.Find(base).GetPrimAtPath("/World").SetInfo("comment", "defaced")

    with pytest.raises(RuinkitError):
        ruinkit.apply(small_town, tmp_path / "r.usda", processors={"vandal": Vandal})
    assert "defaced" not in small_town.read_text()
    assert Sdf.Layer.FindOrOpen(str(small_town)).permissionToEdit  # restored afterwards


def test_per_prim_schema_attribute_wins_over_global_parameter(small_town, tmp_path):
    stage = Usd.Stage.Open(str(small_town))
    stage.GetPrimAtPath("/World/House_1").CreateAttribute("ruin:test:height", Sdf.ValueTypeNames.Float).Set(50.0)
    stage.Save()
    out = tmp_path / "r.usda"
    _apply(small_town, out, settings={"lift": {"height": 1.0}})
    s = Usd.Stage.Open(str(out))
    z0 = s.GetPrimAtPath("/World/House_0").GetAttribute("xformOp:translate:lift").Get(240)[2]
    z1 = s.GetPrimAtPath("/World/House_1").GetAttribute("xformOp:translate:lift").Get(240)[2]
    assert z0 < 2 and z1 > 20


def test_per_prim_value_out_of_range_names_the_prim(small_town, tmp_path):
    stage = Usd.Stage.Open(str(small_town))
    stage.GetPrimAtPath("/World/House_1").CreateAttribute("ruin:test:height", Sdf.ValueTypeNames.Float).Set(-3.0)
    stage.Save()
    with pytest.raises(RuinkitError, match=r"/World/House_1\.ruin:test:height"):
        _apply(small_town, tmp_path / "r.usda")


def test_include_and_exclude_pick_buildings(small_town, tmp_path):
    r = _apply(small_town, tmp_path / "a.usda", include=["/World/House_1"])
    assert [b.path for b in r.scene.buildings] == ["/World/House_1"]
    r = _apply(small_town, tmp_path / "b.usda", exclude=["/World/House_1"])
    assert [b.path for b in r.scene.buildings] == ["/World/House_0"]


def test_dry_run_writes_nothing(small_town, tmp_path):
    r = _apply(small_town, tmp_path / "r.usda", dry_run=True)
    assert "lift: lift /World/House_0" in r.plan
    assert not (tmp_path / "r.usda").exists() and not layers_dir(tmp_path / "r.usda").exists()


@pytest.mark.parametrize("settings, message", [
    ({"lift": {"height": "tall"}}, r"lift\.height: 'tall' is not valid; it accepts a number in \[0, 100\]"),
    ({"lift": {"height": 500}}, r"lift\.height: 500"),
    ({"lift": {"mode": "spiral"}}, r"lift\.mode.*one of linear, step"),
    ({"lift": {"offset": "1,2"}}, r"lift\.offset.*three numbers"),
    ({"lift": {"enabled": "maybe"}}, r"lift\.enabled.*a boolean"),
    ({"lift": {"colour": 1}}, r"lift\.colour: unknown parameter; lift takes: enabled, height, mode, offset"),
    ({"nosuch": {"x": 1}}, r"unknown processor 'nosuch'"),
])
def test_bad_parameters_are_refused_before_anything_runs(small_town, tmp_path, settings, message):
    out = tmp_path / "r.usda"
    with pytest.raises(RuinkitError, match=message):
        _apply(small_town, out, settings=settings)
    assert not out.exists()


def test_output_must_not_overwrite_the_base(small_town):
    with pytest.raises(RuinkitError, match="overwrite the base"):
        _apply(small_town, small_town)


def test_y_up_scene_keeps_its_up_axis(tmp_path):
    from conftest import write_small_town

    scene = write_small_town(tmp_path / "y" / "s.usda", up="Y")
    out = tmp_path / "r.usda"
    r = _apply(scene, out)
    assert r.scene.up_axis == "Y"
    assert UsdGeom.GetStageUpAxis(Usd.Stage.Open(str(out))) == "Y"

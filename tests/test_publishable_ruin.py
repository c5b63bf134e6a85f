"""A ruin a studio can publish: NVIDIA's Omniverse Asset Validator (``usd-validation-nvidia``)
reports 0 errors and 0 failures (the one exception, a rule that cannot apply with usd-core, has
its reason below), every layer is self-describing, and muting the fracture layer takes the
physics joints with it. Cheap: one small town building, coarse fragments, all processors."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

import ruinkit  # noqa: F401  (registers the schema)
from pxr import Sdf, Usd
from ruinkit import apply

try:
    import usd_validation_nvidia as nv
except ImportError:  # the dev extra installs it
    nv = None

REPO = Path(__file__).resolve().parents[1]


def _no_materialx_registry() -> bool:
    from pxr import Sdr

    return not Sdr.Registry().GetShaderNodeByIdentifier("ND_mix_color3")


# rule -> (does this issue fall under the exception, why the rule cannot apply here)
EXCEPTIONS = {
    "UsdShadeShaderSdrCompliance": (
        lambda issue: "shaderId 'ND_" in str(issue.message) and _no_materialx_registry(),
        "usd-core ships no MaterialX shader registry plugin, so every MaterialX node id (ND_*) of "
        "the moss materials is 'not found in sdrRegistry'; a USD build with MaterialX knows them",
    ),
}


def nvidia_issues(path: Path) -> list:
    """The errors and failures the validator reports on ``path``, less the documented exceptions."""
    engine = nv.ValidationEngine()
    results = engine.validate(str(path))
    bad = []
    for issue in results.issues():
        if issue.severity not in (nv.IssueSeverity.ERROR, nv.IssueSeverity.FAILURE):
            continue
        rule = issue.rule.__name__ if issue.rule else ""
        skip = EXCEPTIONS.get(rule)
        if skip and skip[0](issue):
            continue
        bad.append(f"[{rule}] {issue.message} at {issue.at}")
    return bad


@pytest.fixture(scope="module")
def small_ruin(tmp_path_factory) -> Path:
    """A ruin of one sample building, its base stored as crate files as a studio would."""
    tmp = tmp_path_factory.mktemp("nv")
    town = REPO / "samples" / "town"
    shutil.copytree(town / "textures", tmp / "textures")
    (tmp / "buildings").mkdir()
    for src, dst in ((town / "materials.usda", tmp / "materials.usda"),
                     (town / "buildings" / "building_08.usdc", tmp / "buildings" / "building_08.usdc")):
        layer = Sdf.Layer.FindOrOpen(str(src))
        assert layer.Export(str(dst))
    out = tmp / "out" / "ruin.usda"
    apply(tmp / "buildings" / "building_08.usdc", out, settings={"fracture": {"fragmentSize": 1.5}})
    return out


@pytest.mark.skipif(nv is None, reason="usd-validation-nvidia is not installed (pip install -e .[dev])")
def test_ruin_passes_nvidia_asset_validator(small_ruin):
    assert Usd.Stage.Open(str(small_ruin)).GetPrimAtPath("/Building_08")
    bad = nvidia_issues(small_ruin)
    assert not bad, "\n".join(bad[:20])


KENNEY = Path(os.environ.get("RUINKIT_SHARED", REPO.parent / "shared")) / "assets" / "kenney-city-builder"


@pytest.mark.skipif(nv is None, reason="usd-validation-nvidia is not installed (pip install -e .[dev])")
@pytest.mark.skipif(not (KENNEY / "building-small-a.glb").exists(), reason="../shared not available")
def test_ruin_of_a_kenney_building_passes_nvidia_asset_validator(tmp_path):
    """A real kit asset (open, non-manifold, 11+ pieces), converted by our own code."""
    from ruinkit.mesh_import import write_usd_from_gltf

    scene = tmp_path / "kenney" / "building_a.usdc"
    write_usd_from_gltf(KENNEY / "building-small-a.glb", scene, scale=4.0)
    out = tmp_path / "out" / "ruin.usda"
    result = apply(scene, out, settings={"fracture": {"fragmentSize": 1.0}})
    assert result.scene.buildings and (out.parent / "ruin_layers" / "fracture.usdc").exists()
    bad = nvidia_issues(out)
    assert not bad, "\n".join(bad[:20])


def test_every_processor_layer_is_self_describing(small_ruin):
    """Opened alone, each layer says its up axis, units, default prim and timing."""
    root = Sdf.Layer.FindOrOpen(str(small_ruin))
    assert root.pseudoRoot.GetInfo("kilogramsPerUnit") == 1.0  # it holds physics (masses in kg)
    layers = sorted((small_ruin.parent / "ruin_layers").glob("*.usdc"))
    assert {p.stem for p in layers} >= {"fracture", "collapse", "collapse.physics", "ivy", "moss", "trees"}
    for path in layers:
        lyr = Sdf.Layer.FindOrOpen(str(path))
        info = {k: lyr.pseudoRoot.GetInfo(k) for k in ("upAxis", "metersPerUnit", "kilogramsPerUnit")}
        assert info == {"upAxis": "Z", "metersPerUnit": 1.0, "kilogramsPerUnit": 1.0}, path.name
        if lyr.rootPrims:  # a layer with nothing to say (no ground here: no plants) names no prim
            assert lyr.defaultPrim == "Building_08" and lyr.GetPrimAtPath("/Building_08"), path.name
        assert lyr.timeCodesPerSecond == root.timeCodesPerSecond and lyr.endTimeCode == root.endTimeCode


def _joints(stage):
    return [p for p in stage.Traverse() if p.GetTypeName() == "PhysicsFixedJoint"]


def test_muting_fracture_takes_the_joints_with_it(small_ruin):
    stage = Usd.Stage.Open(str(small_ruin))
    joints = _joints(stage)
    assert len(joints) > 10
    for j in joints:  # with fracture, every joint binds fragments that exist
        for rel in ("physics:body0", "physics:body1"):
            for t in j.GetRelationship(rel).GetTargets():
                assert stage.GetPrimAtPath(t).HasAPI("RuinFragmentAPI"), (j.GetPath(), t)
    fracture = Sdf.Layer.FindOrOpen(str(small_ruin.parent / "ruin_layers" / "fracture.usdc"))
    stage.MuteLayer(fracture.identifier)
    assert not any(p.HasAPI("RuinFragmentAPI") for p in stage.Traverse())
    assert _joints(stage) == []
    bodies = [p for p in stage.Traverse() if p.HasAPI("PhysicsRigidBodyAPI")]
    assert bodies == []


def _asset_paths(layer_file: Path) -> list[str]:
    from pxr import UsdUtils

    found = []
    UsdUtils.ModifyAssetPaths(Sdf.Layer.FindOrOpen(str(layer_file)), lambda p: found.append(p) or p)
    return found


def _look(stage) -> tuple[int, list[str]]:
    """What a viewer gets: the prims, and the texture files the shaders resolve to."""
    from pxr import UsdShade

    prims = sum(1 for _ in stage.Traverse())
    textures = []
    for p in stage.Traverse():
        if p.IsA(UsdShade.Shader):
            a = p.GetAttribute("inputs:file")
            if a and a.Get() is not None:
                textures.append(Path(a.Get().resolvedPath).name if a.Get().resolvedPath else "MISSING")
    return prims, sorted(textures)


@pytest.mark.parametrize("flatten", [False, True])
def test_package_opens_from_any_folder_with_relative_paths_only(small_ruin, tmp_path, flatten):
    import os
    import shutil

    from ruinkit.cli import main

    out = tmp_path / "pkg"
    assert main(["package", str(small_ruin), "-o", str(out)] + (["--flatten"] if flatten else [])) == 0
    files = [f for f in out.rglob("*") if f.is_file()]
    layers = [f for f in files if f.suffix in (".usda", ".usdc")]
    assert (len(layers) == 1) == flatten and any(f.suffix == ".png" for f in files)
    for f in layers:
        assert not any(os.path.isabs(p) for p in _asset_paths(f)), f
    before = _look(Usd.Stage.Open(str(small_ruin)))
    deeper = tmp_path / "a" / "b" / "c"
    deeper.mkdir(parents=True)
    shutil.move(str(out), str(deeper / "pkg"))
    root = deeper / "pkg" / (f"{small_ruin.stem}.usdc" if flatten else small_ruin.name)
    after = _look(Usd.Stage.Open(str(root)))
    assert after == before and "MISSING" not in after[1] and len(after[1]) > 5


def test_package_as_usdz(small_ruin, tmp_path):
    import zipfile

    out = tmp_path / "ruin.usdz"
    from ruinkit.package import package

    package(small_ruin, out)
    names = zipfile.ZipFile(out).namelist()
    assert names[0] == small_ruin.name and any(n.endswith(".png") for n in names)
    assert _look(Usd.Stage.Open(str(out)))[0] == _look(Usd.Stage.Open(str(small_ruin)))[0]


def test_package_refuses_a_folder_in_use(small_ruin, tmp_path):
    from ruinkit.errors import RuinkitError
    from ruinkit.package import package

    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    with pytest.raises(RuinkitError, match="not an empty folder"):
        package(small_ruin, tmp_path / "full")
    assert (tmp_path / "full" / "keep.txt").read_text() == "mine"


TOWN_SETTINGS = {"fracture": {"fragmentSize": 4.0, "maxFragments": 4}, "collapse": {"maxFallSeconds": 1.0}}


@pytest.mark.slow
@pytest.mark.skipif(nv is None, reason="usd-validation-nvidia is not installed (pip install -e .[dev])")
@pytest.mark.parametrize("shards", ["none", "block"])
def test_ruin_of_the_sample_town_passes_nvidia_asset_validator(tmp_path, shards):
    """The demo scene itself (its sample files included: crate building assets, a short
    town.usda), ruined with every processor at cheap settings, as one file per layer (the
    default for a town) and in payload shards (a city's layout: every building's materials and
    textures in a shard one folder down)."""
    out = tmp_path / "out" / "town.ruin.usda"
    result = apply(REPO / "samples" / "town" / "town.usda", out, settings=TOWN_SETTINGS, shards=shards)
    assert len(result.scene.buildings) == 9
    bad = nvidia_issues(out)
    assert not bad, "\n".join(bad[:20])

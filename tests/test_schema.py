"""The codeless schema plugin: registered on import, usable from any USD tool, in sync."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from pxr import Sdf, Usd

import ruinkit
from ruinkit.schema import SCHEMA_NAMES, plugin_dir

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", SCHEMA_NAMES)
def test_applied_api_is_registered_after_import(name):
    definition = Usd.SchemaRegistry().FindAppliedAPIPrimDefinition(name)
    assert definition is not None
    assert all(p.startswith("ruin:") for p in definition.GetPropertyNames())
    assert Usd.SchemaRegistry().GetSchemaKind(name) == Usd.SchemaKind.SingleApplyAPI


def test_applying_gives_documented_fallbacks(ruin_stage):
    prim = ruin_stage.DefinePrim("/World/House", "Xform")
    prim.ApplyAPI("RuinDestructibleAPI")
    assert prim.HasAPI("RuinDestructibleAPI")
    attr = prim.GetAttribute("ruin:destructible:method")
    assert attr.Get() == "auto" and not attr.HasAuthoredValue()
    assert "shell" in attr.GetMetadata("allowedTokens")
    assert attr.GetDocumentation()
    assert abs(prim.GetAttribute("ruin:destructible:thickness").Get() - 0.1) < 1e-6


def test_plugin_path_env_var_works_without_ruinkit():
    code = ("from pxr import Usd; import sys; "
            "d = Usd.SchemaRegistry().FindAppliedAPIPrimDefinition('RuinFragmentAPI'); "
            "sys.exit(0 if d and 'ruin:fragment:neighbors' in d.GetPropertyNames() else 1)")
    env = dict(os.environ, PXR_PLUGINPATH_NAME=str(plugin_dir()))
    assert subprocess.run([sys.executable, "-c", code], env=env, timeout=60).returncode == 0
    env.pop("PXR_PLUGINPATH_NAME")
    assert subprocess.run([sys.executable, "-c", code], env=env, timeout=60).returncode == 1


def test_generated_files_are_in_sync_with_schema_usda(tmp_path):
    sys.path.insert(0, str(REPO / "usd_schemas"))
    try:
        import build_schema
    finally:
        sys.path.pop(0)
    build_schema.build(REPO / "usd_schemas" / "schema.usda", tmp_path)
    for name in ("generatedSchema.usda", "plugInfo.json"):
        assert (tmp_path / name).read_text() == (REPO / "usd_schemas" / name).read_text(), (
            f"{name} is stale: run python usd_schemas/build_schema.py")


def test_every_schema_attribute_is_documented():
    layer = Sdf.Layer.FindOrOpen(str(plugin_dir() / "generatedSchema.usda"))
    for prim in layer.rootPrims:
        assert prim.customData.get("userDocBrief"), prim.name
        for prop in prim.properties:
            assert prop.documentation, f"{prim.name}.{prop.name}"


def test_schema_reference_doc_is_in_sync():
    sys.path.insert(0, str(REPO / "usd_schemas"))
    try:
        import build_schema
    finally:
        sys.path.pop(0)
    assert (REPO / "docs" / "schema.md").read_text() == build_schema.reference_markdown() + "\n", (
        "docs/schema.md is stale: run python usd_schemas/build_schema.py")

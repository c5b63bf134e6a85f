"""Registration of the codeless ``usd_schemas`` plugin.

USD builds its schema registry the first time it is used, so the plugin must be registered
before the first stage is opened. ``import ruinkit`` does it; outside Python, point
``PXR_PLUGINPATH_NAME`` at the ``usd_schemas`` folder instead (see docs/schema.md).
"""

from __future__ import annotations

from pathlib import Path

from pxr import Plug

SCHEMA_NAMES = (
    "RuinRoleAPI",
    "RuinDestructibleAPI",
    "RuinAnchorAPI",
    "RuinFragmentAPI",
    "RuinIvyAPI",
    "RuinMossAPI",
    "RuinGrowthAPI",
)


def plugin_dir() -> Path:
    """The folder holding plugInfo.json: inside the installed package, else the source tree."""
    here = Path(__file__).resolve().parent
    for candidate in (here / "usd_schemas", here.parent / "usd_schemas"):
        if (candidate / "plugInfo.json").is_file():
            return candidate
    raise FileNotFoundError("ruinkit's usd_schemas/plugInfo.json is missing from the installation")


def register() -> None:
    """Register the schema plugin once (a no-op if PXR_PLUGINPATH_NAME already did)."""
    if Plug.Registry().GetPluginWithName("ruinSchemas") is None:
        Plug.Registry().RegisterPlugins(str(plugin_dir()))

"""Parameter resolution: processor defaults < config file < ``--set`` < schema attributes on prims.

Everything is validated before any processor runs, so a typo never costs a half-run.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, Mapping

from ruinkit.errors import ParameterError, RuinkitError
from ruinkit.processor import Processor, Vec3

#: Top-level keys a config file may hold besides one table per processor.
RUN_KEYS = {"seed": int, "years": float, "seconds": float, "fps": float, "jobs": int,
            "include": list, "exclude": list, "only": list, "skip": list}


def parse_set(items: list[str]) -> dict[str, dict[str, str]]:
    """``["fracture.thickness=0.2", ...]`` -> ``{"fracture": {"thickness": "0.2"}}``."""
    out: dict[str, dict[str, str]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        proc, dot, name = key.strip().partition(".")
        if not sep or not dot or not proc or not name:
            raise ParameterError(f"--set {item!r}: expected PROCESSOR.PARAM=VALUE, e.g. fracture.thickness=0.2")
        out.setdefault(proc, {})[name] = value.strip()
    return out


def load_config(path: str | Path) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """Read a TOML config: returns (run settings, per-processor settings)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise RuinkitError(f"config file not found: {path}") from None
    except IsADirectoryError:
        raise RuinkitError(f"config {path} is a folder; give a .toml file") from None
    except PermissionError:
        raise RuinkitError(f"cannot read config {path}: permission denied") from None
    except OSError as exc:
        raise RuinkitError(f"cannot read config {path}: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise RuinkitError(f"config file {path} is not valid TOML: {exc}") from None
    except RecursionError:
        raise RuinkitError(f"config file {path} is nested too deeply") from None
    run, procs = {}, {}
    for key, value in data.items():
        if isinstance(value, dict):
            procs[key] = value
        elif key in RUN_KEYS:
            run[key] = _run_setting(path, key, value)
        else:
            raise ParameterError(f"config {path}: unknown setting {key!r}; top-level keys are "
                                 + ", ".join(sorted(RUN_KEYS)) + ", or a [processor] table")
    return run, procs


def _run_setting(path: Path, key: str, value: Any) -> Any:
    kind = RUN_KEYS[key]
    ok = (not isinstance(value, bool)) and (
        (kind is int and isinstance(value, int))
        or (kind is float and isinstance(value, (int, float)))
        or (kind is list and isinstance(value, list) and all(isinstance(v, str) for v in value)))
    if not ok:
        what = {int: "an integer", float: "a number", list: "a list of strings"}[kind]
        raise ParameterError(f"config {path}: {key} = {value!r} must be {what}")
    return value


def merge(*layers: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Merge per-processor settings; later ones win."""
    out: dict[str, dict[str, Any]] = {}
    for layer in layers:
        for proc, values in layer.items():
            out.setdefault(proc, {}).update(values)
    return out


def resolve(processors: Mapping[str, type[Processor]],
            settings: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Validated parameters for every processor: defaults overridden by ``settings``.

    Raises ParameterError naming the processor, the parameter and what it accepts.
    """
    for proc in settings:
        if proc not in processors:
            raise ParameterError(f"unknown processor {proc!r} in parameters; known: "
                                 + ", ".join(sorted(processors)))
    out = {}
    for name, cls in processors.items():
        values = {p.name: p.default for p in cls.params}
        known = {p.name: p for p in cls.params}
        for key, value in settings.get(name, {}).items():
            if key not in known:
                hint = ", ".join(sorted(known)) or "none"
                raise ParameterError(f"{name}.{key}: unknown parameter; {name} takes: {hint}")
            values[key] = known[key].coerce(value, f"{name}.{key}")
        out[name] = values
    return out


def _usd_to_python(value: Any) -> Any:
    if hasattr(value, "__len__") and not isinstance(value, str) and len(value) == 3:
        try:
            return Vec3(float(v) for v in value)
        except (TypeError, ValueError):
            pass
    if hasattr(value, "__len__") and not isinstance(value, str):
        return [_usd_to_python(v) for v in value]
    return value


def nearest_authored(prim, name: str, skip=()):
    """(value, prim) of the nearest authored attribute ``name`` on ``prim`` or its ancestors,
    else (None, None). Values in ``skip`` (e.g. "auto") count as not authored."""
    p = prim
    while p and p.IsValid() and not p.IsPseudoRoot():
        attr = p.GetAttribute(name)
        if attr and attr.HasAuthoredValue():
            value = attr.Get()
            if value not in skip:
                return value, p
        p = p.GetParent()
    return None, None


def resolve_for_prim(processor: Processor, prim, name: str, params: Mapping[str, Any]) -> Any:
    """``params[name]``, unless the prim or an ancestor authors the parameter's schema attribute."""
    param = processor.param(name)
    if param.schema_attr:
        value, owner = nearest_authored(prim, param.schema_attr)
        if owner is not None:
            value = _usd_to_python(value)
            if param.type is list and not isinstance(value, list):
                value = [value]
            return param.coerce(value, f"{owner.GetPath()}.{param.schema_attr}")
    return params[name]

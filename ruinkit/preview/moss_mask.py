"""How moss coverage at a year follows from what the moss layer writes: the one place that
says it, read by the preview, the exports and the report.

The moss processor writes two *static* per-corner primvars on each mesh it covers and one
time-sampled input on each moss material (so playback evaluates a handful of material
inputs, not a primvar on every fragment):

* ``primvars:ruin:moss:start`` (float[]): the year moss arrives at the corner,
* ``primvars:ruin:moss:rate`` (float[]): coverage gained per year once it has arrived,
* ``inputs:mossYear`` (float, time-sampled, linear) on the bound material: the year shown.

``coverage = clamp((mossYear - start) * rate, 0, 1)``: monotone in the year, 0 where
``rate`` is 0. Older ruins (and hand-made scenes) carry a time-sampled coverage primvar
``primvars:ruin:moss`` instead; readers still take it.
"""

from __future__ import annotations

import numpy as np

START = "primvars:ruin:moss:start"
RATE = "primvars:ruin:moss:rate"
YEAR_INPUT = "mossYear"
COVERAGE = "primvars:ruin:moss"  # time-sampled coverage (legacy, hand-made scenes)
MASK_NAMES = (START, RATE)


def coverage(start: np.ndarray, rate: np.ndarray, year) -> np.ndarray:
    """Coverage in [0, 1] at ``year`` (a number, or an array that broadcasts) from the static
    mask (arrays of one shape): float32."""
    age = np.asarray(year, np.float64) - np.asarray(start, np.float64)
    return np.clip(age * np.asarray(rate, np.float64), 0.0, 1.0).astype(np.float32)


def is_mask(name: str) -> bool:
    """Whether a property name is one of the mask primvars (not a coverage to show as it is)."""
    return name in MASK_NAMES or name.removeprefix("primvars:") in {n.removeprefix("primvars:") for n in MASK_NAMES}


def material_year(material, time) -> float | None:
    """``inputs:mossYear`` of a UsdShade.Material at ``time``, or None when it has none."""
    if not material:
        return None
    inp = material.GetInput(YEAR_INPUT)
    value = inp.Get(time) if inp else None
    return None if value is None else float(value)


def has_moss(prim) -> bool:
    """Whether a mesh prim carries moss: the static mask or a float coverage primvar."""
    return _coverage_primvar(prim) is not None or _mask(prim) is not None


def prim_coverage(prim, time, material=None) -> np.ndarray | None:
    """Per-corner (mask) or per-value (coverage primvar) moss coverage of a mesh at ``time``
    (a Usd.TimeCode or number), float32, or None when it carries none. The mask's year is its
    bound material's ``inputs:mossYear`` (``material``: that material, when the caller knows it).
    """
    from pxr import Usd, UsdShade

    time = time if isinstance(time, Usd.TimeCode) else Usd.TimeCode(float(time))
    mask = _mask(prim)
    if mask is not None:
        mat = material if material is not None else UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()[0]
        year = material_year(mat, time) if mat else None
        if year is None:
            return None
        start, rate = (np.asarray(pv.ComputeFlattened(time) or [], np.float32) for pv in mask)
        return coverage(start, rate, year) if len(start) == len(rate) else None
    pv = _coverage_primvar(prim)
    if pv is None:
        return None
    value = pv.ComputeFlattened(time)
    return None if value is None else np.clip(np.asarray(value, np.float32), 0.0, 1.0)


def _mask(prim):
    from pxr import UsdGeom

    api = UsdGeom.PrimvarsAPI(prim)
    pvs = [api.GetPrimvar(name.removeprefix("primvars:")) for name in MASK_NAMES]
    return tuple(pvs) if all(pv and pv.HasAuthoredValue() for pv in pvs) else None


def _coverage_primvar(prim):
    from pxr import Sdf, UsdGeom

    for pv in UsdGeom.PrimvarsAPI(prim).GetPrimvars():
        if is_mask(pv.GetName()):
            continue
        if "moss" in pv.GetPrimvarName().lower() and pv.GetTypeName() in (
                Sdf.ValueTypeNames.FloatArray, Sdf.ValueTypeNames.DoubleArray):
            return pv
    return None

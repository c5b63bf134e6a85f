"""Finding a NaN or an infinity in a layer before it reaches a file.

A processor that computes one has a bug or meets a case it does not handle, and a viewer
would show garbage or nothing, so the pipeline checks every layer a processor wrote. The
check reads every value the layer holds (on the town's layers a million properties and
350,000 time samples). It reads all of an attribute's samples in one call (not one call per
sample) and tests each value by its Python type: numbers, Gf vectors and quaternions directly, Vt
arrays and matrices through numpy, ranges, intervals and time codes by their parts (numpy
reads those and quaternions as opaque objects: a NaN in a quaternion used to pass), and nothing
that cannot hold a float (ints, tokens, strings, asset paths).
"""

from __future__ import annotations

import math

import numpy as np
from pxr import Gf, Sdf

__all__ = ["first_non_finite"]

_NO_FLOATS = (str, bool, int, Sdf.AssetPath, Sdf.Path, type(None))
_QUATS = (Gf.Quatf, Gf.Quath, Gf.Quatd)
#: Gf vectors and quaternions: tested in C++ by one subtraction and one comparison with 0
#: (0.5-0.8 µs; numpy 5 µs, a Python loop over the components 20 µs)
_ZEROS = {**{getattr(Gf, f"Vec{n}{t}"): getattr(Gf, f"Vec{n}{t}")(0) for n in (2, 3, 4) for t in "fdh"},
          **{q: q(0, 0, 0, 0) for q in _QUATS}}
_kinds: dict = {}  # value type -> how to test it: None (holds no float), "array" or "parts"


def _parts(value) -> list:
    """The floats of a value numpy reads as one opaque object."""
    if isinstance(value, _QUATS):
        return [value.GetReal(), *value.GetImaginary()]
    if isinstance(value, Sdf.TimeCode):
        return [value.GetValue()]
    if isinstance(value, Gf.DualQuatf | Gf.DualQuath | Gf.DualQuatd):
        return _parts(value.GetReal()) + _parts(value.GetDual())
    lo, hi = value.GetMin(), value.GetMax()  # ranges and intervals
    return list(np.ravel([lo, hi]))


def _classify(value):
    if isinstance(value, _NO_FLOATS):
        return None
    try:
        kind = np.asarray(value).dtype.kind
    except Exception:  # noqa: BLE001 - a type numpy cannot read (a dictionary, a list op)
        kind = "O"
    if kind in "fc":
        return "array"
    if kind == "O":
        try:
            _parts(value)
        except (AttributeError, TypeError):
            return None  # not a value with floats in it (a value block, a dictionary)
        return "parts"
    return None


def _finite(value) -> bool:
    kind = type(value)
    if kind is float:
        return math.isfinite(value)
    zero = _ZEROS.get(kind)
    if zero is not None:  # x - x is 0 for every finite x and NaN for NaN and both infinities
        return (value - value) == zero
    if kind not in _kinds:
        _kinds[kind] = _classify(value)
    how = _kinds[kind]
    if how is None:
        return True
    arr = np.asarray(value) if how == "array" else np.asarray(_parts(value), np.float64)
    return bool(np.isfinite(arr).all())


def first_non_finite(layer: Sdf.Layer) -> str | None:
    """The first attribute (``path`` or ``path at time T``) holding a NaN or infinity, or None."""
    bad: list[str] = []

    def visit(path: Sdf.Path) -> None:
        if bad or not path.IsPropertyPath():
            return
        attr = layer.GetAttributeAtPath(path)
        if attr is None:
            return
        if attr.HasDefaultValue() and not _finite(attr.default):
            bad.append(str(path))
        elif attr.HasInfo("timeSamples"):
            for t, value in sorted(attr.GetInfo("timeSamples").items()):
                if not _finite(value):
                    bad.append(f"{path} at time {t:g}")
                    return

    layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    return bad[0] if bad else None

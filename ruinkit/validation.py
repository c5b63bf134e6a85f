"""Validation of a stage with ``pxr.UsdValidation`` (usd-core ships no usdchecker any more) and
ruinkit's own geometry checks (the mesh rules of NVIDIA's asset validator, without that package)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pxr import Usd, UsdGeom, UsdValidation


@dataclass(frozen=True)
class Finding:
    severity: str  # "error", "warning" or "info"
    validator: str
    message: str
    where: str

    def __str__(self) -> str:
        return f"{self.severity}: [{self.validator}] {self.where}: {self.message}"


_SEVERITY = {UsdValidation.ValidationErrorType.Error: "error",
             UsdValidation.ValidationErrorType.Warn: "warning",
             UsdValidation.ValidationErrorType.Info: "info"}


def validate_stage(stage: Usd.Stage, geometry: bool = True) -> list[Finding]:
    """Run every registered validator (stage, layer and prim level, physics included) and,
    unless ``geometry`` is false, :func:`check_geometry`."""
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    found = []
    for e in errors:
        if e.HasNoError():
            continue
        sites = [s for s in e.GetSites() if s.IsValid()]
        where = ""
        if sites:
            s = sites[0]
            where = str(s.GetProperty().GetPath() if s.IsProperty() else s.GetPrim().GetPath() if s.IsPrim()
                        else s.GetLayer().identifier if s.GetLayer() else "")
        validator = e.GetValidator()
        name = str(validator.GetMetadata().name) if validator else str(e.GetName())
        message = " ".join(e.GetMessage().split())
        severity = _SEVERITY.get(e.GetType(), "info")
        if severity == "error" and _unknown_mtlx_node(name, message):
            severity = "info"  # a MaterialX node this install cannot know, not a broken stage
        found.append(Finding(severity, name, message, where))
    if geometry:
        found.extend(check_geometry(stage))
    found.sort(key=lambda f: ({"error": 0, "warning": 1, "info": 2}[f.severity], f.validator, f.where))
    return found


def _unknown_mtlx_node(validator: str, message: str) -> bool:
    """A MaterialX ``ND_*`` shader id reported unknown because this USD build has no MaterialX
    shader registry plugin (usd-core has none); hosts with MaterialX know these nodes."""
    if validator != "usdShadeValidators:ShaderSdrCompliance" or "shaderId 'ND_" not in message:
        return False
    from pxr import Sdr

    return not Sdr.Registry().GetShaderNodeByIdentifier("ND_mix_color3")


# ---------------------------------------------------------------------------------------------
# Geometry checks: what NVIDIA's asset validator checks on meshes (NormalsWindingsChecker,
# ZeroAreaFaceChecker, ValidateTopologyChecker, ExtentsChecker), plus the face-level and
# closed-solid checks a fractured ruin needs, so ``ruinkit validate`` sees the same without
# that package. Vectorised per mesh; findings are per prim, with counts in the message.

GEOMETRY = "ruinkit:geometry"
UV_LIMIT = 1.0e5  # texture coordinates beyond this lose sub-texel precision in float32


@dataclass(frozen=True)
class MeshFaces:
    """Per-face measures of a mesh (arrays over its faces with at least three corners).

    area_vec : (f, 3) vector area (Newell), in the winding's right-handed sense
    normal_dot : (f,) mean authored normal . unit face normal (nan where no normals)
    volume : signed volume when the mesh is closed and consistently wound, else None
    """

    counts: np.ndarray
    area_vec: np.ndarray
    normal_dot: np.ndarray
    volume: float | None


def mesh_faces(points, counts, indices, normals=None, interpolation: str = "faceVarying",
               normal_indices=None, left_handed: bool = False) -> MeshFaces:
    """Vector areas, winding/normal agreement and closed volume of one polygon mesh."""
    P = np.asarray(points, np.float64).reshape(-1, 3)
    counts = np.asarray(counts, np.int64)
    idx = np.asarray(indices, np.int64)
    nf = len(counts)
    face = np.repeat(np.arange(nf), counts)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    nxt = np.arange(len(idx)) + 1
    if nf:
        nxt[starts + counts - 1] = starts
    X = P[idx] - (P.mean(axis=0) if len(P) else 0.0)
    Y = X[nxt]
    cr = np.cross(X, Y)
    area_vec = np.stack([np.bincount(face, cr[:, c], minlength=nf) for c in range(3)], axis=1) / 2
    if left_handed:
        area_vec = -area_vec
    dots = np.full(nf, np.nan)
    if normals is not None and len(normals):
        N = np.asarray(normals, np.float64).reshape(-1, 3)
        if normal_indices is not None and len(normal_indices):
            N = N[np.asarray(normal_indices, np.int64)]
        corner_n = {"faceVarying": lambda: N, "uniform": lambda: N[face],
                    "vertex": lambda: N[idx], "varying": lambda: N[idx],
                    "constant": lambda: np.repeat(N[:1], len(idx), axis=0)}[interpolation]()
        ln = np.linalg.norm(area_vec, axis=1)
        unit = area_vec / np.maximum(ln, 1e-300)[:, None]
        nl = np.linalg.norm(corner_n, axis=1)
        cn = corner_n / np.maximum(nl, 1e-300)[:, None]
        dots = np.bincount(face, np.einsum("ij,ij->i", cn, unit[face]), minlength=nf) / np.maximum(counts, 1)
    volume = None
    if nf and len(idx):
        a, b = idx, idx[nxt]
        m = np.int64(len(P) + 1)
        directed = a * m + b
        undirected = np.minimum(a, b) * m + np.maximum(a, b)
        _, ucount = np.unique(undirected, return_counts=True)
        if (ucount == 2).all() and len(np.unique(directed)) == len(directed):
            volume = float(np.einsum("ij,ij->", X[starts], area_vec) / 3.0)
    return MeshFaces(counts, area_vec, dots, volume)


def check_geometry(stage: Usd.Stage, time=None) -> list[Finding]:
    """Geometry findings for every Mesh (winding vs normals, closed solids wound outward,
    degenerate faces, UV values) and every Boundable with an authored extent."""
    found: list[Finding] = []
    for prim in stage.Traverse():
        if not prim.IsA(UsdGeom.Boundable):
            continue
        if prim.IsA(UsdGeom.Mesh):
            found.extend(_check_mesh(UsdGeom.Mesh(prim)))
        if not prim.IsA(UsdGeom.PointInstancer):
            # an instancer's extent is a bound over its whole time range and its prototypes
            # (NVIDIA's ExtentsChecker leaves them out too)
            found.extend(_check_extent(UsdGeom.Boundable(prim)))
    return found


def _finding(severity, rule, prim, message) -> Finding:
    return Finding(severity, f"{GEOMETRY}:{rule}", message, str(prim.GetPath()))


def _check_mesh(mesh: UsdGeom.Mesh) -> list[Finding]:
    prim = mesh.GetPrim()
    t = Usd.TimeCode.EarliestTime()
    points = mesh.GetPointsAttr().Get(t)
    counts = mesh.GetFaceVertexCountsAttr().Get(t)
    indices = mesh.GetFaceVertexIndicesAttr().Get(t)
    if points is None or counts is None or indices is None:
        return []
    P = np.asarray(points, np.float64).reshape(-1, 3)
    C = np.asarray(counts, np.int64)
    I = np.asarray(indices, np.int64)
    ok, why = UsdGeom.Mesh.ValidateTopology(indices, counts, len(P))
    if not ok:
        return [_finding("error", "Topology", prim, " ".join(why.split()))]
    out = []
    if not np.isfinite(P).all():
        return [_finding("error", "Points", prim, "points are NaN or infinite")]
    left = mesh.GetOrientationAttr().Get(t) == UsdGeom.Tokens.leftHanded
    small = C < 3
    if small.any():
        out.append(_finding("error", "DegenerateFaces", prim,
                            f"{int(small.sum())} of {len(C)} faces have fewer than three corners"))
    keep = ~small
    if not keep.any():
        return out
    corner_keep = np.repeat(keep, C)
    C, I = C[keep], I[corner_keep]
    normals, interp, nidx = _normals(mesh, t)
    if normals is not None:
        n_expected = {"faceVarying": len(I), "uniform": len(C), "vertex": len(P), "varying": len(P),
                      "constant": 1}.get(interp)
        n_have = len(nidx) if nidx is not None else len(normals)
        if interp == "faceVarying" and nidx is None:
            n_have = len(normals) - int(np.count_nonzero(~corner_keep))
        if interp == "uniform" and nidx is None:
            n_have = len(normals) - int(np.count_nonzero(small))
        if n_expected is None or n_have != n_expected:
            out.append(_finding("error", "Normals", prim,
                                f"{n_have} {interp} normals for {n_expected} elements"))
            normals = None
        elif interp == "faceVarying" and nidx is None:
            normals = np.asarray(normals, np.float64).reshape(-1, 3)[corner_keep]
        elif interp == "uniform" and nidx is None:
            normals = np.asarray(normals, np.float64).reshape(-1, 3)[keep]
    faces = mesh_faces(P, C, I, normals, interp or "faceVarying", nidx, left)
    area = np.linalg.norm(faces.area_vec, axis=1)
    diag = float(np.linalg.norm(P.max(axis=0) - P.min(axis=0))) if len(P) else 0.0
    zero = area <= max(diag * diag * 1e-12, 1e-30)
    if zero.any():
        out.append(_finding("warning", "ZeroAreaFaces", prim,
                            f"{int(zero.sum())} of {len(C)} faces have zero area"))
    if normals is not None:
        good = ~zero & np.isfinite(faces.normal_dot)
        against = good & (faces.normal_dot < 0)
        bias = float(np.sum(faces.normal_dot[good] * area[good]))
        if against.any() and bias < 0:
            out.append(_finding("error", "NormalsWinding", prim,
                                f"authored normals point against the winding on {int(against.sum())} of "
                                f"{len(C)} faces ({_pct(area[against], area)} of the area); a renderer "
                                "shades the mesh inside out"))
        elif against.any():
            out.append(_finding("warning", "NormalsWinding", prim,
                                f"authored normals point against the winding on {int(against.sum())} of "
                                f"{len(C)} faces ({_pct(area[against], area)} of the area)"))
    if faces.volume is not None and faces.volume < -1e-9 * diag ** 3:  # (cards back to back: 0)
        out.append(_finding("error", "InsideOut", prim,
                            "closed mesh wound inside out: its faces point into the solid "
                            f"(signed volume {faces.volume:.6g})"))
    out.extend(_check_uvs(mesh, prim, t, len(P), len(C), len(I), corner_keep, keep))
    return out


def _pct(part, whole) -> str:
    total = float(np.sum(whole))
    return f"{100.0 * float(np.sum(part)) / total:.1f} %" if total > 0 else "0 %"


def _normals(mesh: UsdGeom.Mesh, t):
    """(values, interpolation, indices or None): the normals primvar wins over the attribute."""
    pv = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("normals")
    if pv and pv.HasAuthoredValue():
        values = pv.Get(t)
        idx = pv.GetIndices(t) if pv.IsIndexed() else None
        return (None if values is None else np.asarray(values, np.float64).reshape(-1, 3),
                pv.GetInterpolation(), None if idx is None else np.asarray(idx, np.int64))
    attr = mesh.GetNormalsAttr()
    if attr.HasAuthoredValue():
        values = attr.Get(t)
        if values is not None:
            return np.asarray(values, np.float64).reshape(-1, 3), mesh.GetNormalsInterpolation(), None
    return None, None, None


def _check_uvs(mesh, prim, t, n_points, n_faces, n_corners, corner_keep, keep) -> list[Finding]:
    out = []
    for pv in UsdGeom.PrimvarsAPI(mesh).GetPrimvars():
        if pv.GetTypeName().role != "TextureCoordinate" or not pv.HasAuthoredValue():
            continue
        values = pv.Get(t)
        if values is None:
            continue
        V = np.asarray(values, np.float64).reshape(len(values), -1)
        interp = pv.GetInterpolation()
        name = pv.GetPrimvarName()
        all_corners, all_faces = len(corner_keep), len(keep)
        expected = {"faceVarying": all_corners, "uniform": all_faces, "vertex": n_points, "varying": n_points,
                    "constant": 1}.get(interp)
        if pv.IsIndexed():
            ind = np.asarray(pv.GetIndices(t), np.int64)
            if len(ind) != expected or (len(ind) and (ind.min() < 0 or ind.max() >= len(V))):
                out.append(_finding("error", "UVs", prim, f"primvars:{name} indices do not match "
                                                          f"its {interp} interpolation or its values"))
                continue
        elif len(V) != expected:
            out.append(_finding("error", "UVs", prim, f"primvars:{name} has {len(V)} {interp} values "
                                                      f"for {expected} elements"))
            continue
        if not np.isfinite(V).all():
            out.append(_finding("error", "UVs", prim, f"primvars:{name} has NaN or infinite values"))
        elif len(V) and np.abs(V).max() > UV_LIMIT:
            out.append(_finding("warning", "UVs", prim, f"primvars:{name} reaches {np.abs(V).max():.6g}: "
                                                        "float32 texture lookups lose precision there"))
    return out


def _check_extent(boundable: UsdGeom.Boundable) -> list[Finding]:
    attr = boundable.GetExtentAttr()
    if not attr.HasAuthoredValue():
        return []
    times = set(attr.GetTimeSamples())
    prim = boundable.GetPrim()
    for name in ("points", "widths"):
        a = prim.GetAttribute(name)
        if a:
            times.update(a.GetTimeSamples())
    codes = [Usd.TimeCode.Default()] if not times else [Usd.TimeCode(x) for x in sorted(times)]
    for tc in codes:
        authored = attr.Get(tc)
        computed = UsdGeom.Boundable.ComputeExtentFromPlugins(boundable, tc)
        if authored is None or computed is None or len(computed) != 2:
            continue
        A = np.asarray(authored, np.float64).reshape(-1, 3)
        B = np.asarray(computed, np.float64).reshape(-1, 3)
        if len(A) != 2:
            return [_finding("error", "Extent", prim, "extent is not two points")]
        tol = 1e-5 * max(float(np.linalg.norm(B[1] - B[0])), 1e-6)
        if np.abs(A - B).max() > tol:
            when = "" if tc.IsDefault() else f" at time {tc.GetValue():g}"
            return [_finding("error", "Extent", prim,
                             f"authored extent {A.tolist()} differs from the geometry's {B.tolist()}{when}")]
    return []

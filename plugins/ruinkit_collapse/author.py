"""Sdf-level writing of the bake (main layer) and the UsdPhysics description (physics layer).

Only Sdf calls, inside one ``Sdf.ChangeBlock`` per layer. Everything is written in sorted
path order, so the same results give the same bytes.
"""

from __future__ import annotations

import numpy as np
from pxr import Gf, Sdf, Vt
from scipy.spatial.transform import Rotation

from ruinkit import tokens

ORDER = Vt.TokenArray(["xformOp:translate:fracture", "xformOp:translate:collapse", "xformOp:orient:collapse"])
TRANSLATE = "xformOp:translate:collapse"
ORIENT = "xformOp:orient:collapse"


def to_parent_space(parent_inv: np.ndarray, pos: np.ndarray, quat: np.ndarray, origin: np.ndarray | None = None):
    """World centroid track -> (displacement (k, 3), rotation (k, 4) wxyz) in parent space.

    parent_inv : (3, 3) world -> parent linear map (column vectors); exact for parents with
    rotation and uniform scale (a non-uniform scale cannot carry a rigid rotation).
    ``origin``: the centroid's rest place (default: the track's first position).
    """
    disp = (pos - (pos[0] if origin is None else origin)) @ parent_inv.T
    a = np.linalg.inv(parent_inv)
    r = Rotation.from_quat(quat[:, [1, 2, 3, 0]]).as_matrix()
    local = parent_inv[None] @ r @ a[None]
    # remove the (uniform) scale the product can carry numerically, then back to quaternions
    u, _, vt = np.linalg.svd(local)
    rq = Rotation.from_matrix(u @ vt).as_quat()[:, [3, 0, 1, 2]]
    # keep the hemisphere continuous so interpolation between samples takes the short way
    for k in range(1, len(rq)):
        if rq[k] @ rq[k - 1] < 0:
            rq[k] = -rq[k]
    return disp, rq


def trim(disp: np.ndarray, quat: np.ndarray, tol: float) -> int:
    """Number of samples worth writing: up to the first of the trailing frames at rest."""
    k = len(disp)
    last_d, last_q = disp[-1], quat[-1]
    while k > 1 and np.abs(disp[k - 2] - last_d).max() <= tol and np.abs(quat[k - 2] - last_q).max() <= 1e-6:
        k -= 1
    return k


def write_bake(layer: Sdf.Layer, records) -> int:
    """records: sorted (path, break_year, times (k,) or None, disp (k, 3), quat (k, 4)).

    Returns the number of time samples written."""
    count = 0
    with Sdf.ChangeBlock():
        for path, year, times, disp, quat in records:
            spec = Sdf.CreatePrimInLayer(layer, path)
            by = Sdf.AttributeSpec(spec, tokens.FRAGMENT_BREAK_YEAR, Sdf.ValueTypeNames.Float, Sdf.VariabilityUniform)
            by.default = float(year)
            if times is None:
                continue
            order = Sdf.AttributeSpec(spec, "xformOpOrder", Sdf.ValueTypeNames.TokenArray, Sdf.VariabilityUniform)
            order.default = ORDER
            t = Sdf.AttributeSpec(spec, TRANSLATE, Sdf.ValueTypeNames.Double3)
            o = Sdf.AttributeSpec(spec, ORIENT, Sdf.ValueTypeNames.Quatf)
            tp, op = t.path, o.path
            d = disp.tolist()
            q = quat.tolist()
            for k, tc in enumerate(times.tolist()):
                layer.SetTimeSample(tp, tc, Gf.Vec3d(*d[k]))
                w, x, y, z = q[k]
                layer.SetTimeSample(op, tc, Gf.Quatf(w, x, y, z))
            count += 2 * len(times)
    return count


PHYS_BODY_APIS = ["PhysicsRigidBodyAPI", "PhysicsCollisionAPI", "PhysicsMeshCollisionAPI", "PhysicsMassAPI"]


def write_physics(layer: Sdf.Layer, scene_path: str, up_axis: str, gravity: float, bodies, joints, grounds) -> None:
    """The UsdPhysics description.

    bodies : sorted (path, density (kg per unit^3))
    joints : (joint path, body0 path or None (the world), body1 path, localPos0, localRot0 (wxyz),
             localPos1, localRot1, break force, break torque), in order
    grounds : ground mesh paths (static colliders)
    """
    with Sdf.ChangeBlock():
        _define(layer, scene_path.rsplit("/", 1)[0], "Scope")
        scene = _define(layer, scene_path, "PhysicsScene")
        g = Sdf.AttributeSpec(scene, "physics:gravityDirection", Sdf.ValueTypeNames.Vector3f)
        g.default = Gf.Vec3f(0, 0, -1) if up_axis == "Z" else Gf.Vec3f(0, -1, 0)
        m = Sdf.AttributeSpec(scene, "physics:gravityMagnitude", Sdf.ValueTypeNames.Float)
        m.default = float(gravity)
        for path in grounds:
            spec = Sdf.CreatePrimInLayer(layer, path)
            spec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=["PhysicsCollisionAPI"]))
        for path, density in bodies:
            spec = Sdf.CreatePrimInLayer(layer, path)
            spec.SetInfo("apiSchemas", Sdf.TokenListOp.Create(prependedItems=PHYS_BODY_APIS))
            a = Sdf.AttributeSpec(spec, "physics:approximation", Sdf.ValueTypeNames.Token, Sdf.VariabilityUniform)
            a.default = "convexHull"
            d = Sdf.AttributeSpec(spec, "physics:density", Sdf.ValueTypeNames.Float)
            d.default = float(density)
        made = set()
        for jpath, b0, b1, p0, r0, p1, r1, force, torque in joints:
            parent = jpath.rsplit("/", 1)[0]
            if parent not in made:
                _define(layer, parent, "Scope")
                made.add(parent)
            spec = _define(layer, jpath, "PhysicsFixedJoint")
            if b0:
                r = Sdf.RelationshipSpec(spec, "physics:body0", custom=False)
                r.targetPathList.explicitItems = [Sdf.Path(b0)]
            r = Sdf.RelationshipSpec(spec, "physics:body1", custom=False)
            r.targetPathList.explicitItems = [Sdf.Path(b1)]
            for name, val in (("physics:localPos0", p0), ("physics:localPos1", p1)):
                a = Sdf.AttributeSpec(spec, name, Sdf.ValueTypeNames.Point3f)
                a.default = Gf.Vec3f(*map(float, val))
            for name, val in (("physics:localRot0", r0), ("physics:localRot1", r1)):
                if abs(float(val[0])) >= 1.0 - 1e-9:
                    continue  # identity: the schema's fallback, no need to write it
                a = Sdf.AttributeSpec(spec, name, Sdf.ValueTypeNames.Quatf)
                a.default = Gf.Quatf(*map(float, val))
            for name, val in (("physics:breakForce", force), ("physics:breakTorque", torque)):
                a = Sdf.AttributeSpec(spec, name, Sdf.ValueTypeNames.Float)
                a.default = float(val)


def _define(layer, path, type_name):
    spec = layer.GetPrimAtPath(path)
    if spec is None:
        spec = Sdf.CreatePrimInLayer(layer, path)
    if type_name is not None:
        spec.specifier = Sdf.SpecifierDef
        spec.typeName = type_name
    return spec

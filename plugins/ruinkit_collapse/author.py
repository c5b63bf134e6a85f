"""Sdf-level writing of the bake (main layer) and the UsdPhysics description (physics layer).

Only Sdf calls, inside one ``Sdf.ChangeBlock`` per layer. Everything is written in sorted
path order, so the same results give the same bytes.
"""

from __future__ import annotations

import numpy as np
from pxr import Gf, Sdf, Vt
from scipy.spatial.transform import Rotation

from ruinkit import tokens

TRANSFORM = "xformOp:transform:collapse"
ORDER = Vt.TokenArray(["xformOp:translate:fracture", TRANSFORM])
#: largest turn (radians) of a fragment between two of its samples. A viewer interpolates a
#: matrix element by element, so halfway between two samples a piece that turned by a reads
#: shrunk by 1 - cos(a / 2) across the turn: 2 % at 0.4 rad. Denser costs file size
MAX_TURN = 0.4


def to_parent_space(parent_inv: np.ndarray, pos: np.ndarray, quat: np.ndarray, origin: np.ndarray | None = None):
    """World centroid track -> (displacement (k, 3), rotation (k, 4) wxyz) in parent space.

    parent_inv : (3, 3) world -> parent linear map (column vectors); exact for parents with
    rotation and uniform scale (a non-uniform scale cannot carry a rigid rotation).
    ``origin``: the centroid's rest place (default: the track's first position).
    """
    return to_parent_space_many([(parent_inv, pos, quat, origin)])[0]


#: frames converted per batch by :func:`to_parent_space_many` (bounds its memory)
BATCH_FRAMES = 200_000


def to_parent_space_many(tracks) -> list:
    """:func:`to_parent_space` of many tracks ``(parent_inv, pos, quat, origin)``: the same
    numbers, with the rotations of all tracks converted in a few large batches (one call of
    scipy and LAPACK per track was most of the collapse's authoring time on the town: 15,000
    falls). Every matrix goes through the same per-matrix kernels as one track alone."""
    out = []
    start = 0
    while start < len(tracks):
        stop, frames = start, 0
        while stop < len(tracks) and (stop == start or frames + len(tracks[stop][1]) <= BATCH_FRAMES):
            frames += len(tracks[stop][1])
            stop += 1
        out += _to_parent_space_batch(tracks[start:stop])
        start = stop
    return out


def _to_parent_space_batch(tracks) -> list:
    disps, P, A, Q, sizes = [], [], [], [], []
    for parent_inv, pos, quat, origin in tracks:
        disps.append((pos - (pos[0] if origin is None else origin)) @ parent_inv.T)
        k = len(quat)
        P.append(np.broadcast_to(parent_inv, (k, 3, 3)))
        A.append(np.broadcast_to(np.linalg.inv(parent_inv), (k, 3, 3)))
        Q.append(quat)
        sizes.append(k)
    r = Rotation.from_quat(np.concatenate(Q)[:, [1, 2, 3, 0]]).as_matrix()
    local = np.concatenate(P) @ r @ np.concatenate(A)
    # remove the (uniform) scale the product can carry numerically, then back to quaternions
    u, _, vt = np.linalg.svd(local)
    rq = Rotation.from_matrix(u @ vt).as_quat()[:, [3, 0, 1, 2]]
    ends = np.cumsum(sizes)
    # keep the hemisphere continuous so interpolation between samples takes the short way
    return [(d, hemisphere(rq[e - k:e])) for d, k, e in zip(disps, sizes, ends)]


def hemisphere(q: np.ndarray) -> np.ndarray:
    """Quaternions (k, 4), each negated where it points away from the one before as that one
    ends up: the loop ``if q[k] @ q[k - 1] < 0: q[k] = -q[k]`` over k, vectorised (a
    negation is exact, so each sign is the product of the signs of the original neighbours'
    dot products; where one is within rounding of 0 the loop's own dot decides)."""
    q = np.array(q, float)
    if len(q) < 2:
        return q
    dots = np.einsum("ij,ij->i", q[1:], q[:-1])
    close = np.nonzero(np.abs(dots) < 1e-9)[0]
    if len(close):
        dots[close] = [q[k + 1] @ q[k] for k in close]
    if (dots == 0).any():  # the loop keeps q[k] when its dot is 0: no running product there
        for k in range(1, len(q)):
            if q[k] @ q[k - 1] < 0:
                q[k] = -q[k]
        return q
    sign = np.cumprod(np.where(dots < 0, -1.0, 1.0))
    q[1:] *= sign[:, None]
    return q


def trim(disp: np.ndarray, quat: np.ndarray, tol: float) -> int:
    """Number of samples worth writing: up to the first of the trailing frames at rest."""
    k = len(disp)
    if k < 2:
        return k
    same = (np.abs(disp[:-1] - disp[-1]).max(1) <= tol) & (np.abs(quat[:-1] - quat[-1]).max(1) <= 1e-6)
    moved = np.nonzero(~same)[0]
    return int(moved[-1]) + 2 if len(moved) else 1


def densify(times: np.ndarray, disp: np.ndarray, quat: np.ndarray, max_turn: float = MAX_TURN):
    """The track with slerped samples inside every step that turns more than ``max_turn`` (a
    tumbling shard turns by up to pi between two samples of its fall): what USD's slerp of
    quaternion samples showed between them, so the matrix track reads the same within 2 %."""
    if len(times) < 2:
        return times, disp, quat
    q0, q1 = quat[:-1], quat[1:].copy()
    dots = np.einsum("ij,ij->i", q0, q1)
    q1[dots < 0] *= -1.0
    turn = 2.0 * np.arccos(np.clip(np.abs(dots), 0.0, 1.0))
    parts = np.maximum(1, np.ceil(turn / max_turn - 1e-9).astype(int))
    if (parts == 1).all():
        return times, disp, quat
    seg = np.repeat(np.arange(len(parts)), parts)
    u = np.arange(len(seg)) - np.repeat(np.cumsum(parts) - parts, parts)
    u = u / parts[seg]
    half = 0.5 * turn[seg]
    with np.errstate(invalid="ignore", divide="ignore"):
        sin = np.sin(half)
        w0 = np.where(sin > 1e-9, np.sin((1.0 - u) * half) / sin, 1.0 - u)
        w1 = np.where(sin > 1e-9, np.sin(u * half) / sin, u)
    q = w0[:, None] * q0[seg] + w1[:, None] * q1[seg]
    q /= np.linalg.norm(q, axis=1)[:, None]
    t = times[:-1][seg] + u * (times[1:] - times[:-1])[seg]
    d = disp[:-1][seg] + u[:, None] * (disp[1:] - disp[:-1])[seg]
    return (np.concatenate([t, times[-1:]]), np.vstack([d, disp[-1:]]), np.vstack([q, quat[-1:]]))


def matrices(disp: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """(k, 4, 4) row-vector matrices of translate(disp) after orient(quat) (wxyz), as USD composes
    ``[translate, orient]``: a point p goes to p R^T + disp."""
    m = np.zeros((len(disp), 4, 4))
    m[:, :3, :3] = Rotation.from_quat(quat[:, [1, 2, 3, 0]]).as_matrix().transpose(0, 2, 1)
    m[:, 3, :3] = disp
    m[:, 3, 3] = 1.0
    return m


def _at(times: np.ndarray, mats: np.ndarray, t: float) -> np.ndarray:
    """The matrix a viewer reads at ``t``: held outside the samples, linear between them."""
    if t <= times[0]:
        return mats[0]
    if t >= times[-1]:
        return mats[-1]
    k = int(np.searchsorted(times, t))
    if times[k] == t:
        return mats[k]
    u = (t - times[k - 1]) / (times[k] - times[k - 1])
    return mats[k - 1] + u * (mats[k] - mats[k - 1])


def with_shed(times: np.ndarray, mats: np.ndarray, tc: float, scale: float, start: float):
    """The track with a uniform shrink by ``scale`` about the centroid from time code ``tc`` on
    (what a landing shed into a rubble heap, see rubble.py): samples from ``tc`` on are scaled,
    and a sample just before ``tc`` keeps the viewer's interpolation from shrinking the piece
    early."""
    keys = [tc - 1e-3, tc] if tc - 1e-3 > start else [tc]
    extra = [t for t in keys if not np.any(times == t)]
    if extra:
        add = np.stack([_at(times, mats, t) for t in extra])
        times = np.concatenate([times, extra])
        mats = np.concatenate([mats, add])
        order = np.argsort(times, kind="stable")
        times, mats = times[order], mats[order]
    mats = mats.copy()
    late = times >= tc
    # scale first (row-vector order: p S R + d), so the centroid's move stays as it is
    mats[late, :3, :3] *= scale
    return times, mats


def write_bake(layer: Sdf.Layer, records, start: float = 0.0) -> int:
    """records: sorted (path, break_year, times (k,) or None, disp (k, 3), quat (k, 4), shed),
    shed None or (time code, share of the volume shed); ``start``: the timeline's first time
    code (no sample before it).

    Each moving fragment gets one ``xformOp:transform:collapse`` (a viewer reads one attribute
    per fragment and frame, not three). Returns the number of time samples written."""
    count = 0
    with Sdf.ChangeBlock():
        for path, year, times, disp, quat, shed in records:
            spec = Sdf.CreatePrimInLayer(layer, path)
            by = Sdf.AttributeSpec(spec, tokens.FRAGMENT_BREAK_YEAR, Sdf.ValueTypeNames.Float, Sdf.VariabilityUniform)
            by.default = float(year)
            if times is None:
                continue
            order = Sdf.AttributeSpec(spec, "xformOpOrder", Sdf.ValueTypeNames.TokenArray, Sdf.VariabilityUniform)
            order.default = ORDER
            times, disp, quat = densify(np.asarray(times, float), disp, quat)
            mats = matrices(disp, quat)
            if shed is not None:
                times, mats = with_shed(times, mats, shed[0], (1.0 - shed[1]) ** (1.0 / 3.0), start)
            a = Sdf.AttributeSpec(spec, TRANSFORM, Sdf.ValueTypeNames.Matrix4d)
            ap = a.path
            for tc, m in zip(times.tolist(), mats.tolist()):
                layer.SetTimeSample(ap, tc, Gf.Matrix4d(m))
            count += len(times)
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

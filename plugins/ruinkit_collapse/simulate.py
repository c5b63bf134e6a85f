"""Rigid-body fall of fragments and islands with MuJoCo.

Why MuJoCo: measured on this (shared, 2-core) machine with piles of random convex hulls
(see docs/collapse.md): CG solver, 20 iterations, 5 ms steps: 500 hulls 1.2-1.8 s per
simulated second, 2,000 hulls 6.6-10.6 s; PyBullet 3.2.7 (10 solver iterations, 5 ms):
2.5 s and 18 s. MuJoCo is maintained, deterministic single-threaded, takes convex hulls of
mesh assets itself and is already a dependency. (Newton needs a CUDA device and Warp; not
measured here.)

The world, in scene units along the stage's up axis (:class:`BlockWorld`, one compiled
model per physics world, switched at run time by every fall): a ground plane and, where the
ground meshes rise above it, a height field (terrain.py); every fragment of the block as a
static convex hull, colliding while it stands or lies; one free body per falling island
(the island's fragments are geoms of that body: it falls as one rigid body), taken from a
pool. An island whose velocity changes by more than ``break_speed`` within one frame (a
hard impact) splits into its fragments, each keeping the velocity of its point of the
island, and the fall goes on. A body at rest leaves the fall (a static where it lies); the
fall stops when none is left, or after ``max_seconds``.

Poses: a fragment's world vertex is ``R @ q + x`` where ``q`` are its vertices relative to
its centroid in the orientation it was built in (rest orientation), ``R`` a rotation, ``x``
the centroid's position.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

G = 9.81


@dataclass
class SimSettings:
    fps: float = 24.0
    meters_per_unit: float = 1.0
    density: float = 2000.0  # kg/m^3
    friction: float = 0.8
    break_speed: float = 3.0  # m/s
    max_speed: float = 40.0  # m/s
    max_push: float = 4.0  # m/s: most speed a contact gives a body along its push (:meth:`BlockWorld._clamp`)
    rest_speed: float = 0.15  # m/s
    rest_time: float = 0.3  # s
    max_seconds: float = 6.0
    step: float = 1 / 120  # s, upper bound; the real step divides a frame evenly
    iterations: int = 20
    sleep: float = 0.05  # m/s: MuJoCo's sleep tolerance (0: off)
    skin: float = 0.003  # m: collision hulls are this much smaller than the fragments
    arena_scale: float = 1.0  # MuJoCo's arena is this many times the estimate (raised on overflow)


@dataclass
class Body:
    """A falling body: fragment indices, initial linear (at its first fragment's centroid
    mean) and angular velocity, world, in m/s and rad/s."""

    frags: np.ndarray
    v: np.ndarray = field(default_factory=lambda: np.zeros(3))
    w: np.ndarray = field(default_factory=lambda: np.zeros(3))
    ghost: bool = False  # collides with the ground, statics and other bodies, not with other ghosts


@dataclass
class Fall:
    """What a fall produced. Per moving fragment: poses at frames 0..k of the fall.

    pos : {frag: (k+1, 3) float} centroid positions, world
    quat : {frag: (k+1, 4) float} (w, x, y, z) rotations from the rest orientation
    """

    pos: dict
    quat: dict
    seconds: float = 0.0  # simulated time
    splits: int = 0
    at_rest: bool = True
    steps: int = 0
    statics: int = 0
    warnings: int = 0  # MuJoCo warnings (unstable simulation, full contact/constraint buffers)


def quat_of_matrix(m):
    """(..., 3, 3) rotation matrices -> (..., 4) quaternions (w, x, y, z), unit length:
    scipy's method (the largest of the trace and the diagonal picks the stable formula),
    without its per-call checks (they were ~10 % of a block's collapse)."""
    m = np.asarray(m, float)
    shape = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    n = len(m)
    dec = np.empty((n, 4))
    dec[:, 0], dec[:, 1], dec[:, 2] = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    dec[:, 3] = dec[:, :3].sum(1)
    choice = dec.argmax(1)
    q = np.empty((n, 4))  # x, y, z, w
    ind = np.nonzero(choice != 3)[0]
    if len(ind):
        i = choice[ind]
        j = (i + 1) % 3
        k = (j + 1) % 3
        q[ind, i] = 1 - dec[ind, 3] + 2 * m[ind, i, i]
        q[ind, j] = m[ind, j, i] + m[ind, i, j]
        q[ind, k] = m[ind, k, i] + m[ind, i, k]
        q[ind, 3] = m[ind, k, j] - m[ind, j, k]
    ind = np.nonzero(choice == 3)[0]
    if len(ind):
        q[ind, 0] = m[ind, 2, 1] - m[ind, 1, 2]
        q[ind, 1] = m[ind, 0, 2] - m[ind, 2, 0]
        q[ind, 2] = m[ind, 1, 0] - m[ind, 0, 1]
        q[ind, 3] = 1 + dec[ind, 3]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q[:, [3, 0, 1, 2]].reshape(shape + (4,))

def frame_zup(up: np.ndarray) -> np.ndarray:
    """Rotation taking world vectors into a frame where ``up`` is +z (MuJoCo's gravity)."""
    up = up / np.linalg.norm(up)
    if abs(up[2] - 1.0) < 1e-12:
        return np.eye(3)
    return Rotation.align_vectors([[0, 0, 1]], [up])[0].as_matrix()


_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
             mujoco.mjtWarning.mjWARN_CONTACTFULL, mujoco.mjtWarning.mjWARN_CNSTRFULL, mujoco.mjtWarning.mjWARN_INERTIA)


_WARNING_INDEX = np.array([int(w) for w in _WARNINGS])

#: geom types as plain ints: comparing a numpy array with MuJoCo's enum objects compares
#: element by element in Python (30 ms on a town block's 13,000 geoms, once per fall)
_PLANE, _HFIELD = int(mujoco.mjtGeom.mjGEOM_PLANE), int(mujoco.mjtGeom.mjGEOM_HFIELD)


def warning_count(data) -> int:
    """MuJoCo warnings raised on ``data`` so far (instability: MuJoCo then resets the state)."""
    return int(np.asarray(data.warning.number)[_WARNING_INDEX].sum())


def shrink(verts: np.ndarray, skin: float) -> np.ndarray:
    """Collision hull pulled in by about ``skin`` (corners move ``skin * sqrt(3)`` towards the
    centroid): neighbours that touch exactly would otherwise start in contact, and a contact
    normal between coplanar faces is arbitrary enough to pin a thrown fragment in place."""
    r = np.linalg.norm(verts, axis=1, keepdims=True)
    step = np.minimum(skin * np.sqrt(3.0), 0.25 * r)
    return verts - verts / np.maximum(r, 1e-30) * step


def _mat_of(q):
    """(k, 4) quaternions (w, x, y, z), normalised here -> (k, 3, 3) rotation matrices."""
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                     2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                     2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1).reshape(q.shape[:-1] + (3, 3))


def _hull_inertia(model, mesh_ids, density):
    """Mass (k,), centre of mass (k, 3) and inertia tensor about it (k, 3, 3) of MuJoCo's
    processed meshes (their convex hulls, in the mesh frame), from the signed tetrahedra of
    their faces to the mesh origin: the mass properties of exactly the hull that collides."""
    k = len(mesh_ids)
    vol, first, second = np.zeros(k), np.zeros((k, 3)), np.zeros((k, 3, 3))
    canon = (np.ones((3, 3)) + np.eye(3)) / 120.0
    for j, m in enumerate(mesh_ids):
        va, vn = model.mesh_vertadr[m], model.mesh_vertnum[m]
        fa, fn = model.mesh_faceadr[m], model.mesh_facenum[m]
        v = model.mesh_vert[va:va + vn].astype(float)
        tri = v[model.mesh_face[fa:fa + fn]]  # (f, 3 corners, 3)
        det = np.linalg.det(tri)  # 6 x signed tetra volume (rows = corners)
        vol[j] = det.sum() / 6.0
        first[j] = (det[:, None] * tri.sum(1)).sum(0) / 24.0
        second[j] = np.einsum("f,fai,ab,fbj->ij", det, tri, canon, tri)
    sign = np.where(vol < 0, -1.0, 1.0)
    vol, first, second = vol * sign, first * sign[:, None], second * sign[:, None, None]
    mass = density * np.maximum(vol, 1e-12)
    com = first / np.maximum(vol, 1e-12)[:, None]
    eye = np.eye(3)[None]
    about_origin = density * (np.trace(second, axis1=1, axis2=2)[:, None, None] * eye - second)
    shift = mass[:, None, None] * ((com ** 2).sum(1)[:, None, None] * eye - np.einsum("ki,kj->kij", com, com))
    return mass, com, about_origin - shift


class BlockWorld:
    """One compiled MuJoCo model for a physics world (a block), reused by all its falls.

    Compiling a model per fall with the statics near it was about half of the collapse's
    time (issue 11: 979 falls on the town). Here every fragment is compiled once, as a
    static convex hull of the world body at its intact pose; a fall only switches them:

    * a static fragment collides (contype/conaffinity 1/1) at its current pose (rubble is
      re-posed: ``geom_pos``/``geom_quat``, and the world body's bounding-volume tree is
      refitted so that MuJoCo's midphase still prunes correctly); a moving or gone one
      collides with nothing;
    * falling bodies come from a pool of free bodies (slots of 1 geom, and compound slots
      of 4, 16, 64, ... geoms for islands) whose geoms are pointed at the fragments' hulls
      at run time (``geom_dataid`` and its bounds); the body's mass, centre of mass and
      inertia are those of its hulls (:func:`_hull_inertia`, at ``density``). Unused
      slots are parked: no collisions, gravity compensated, asleep (``mjSLEEP_INIT``).

    The pool grows (one recompile, doubling) when a fall needs more slots than it has, up
    to :data:`POOL_SINGLES`/:data:`POOL_COMPOUNDS`; a fall of more bodies falls in waves. Each fall
    starts from a reset MuJoCo state (``mj_resetData``), so a fall depends only on the
    poses and bodies it is given: deterministic.
    """

    def __init__(self, shapes, rest_pos, up, ground_h, s: SimSettings, terrain=None):
        self.s = s
        self.terrain = terrain  # terrain.Terrain (physics frame) or None: the plane only
        self.n = len(shapes)
        self.F = frame_zup(np.asarray(up, float))
        sub = max(1, int(np.ceil((1.0 / s.fps) / s.step)))
        self.sub, self.step = sub, (1.0 / s.fps) / sub
        self.ground_h = float(ground_h)
        skin = s.skin / s.meters_per_unit
        self.verts = [np.ascontiguousarray(shrink(np.asarray(q, float), skin) @ self.F.T) for q in shapes]
        self.rest = np.asarray(rest_pos, float).reshape(-1, 3)
        # half the diagonal of each hull's box: a single body's reach (the rest test's turn speed)
        self.half_span = np.array([np.linalg.norm(np.ptp(v, axis=0)) / 2 for v in self.verts])
        self.caps = []  # geoms per pool slot
        self.model = None
        self.compiles = 0
        self._grow(singles=min(32, POOL_SINGLES), compounds={})

    # -- building the model ---------------------------------------------------------------

    def _grow(self, singles, compounds):
        """(Re)compile with at least ``singles`` 1-geom slots and ``compounds`` {capacity: count}."""
        have_single = sum(1 for c in self.caps if c == 1)
        caps = [1] * max(singles, have_single)
        have = {}
        for c in self.caps:
            if c > 1:
                have[c] = have.get(c, 0) + 1
        for c in sorted(set(have) | set(compounds)):
            caps += [c] * max(have.get(c, 0), compounds.get(c, 0))
        self._compile(caps)

    def _compile(self, caps, arena_scale=None):
        s, F = self.s, self.F
        self.arena_scale = arena_scale if arena_scale is not None else getattr(self, "arena_scale", s.arena_scale)
        spec = mujoco.MjSpec()
        spec.option.timestep = self.step
        spec.option.solver = mujoco.mjtSolver.mjSOL_CG
        spec.option.iterations = s.iterations
        spec.option.gravity = [0.0, 0.0, -G / s.meters_per_unit]
        if s.sleep > 0:  # MuJoCo 4 puts bodies at rest to sleep: no solver work for them
            spec.option.enableflags |= mujoco.mjtEnableBit.mjENBL_SLEEP
            spec.option.sleep_tolerance = s.sleep / s.meters_per_unit
        spec.compiler.degree = False
        # MuJoCo's arena (contacts, constraints) is sized up front; its default is too small
        # for hundreds of bodies in contact
        spec.memory = int((32e6 + 40e3 * len(caps) + 2e3 * self.n) * self.arena_scale)
        # stiffer contacts than MuJoCo's default (timeconst 0.02 s): resting piles sink less
        spec.default.geom.solref = [max(0.01, 2.5 * self.step), 1.0]
        spec.default.geom.solimp = [0.95, 0.99, 0.001, 0.5, 2.0]
        spec.default.geom.friction = [s.friction, 0.005, 0.0001]
        w = spec.worldbody
        plane = w.add_geom()
        plane.type = mujoco.mjtGeom.mjGEOM_PLANE
        plane.size = [0, 0, 1]
        plane.pos = [0.0, 0.0, self.ground_h]
        for i, v in enumerate(self.verts):
            m = spec.add_mesh()
            m.name = f"f{i}"
            m.uservert = v.ravel().tolist()
            m.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_LEGACY  # the frame only; masses are ours
        rest_z = self.rest @ F.T
        for i in range(self.n):
            g = w.add_geom()
            g.type = mujoco.mjtGeom.mjGEOM_MESH
            g.meshname = f"f{i}"
            g.pos = rest_z[i].tolist()  # compiled to collide (MuJoCo checks), switched at run time
        if self.terrain is not None:  # the ground meshes as a height field (terrain.py)
            t = self.terrain
            h = np.asarray(t.heights, float)
            ny, nx = h.shape
            zmin = float(h.min())
            elev = max(float(h.max()) - zmin, 1e-6)
            hf = spec.add_hfield()
            hf.name = "ground"
            hf.nrow, hf.ncol = ny, nx
            hf.size = [(nx - 1) * t.cell / 2, (ny - 1) * t.cell / 2, elev, 0.5 / s.meters_per_unit]
            hf.userdata = ((h - zmin) / elev).ravel().tolist()
            g = w.add_geom()
            g.type = mujoco.mjtGeom.mjGEOM_HFIELD
            g.hfieldname = "ground"
            # class (4, 0): it collides with bodies whose conaffinity has bit 4 (all, unless
            # one starts inside it), not with the static fragments
            g.contype, g.conaffinity = 4, 0
            g.pos = [t.x0 + (nx - 1) * t.cell / 2, t.y0 + (ny - 1) * t.cell / 2, zmin]
        park = rest_z.min(0) - [0.0, 0.0, 1e3] if self.n else np.array([0.0, 0.0, -1e3])
        for k, cap in enumerate(caps):
            body = w.add_body()
            body.pos = (park + [3.0 * k, 0.0, 0.0]).tolist()
            body.add_freejoint()
            body.gravcomp = 1.0
            body.simple = False  # its geoms and inertia change at run time
            for _ in range(cap):
                g = body.add_geom()
                g.type = mujoco.mjtGeom.mjGEOM_MESH
                g.meshname = "f0"
                g.contype, g.conaffinity = 3, 15
        model = spec.compile()
        self._bvh = {}  # per body: its bounding-volume tree's leaves and levels (_refit)
        # geom and inertial frames of the slots (and statics) change at run time: MuJoCo's
        # shortcuts for frames that coincide must not apply
        model.body_sameframe[1:] = 0
        model.body_simple[1:] = 0
        model.geom_sameframe[1:] = 0
        self.compiles += 1
        self.model, self.caps = model, list(caps)
        self.scratch = mujoco.MjData(model)
        self.data = mujoco.MjData(model)
        # geoms: 0 the plane, 1..n the fragments, then the slots' geoms
        self.sgeom = np.arange(1, self.n + 1)
        mesh_q = model.geom_quat[self.sgeom].copy()
        self.mesh_t = model.geom_pos[self.sgeom] - rest_z  # mesh frame in the fragment's frame (z-up)
        self.mesh_R = _mat_of(mesh_q) if self.n else np.zeros((0, 3, 3))
        self.mass, self.com, self.inertia = _hull_inertia(model, model.geom_dataid[self.sgeom],
                                                          s.density * s.meters_per_unit ** 3)
        self.slot_body = 1 + np.arange(len(caps))
        self.slot_geom = [model.body_geomadr[b] + np.arange(model.body_geomnum[b]) for b in self.slot_body]
        self.slot_qpos = model.jnt_qposadr[model.body_jntadr[self.slot_body]]
        self.slot_dof = model.jnt_dofadr[model.body_jntadr[self.slot_body]]
        self.tree = model.body_treeid[self.slot_body]
        self.park_q = model.qpos0.copy()
        # the world body's tree: refitted when statics move
        self.placed = np.zeros(self.n, bool)  # static geom currently at a pose other than rest
        self.pose_key = np.zeros((self.n, 12))
        self.pose_key[:, :3] = self.rest
        self.pose_key[:, 3:] = np.eye(3).ravel()
        self.contype0 = model.geom_contype.copy()

    # -- run-time switching ---------------------------------------------------------------

    def _place_statics(self, idx, pose_pos, pose_rot):
        """Move the static geoms ``idx`` to their fragments' poses (world)."""
        m, F = self.model, self.F
        Rz = np.einsum("ij,kjl,ml->kim", F, pose_rot[idx], F)
        g = self.sgeom[idx]
        m.geom_pos[g] = pose_pos[idx] @ F.T + np.einsum("kij,kj->ki", Rz, self.mesh_t[idx])
        m.geom_quat[g] = quat_of_matrix(Rz @ self.mesh_R[idx])

    def _refit(self, body, frame_pos=None, frame_rot=None, geoms=None):
        """Refit ``body``'s bounding-volume tree to its geoms' present poses (MuJoCo keeps
        it in the body's inertial frame; the tree's shape stays, its boxes follow). With
        ``geoms``, only those moved: their leaves and the nodes above them are refitted (the
        world body's tree has a leaf per fragment; refitting it all whenever a few pieces came
        to rest was ~15 % of a block's collapse)."""
        m = self.model
        adr, num = m.body_bvhadr[body], m.body_bvhnum[body]
        if num <= 0:
            return
        nodes = slice(adr, adr + num)
        if body not in self._bvh:  # the tree's shape, once per compile
            nodeid = m.bvh_nodeid[nodes]
            depth = m.bvh_depth[nodes]
            child = m.bvh_child[nodes]
            leaf = np.nonzero(nodeid >= 0)[0]
            keep = m.geom_type[nodeid[leaf]] != _PLANE  # the plane's box is infinite
            levels = []
            for dd in range(int(depth.max()) - 1, -1, -1):
                inner = np.nonzero((depth == dd) & (nodeid < 0))[0]
                if len(inner):
                    levels.append((inner, child[inner, 0], child[inner, 1]))
            parent = np.full(num, -1)
            inner = np.nonzero(nodeid < 0)[0]
            parent[child[inner, 0]] = inner
            parent[child[inner, 1]] = inner
            leaf_of = {int(g): int(n) for g, n in zip(nodeid[leaf[keep]], leaf[keep])}
            self._bvh[body] = (leaf[keep], nodeid[leaf[keep]], levels, parent, depth.copy(), child.copy(), leaf_of)
        leaf, gid, levels, parent, depth, child, leaf_of = self._bvh[body]
        if geoms is not None:
            leaf = np.array([leaf_of[int(g)] for g in geoms if int(g) in leaf_of], np.int64)
            if not len(leaf):
                return
            gid = np.asarray(m.bvh_nodeid[adr + leaf])
        aabb = m.bvh_aabb[nodes].copy()
        if frame_pos is None:
            frame_pos, frame_rot = m.body_ipos[body], _mat_of(m.body_iquat[body][None])[0]
        Rg = _mat_of(m.geom_quat[gid])
        R = np.einsum("ji,kjl->kil", frame_rot, Rg)
        p = (m.geom_pos[gid] - frame_pos) @ frame_rot
        centre = p + np.einsum("kij,kj->ki", R, m.geom_aabb[gid, :3])
        half = np.einsum("kij,kj->ki", np.abs(R), m.geom_aabb[gid, 3:])
        aabb[leaf, :3] = centre
        aabb[leaf, 3:] = half
        lo = aabb[:, :3] - aabb[:, 3:]
        hi = aabb[:, :3] + aabb[:, 3:]
        if geoms is None:
            for inner, a, b in levels:
                lo[inner] = np.minimum(lo[a], lo[b])
                hi[inner] = np.maximum(hi[a], hi[b])
            m.bvh_aabb[nodes, :3] = (lo + hi) / 2
            m.bvh_aabb[nodes, 3:] = (hi - lo) / 2
            return
        above, cur = [], parent[leaf]
        while len(cur := np.unique(cur[cur >= 0])):
            above.append(cur)
            cur = parent[cur]
        inner = np.unique(np.concatenate(above)) if above else np.zeros(0, np.int64)
        d = depth[inner]
        for dd in np.unique(d)[::-1]:  # the deepest first: children before their parents
            ids = inner[d == dd]
            a, b = child[ids, 0], child[ids, 1]
            lo[ids] = np.minimum(lo[a], lo[b])
            hi[ids] = np.maximum(hi[a], hi[b])
        touched = np.concatenate([leaf, inner])
        m.bvh_aabb[adr + touched, :3] = (lo[touched] + hi[touched]) / 2
        m.bvh_aabb[adr + touched, 3:] = (hi[touched] - lo[touched]) / 2

    def _set_slot(self, k, frags, pose_pos, pose_rot, ghost):
        """Point slot ``k``'s geoms at ``frags`` (their poses, world); returns the body origin
        (z-up frame): the centre of mass of their hulls, axes of the world. The body's mass,
        inertia and MuJoCo's inverse weights (``*_invweight0``, which scale contact softness)
        are set here for a free body whose origin is its centre of mass, so no
        ``mj_setConst`` is needed (it costs as much as a short fall on a block)."""
        m, F = self.model, self.F
        b = self.slot_body[k]
        geoms = self.slot_geom[k]
        used, spare = geoms[:len(frags)], geoms[len(frags):]
        origin = pose_pos[frags].mean(0) @ F.T
        Rz = np.einsum("ij,kjl,ml->kim", F, pose_rot[frags], F)
        gR = Rz @ self.mesh_R[frags]
        gp = pose_pos[frags] @ F.T - origin + np.einsum("kij,kj->ki", Rz, self.mesh_t[frags])
        sg = self.sgeom[frags]
        # the origin moves to the centre of mass of the hulls
        mass = self.mass[frags]
        total = float(mass.sum())
        shift = (mass[:, None] * (gp + np.einsum("kij,kj->ki", gR, self.com[frags]))).sum(0) / total
        origin = origin + shift
        gp = gp - shift
        m.geom_dataid[used] = m.geom_dataid[sg]
        m.geom_size[used] = m.geom_size[sg]
        m.geom_aabb[used] = m.geom_aabb[sg]
        m.geom_rbound[used] = m.geom_rbound[sg]
        m.geom_pos[used] = gp
        m.geom_quat[used] = quat_of_matrix(gR)
        ct, ca = (2, 5) if ghost else (3, 15)  # bit 4: the ground field; bit 8: ghosts at rest
        m.geom_contype[used], m.geom_conaffinity[used] = ct, ca
        m.geom_contype[spare], m.geom_conaffinity[spare] = 0, 0
        m.body_contype[b], m.body_conaffinity[b] = ct, ca
        # mass properties of the hulls, about the body's centre of mass (its origin)
        d = gp + np.einsum("kij,kj->ki", gR, self.com[frags])
        c = np.zeros(3)
        inertia = np.einsum("kij,kjl,kml->im", gR, self.inertia[frags], gR)
        inertia += (mass[:, None, None] * ((d ** 2).sum(1)[:, None, None] * np.eye(3)[None]
                                          - np.einsum("ki,kj->kij", d, d))).sum(0)
        val, vec = np.linalg.eigh(inertia)
        if np.linalg.det(vec) < 0:
            vec[:, 0] = -vec[:, 0]
        m.body_mass[b] = total
        m.body_ipos[b] = c
        m.body_iquat[b] = quat_of_matrix(vec[None])[0]
        val = np.maximum(val, 1e-9 * max(val.max(), 1e-30))
        m.body_inertia[b] = val
        m.body_gravcomp[b] = 0.0
        m.body_subtreemass[b] = total
        m.body_invweight0[b] = [1.0 / total, float(np.mean(1.0 / val))]
        da = self.slot_dof[k]
        m.dof_invweight0[da:da + 3] = 1.0 / total
        m.dof_invweight0[da + 3:da + 6] = float(np.mean(1.0 / val))  # as mj_setConst: a free joint's mean
        if len(spare):  # spare geoms sit at the centre of mass, with no extent, out of the way
            m.geom_pos[spare] = c
            m.geom_aabb[spare] = 0.0
            m.geom_rbound[spare] = 0.0
        self._refit(b, c, vec)
        return origin

    def _park_all(self):
        m = self.model
        g = np.arange(m.body_geomadr[self.slot_body[0]], m.ngeom)
        m.geom_contype[g], m.geom_conaffinity[g] = 0, 0
        m.body_contype[self.slot_body], m.body_conaffinity[self.slot_body] = 0, 0
        m.body_gravcomp[self.slot_body] = 1.0

    def _park(self, k):
        m = self.model
        b = self.slot_body[k]
        g = self.slot_geom[k]
        m.geom_contype[g], m.geom_conaffinity[g] = 0, 0
        m.body_contype[b], m.body_conaffinity[b] = 0, 0
        m.body_gravcomp[b] = 1.0

    def _slots_for(self, sizes):
        """Slot indices for bodies of ``sizes`` fragments (growing the pool when short, up to
        its caps), and spare singles an island may split into: one per fragment of the
        compounds, as many as the pool has left (an island with too few stays whole)."""
        sizes = list(sizes)
        singles_used = sum(1 for z in sizes if z == 1)
        need_single = min(POOL_SINGLES, singles_used + sum(z for z in sizes if z > 1))
        need = {}
        for z in sizes:
            if z > 1:
                c = _capacity(z)
                need[c] = need.get(c, 0) + 1
        singles = [k for k, c in enumerate(self.caps) if c == 1]
        short = len(singles) < need_single
        for c, cnt in need.items():
            short |= sum(1 for x in self.caps if x == c) < cnt
        if short:  # doubling, so that a block compiles a handful of times, not once per fall
            grow = {c: min(max(cnt, 2 * sum(1 for x in self.caps if x == c)), POOL_COMPOUNDS)
                    for c, cnt in need.items()}
            self._grow(min(max(need_single, 2 * len(singles)), POOL_SINGLES), grow)
        free = {}
        for k, c in enumerate(self.caps):
            free.setdefault(c, []).append(k)
        for c in free:
            free[c].reverse()
        out = [free[_capacity(z)].pop() for z in sizes]
        splittable = sum(z for z in sizes if z > 1)
        reserve = free.get(1, [])[-splittable:] if splittable else []
        return out, reserve

    def _waves(self, sizes):
        """Bodies (indices into ``sizes``) in waves that fit the pool: a fall of more bodies
        than the pool holds is simulated wave after wave, each landing on the ones before."""
        waves, cur, singles, comp = [], [], 0, {}
        for j, z in enumerate(sizes):
            c = _capacity(z)
            full = singles + (c == 1) > POOL_SINGLES or (c > 1 and comp.get(c, 0) + 1 > POOL_COMPOUNDS)
            if cur and full:
                waves.append(cur)
                cur, singles, comp = [], 0, {}
            cur.append(j)
            if c == 1:
                singles += 1
            else:
                comp[c] = comp.get(c, 0) + 1
        if cur:
            waves.append(cur)
        return waves

    # -- a fall ---------------------------------------------------------------------------

    def fall(self, pose_pos, pose_rot, bodies: list[Body], present) -> Fall:
        """Simulate ``bodies`` falling among the ``present`` fragments (standing, resting,
        rubble; a bool mask), all at ``pose_pos``/``pose_rot`` (world). See the module
        docstring; returns the fall's frames.

        More bodies than the pool holds (:data:`POOL_SINGLES`, :data:`POOL_COMPOUNDS`) fall
        in waves (:meth:`_waves`): the bodies of later waves do not collide while an earlier
        one falls, then it lies where it came to rest and they land on it. Each wave's frames
        start at the fall's start."""
        waves = self._waves([len(b.frags) for b in bodies])
        if len(waves) <= 1:
            return self._fall_sized(pose_pos, pose_rot, bodies, present)
        pose_pos = np.asarray(pose_pos, float).copy()
        pose_rot = np.asarray(pose_rot, float).copy()
        present = np.asarray(present, bool).copy()
        frags = [np.concatenate([np.asarray(bodies[j].frags, np.int64) for j in w]) for w in waves]
        for f in frags:
            present[f] = False
        out = Fall({}, {})
        for w, f in zip(waves, frags):
            got = self._fall_sized(pose_pos, pose_rot, [bodies[j] for j in w], present)
            out.pos.update(got.pos)
            out.quat.update(got.quat)
            out.seconds = max(out.seconds, got.seconds)
            out.splits += got.splits
            out.at_rest &= got.at_rest
            out.steps += got.steps
            out.statics = max(out.statics, got.statics)
            out.warnings += got.warnings
            for i in f.tolist():  # where it came to rest: a static for the next waves
                pose_pos[i] = got.pos[i][-1]
                pose_rot[i] = _mat_of(got.quat[i][-1][None])[0] @ pose_rot[i]
            present[f] = True
        return out

    def _fall_sized(self, pose_pos, pose_rot, bodies, present) -> Fall:
        """One wave, simulated again with a larger MuJoCo arena when it runs out of memory,
        and with steps :data:`FINER` times shorter when MuJoCo finds it unstable (it then
        resets its state: the bodies would jump to their parking places). Still unstable, the
        fall stops at its last sound frame (counted in :attr:`Fall.warnings`)."""
        from ruinkit.errors import RuinkitError

        tries = [FINER ** k for k in range(3)]  # steps 1, 4, 16 times shorter
        while True:
            try:
                return self._fall(pose_pos, pose_rot, bodies, present, finer=tries[0], last_try=len(tries) == 1)
            except _Unstable:
                tries.pop(0)
            except mujoco.FatalError as exc:
                bigger = [x for x in ARENA_SCALES if x > self.arena_scale]
                if "out of memory" not in str(exc):
                    raise
                if not bigger:
                    raise RuinkitError(
                        f"collapse: {sum(len(b.frags) for b in bodies)} falling fragments make more contacts than "
                        f"{ARENA_SCALES[-1]:g} times MuJoCo's estimated arena holds (the parts overlap heavily); "
                        "fix the overlapping meshes or --exclude the building") from exc
                self._compile(self.caps, arena_scale=bigger[0])

    def _fall(self, pose_pos, pose_rot, bodies, present, finer=1, last_try=True) -> Fall:
        """One wave with steps ``finer`` times shorter; unstable, it raises :class:`_Unstable`
        unless ``last_try`` (then it stops at its last sound frame)."""
        s, F = self.s, self.F
        mpu = s.meters_per_unit
        out = Fall({}, {})
        if not bodies:
            return out
        max_frames = int(np.floor(s.max_seconds * s.fps + 1e-9))
        rest_frames = max(1, int(np.ceil(s.rest_time * s.fps)))
        pose_pos = np.asarray(pose_pos, float).copy()
        pose_rot = np.asarray(pose_rot, float).copy()
        bodies = [Body(np.asarray(b.frags, np.int64), np.asarray(b.v, float) / mpu, np.asarray(b.w, float), b.ghost)
                  for b in bodies]
        slots, spare = self._slots_for([len(b.frags) for b in bodies])
        m = self.model
        # statics: present, not moving, at their poses
        moving = np.concatenate([b.frags for b in bodies])
        static = np.asarray(present, bool).copy()
        static[moving] = False
        key = np.concatenate([pose_pos, pose_rot.reshape(-1, 9)], axis=1)
        moved = np.nonzero(static & (np.abs(key - self.pose_key) > 0).any(1))[0]
        if len(moved):
            self._place_statics(moved, pose_pos, pose_rot)
            self.pose_key[moved] = key[moved]
            self._refit(0, np.zeros(3), np.eye(3), geoms=self.sgeom[moved])
        m.geom_contype[self.sgeom] = np.where(static, 1, 0)
        m.geom_conaffinity[self.sgeom] = np.where(static, 1, 0)
        out.statics = int(static.sum())
        self._park_all()
        origins = [self._set_slot(k, b.frags, pose_pos, pose_rot, b.ghost) for k, b in zip(slots, bodies)]
        policy = np.full(m.ntree, int(mujoco.mjtSleepPolicy.mjSLEEP_INIT))
        policy[self.tree[slots]] = int(mujoco.mjtSleepPolicy.mjSLEEP_AUTO_ALLOWED)
        # the singles an island may split into stay awake, parked (MuJoCo has no call that
        # wakes a tree in the middle of a run)
        policy[self.tree[spare]] = int(mujoco.mjtSleepPolicy.mjSLEEP_NEVER)
        m.tree_sleep_policy[:] = policy
        d = self.data
        mujoco.mj_resetData(m, d)
        for k, b, o in zip(slots, bodies, origins):
            qa, da = self.slot_qpos[k], self.slot_dof[k]
            d.qpos[qa:qa + 3] = o
            d.qpos[qa + 3:qa + 7] = [1.0, 0.0, 0.0, 0.0]
            d.qvel[da:da + 3] = F @ b.v
            d.qvel[da + 3:da + 6] = F @ b.w  # the body starts unrotated: local == world axes
        mujoco.mj_forward(m, d)
        lifted = self._ignore_overlaps(slots, 0.5 * s.skin / mpu)
        m.opt.timestep = self.step / finer
        sound = warning_count(d)
        for k, b in zip(slots, bodies):
            if k in lifted:  # started inside the ground field: lifted onto it
                pose_pos[b.frags] += lifted[k] * (F.T @ [0.0, 0.0, 1.0])
        order = moving  # fragment order of the frame arrays
        slot_of = np.full(self.n, -1, np.int64)
        slot_of[order] = np.arange(len(order))
        active = list(zip(slots, bodies))
        base_rot = pose_rot[order].copy()
        pos_frames, rot_frames = [pose_pos[order].copy()], [np.repeat(np.eye(3)[None], len(order), axis=0)]
        lay = self._layout(active, pose_pos, pose_rot, slot_of)
        prev_v = None
        # a body at rest leaves the simulation at once and becomes a static collider where it
        # lies (as rubble is in later falls): slower than rest_speed, or (contact jitter)
        # within 1 cm and 2 degrees of one pose, for rest_time
        move_tol, turn_tol = 0.01 / mpu, np.radians(2.0)
        quiet = np.zeros(len(active), np.int64)
        ref_P, ref_R, _, _ = self._states(lay["slots"])
        frame_no = 0
        while frame_no < max_frames and active:
            before = d.qvel[self.slot_dof[lay["slots"]][:, None] + np.arange(3)]
            mujoco.mj_step(m, d, nstep=self.sub * finer)
            if warning_count(d) > sound:  # MuJoCo reset its state: this frame is lost
                if not last_try:
                    m.opt.timestep = self.step
                    raise _Unstable()
                out.warnings += warning_count(d) - sound
                self._freeze(active, pose_pos, pose_rot)
                active = []
                break
            self._clamp(lay["slots"], s.max_speed / mpu, 60.0, before, s.max_push / mpu)
            frame_no += 1
            out.steps += self.sub * finer
            P, Rw, v, w = self._states(lay["slots"])
            x = np.einsum("fij,fj->fi", Rw[lay["bidx"]], lay["rel"]) + P[lay["bidx"]]
            rot = Rw[lay["bidx"]] @ lay["start"]
            xs = pos_frames[-1].copy()  # frozen bodies keep their last pose
            rs = rot_frames[-1].copy()
            xs[lay["order"]] = x
            rs[lay["order"]] = rot @ np.transpose(base_rot[lay["order"]], (0, 2, 1))
            pos_frames.append(xs)
            rot_frames.append(rs)
            pose_pos[lay["frags"]] = x
            pose_rot[lay["frags"]] = rot
            speed = (np.linalg.norm(v, axis=1) + np.linalg.norm(w, axis=1) * lay["extent"]) * mpu
            turn = np.arccos(np.clip((np.trace(np.einsum("bji,bjk->bik", ref_R, Rw), axis1=1, axis2=2) - 1) / 2,
                                     -1.0, 1.0))
            still = (np.linalg.norm(P - ref_P, axis=1) < move_tol) & (turn < turn_tol)
            ref_P[~still], ref_R[~still] = P[~still], Rw[~still]
            quiet = np.where(still | (speed < s.rest_speed), quiet + 1, 0)
            if s.sleep > 0:  # asleep in MuJoCo: at rest
                quiet[d.tree_awake[self.tree[lay["slots"]]] == 0] = rest_frames
            split = None
            if prev_v is not None:
                jump = np.linalg.norm(v - prev_v, axis=1) * mpu
                hard = np.nonzero((lay["size"] > 1) & (jump > s.break_speed) & (quiet < rest_frames))[0]
                split = None  # all islands hit this frame at once, as many as the spare singles take
                room = len(spare)
                for k in hard.tolist():
                    if lay["size"][k] <= room:
                        split = (split or set()) | {k}
                        room -= int(lay["size"][k])
            prev_v = v.copy()
            done = np.nonzero(quiet >= rest_frames)[0]
            if split is None and not len(done):
                continue
            keep = np.ones(len(active), bool)
            if len(done):
                self._freeze([active[k] for k in done], pose_pos, pose_rot)
                keep[done] = False
            if split is not None:
                out.splits += len(split)
                grown = self._split(active, split, P, v, w, pose_pos, pose_rot, spare)
                kept = [a for k, a in enumerate(active) if keep[k] and k not in split]
                active = kept + grown
                quiet = np.concatenate([quiet[[k for k in range(len(keep)) if keep[k] and k not in split]],
                                        np.zeros(len(grown), np.int64)])
            else:
                active = [a for k, a in enumerate(active) if keep[k]]
                quiet = quiet[keep]
            if not active:
                break
            lay = self._layout(active, pose_pos, pose_rot, slot_of)
            ref_P, ref_R, _, _ = self._states(lay["slots"])
            prev_v = None if split is not None else v[keep]
        m.opt.timestep = self.step
        out.at_rest = not active
        out.seconds = frame_no / s.fps
        pos_all = np.stack(pos_frames, axis=1)  # (m, frames, 3)
        rot_all = np.stack(rot_frames, axis=1)  # (m, frames, 3, 3)
        quat_all = quat_of_matrix(rot_all.reshape(-1, 3, 3)).reshape(len(order), -1, 4)
        out.pos = {int(i): pos_all[k] for k, i in enumerate(order)}
        out.quat = {int(i): quat_all[k] for k, i in enumerate(order)}
        return out

    def _freeze(self, done, pose_pos, pose_rot):
        """Bodies at rest become static colliders where they lie; their slots are parked."""
        m, d = self.model, self.data
        frags = np.concatenate([b.frags for _, b in done])
        self._place_statics(frags, pose_pos, pose_rot)
        self.pose_key[frags] = np.concatenate([pose_pos[frags], pose_rot[frags].reshape(-1, 9)], axis=1)
        # a body that passes through others (ghost chunks of a failing roof, pairs that
        # started overlapping: contype 2) may come to rest inside one still moving: as a
        # static it collides only with the normal bodies (class (8, 0)), not with those
        for slot, b in done:
            ghost = m.body_contype[self.slot_body[slot]] == 2
            m.geom_contype[self.sgeom[b.frags]], m.geom_conaffinity[self.sgeom[b.frags]] = (8, 0) if ghost else (1, 1)
        self._refit(0, np.zeros(3), np.eye(3), geoms=self.sgeom[frags])
        for slot, _ in done:
            self._park(slot)
            qa, da = self.slot_qpos[slot], self.slot_dof[slot]
            d.qpos[qa:qa + 7] = self.park_q[qa:qa + 7]
            d.qvel[da:da + 6] = 0.0


    def _split(self, active, split, P, v, w, pose_pos, pose_rot, spare):
        """Islands hit hard this frame break into their fragments: each takes a single slot,
        with the velocity of its point of the island; the rest of the world goes on as it was.
        Returns the new (slot, body) pairs."""
        m, d, F = self.model, self.data, self.F
        new = []
        for k, (slot, b) in enumerate(active):
            if k not in split:
                continue
            self._park(slot)
            qa, da = self.slot_qpos[slot], self.slot_dof[slot]
            d.qpos[qa:qa + 7] = self.park_q[qa:qa + 7]
            d.qvel[da:da + 6] = 0.0
            for i in b.frags:
                k1 = spare.pop()
                o = self._set_slot(k1, np.array([i]), pose_pos, pose_rot, b.ghost)
                qa, da = self.slot_qpos[k1], self.slot_dof[k1]
                d.qpos[qa:qa + 3] = o
                d.qpos[qa + 3:qa + 7] = [1.0, 0.0, 0.0, 0.0]
                vi = v[k] + np.cross(w[k], pose_pos[i] - P[k])
                d.qvel[da:da + 3] = F @ vi
                d.qvel[da + 3:da + 6] = F @ w[k]
                new.append((k1, Body(np.array([i]), vi, w[k], b.ghost)))
        mujoco.mj_forward(m, d)
        return new

    def _layout(self, active, pose_pos, pose_rot, slot_of):
        """Where each moving fragment sits in its body: slot, offset from the body origin and
        rotation at the body's start (world), and per body its size and reach."""
        slots = np.array([k for k, _ in active], np.int64)
        frags = np.concatenate([b.frags for _, b in active])
        size = np.array([len(b.frags) for _, b in active])
        bidx = np.repeat(np.arange(len(active)), size)
        origins, rot0, _, _ = self._states(slots)
        rel = np.einsum("bji,bj->bi", rot0[bidx], pose_pos[frags] - origins[bidx])
        ext = np.zeros(len(active))
        np.maximum.at(ext, bidx, np.linalg.norm(pose_pos[frags] - origins[bidx], axis=1))
        one = size == 1
        ext[one] = self.half_span[frags[np.cumsum(size) - 1][one]]
        start = np.einsum("fji,fjk->fik", rot0[bidx], pose_rot[frags])
        return dict(slots=slots, frags=frags, bidx=bidx, rel=rel, size=size, extent=ext, start=start,
                    order=slot_of[frags])

    def _states(self, slots):
        """Bodies of ``slots``: origins (b, 3), rotations (b, 3, 3), linear velocities at the
        origins (b, 3) and angular velocities (b, 3), world frame (not z-up)."""
        d, R = self.data, self.F
        # from qpos, not xpos/xmat: after mj_step those are the kinematics before its last
        # integration (a substep behind)
        q = d.qpos[self.slot_qpos[slots][:, None] + np.arange(7)]
        rz = _mat_of(q[:, 3:])
        qv = d.qvel[self.slot_dof[slots][:, None] + np.arange(6)]
        pos = q[:, :3] @ R
        rot = np.einsum("ji,bjk,kl->bil", R, rz, R)
        v = qv[:, :3] @ R
        w = np.einsum("bij,bj->bi", rz, qv[:, 3:]) @ R
        return pos, rot, v, w

    def _clamp(self, slots, max_lin, max_ang, before=None, max_push=None):
        """Speed limits after a frame: linear and angular, and what contacts gave each body
        beyond gravity (the change of its velocity from ``before``, z-up frame), at most
        ``max_push`` along that change. A thin piece that goes deeper into another than its
        thickness in one step is pushed out by MuJoCo's stiff contact spring at tens of m/s
        (glass shards of the town flew 40-90 m); a contact without restitution only stops
        what comes in, so the outgoing part of a push is what is limited (PhysX has the same
        limit, maxDepenetrationVelocity)."""
        idx = self.slot_dof[slots][:, None] + np.arange(6)
        qv = self.data.qvel[idx]
        changed = False
        if before is not None:
            dv = qv[:, :3] - before - self.model.opt.gravity * (self.sub * self.step)
            size = np.linalg.norm(dv, axis=1)
            n = dv / np.maximum(size, 1e-12)[:, None]
            out = (qv[:, :3] * n).sum(1) - max_push
            hard = (out > 0) & (size > max_push)
            if hard.any():
                qv[hard, :3] -= out[hard, None] * n[hard]
                changed = True
        for sl, top in ((slice(0, 3), max_lin), (slice(3, 6), max_ang)):
            sp = np.linalg.norm(qv[:, sl], axis=1)
            fast = sp > top
            if fast.any():
                qv[fast, sl] *= (top / sp[fast])[:, None]
                changed = True
        if changed:
            self.data.qvel[idx] = qv

    def _ignore_overlaps(self, slots, depth):
        """Pairs that start interpenetrating by more than ``depth`` stop colliding (MuJoCo
        would resolve the overlap by shooting the body out): a static that a body starts
        inside (a pane in its frame's hull) collides with nothing in this fall; bodies that
        start inside each other collide with the ground, the statics and the other bodies,
        not with each other (class (2, 1)); a body that starts inside the ground field is
        lifted onto it. Returns {slot: lift} (physics frame, along z)."""
        m, d = self.model, self.data
        if d.ncon == 0:
            return {}
        c = d.contact
        geoms = np.stack([c.geom1[:d.ncon], c.geom2[:d.ncon]], 1) if hasattr(c, "geom1") else c.geom[:d.ncon]
        deep = c.dist[:d.ncon] < -depth
        if not deep.any():
            return {}
        body_slot = {int(self.slot_body[k]): k for k in slots}
        changed = False
        hfield = m.geom_type == _HFIELD
        lift = {}
        for (g1, g2), dist in zip(geoms[deep], c.dist[:d.ncon][deep]):
            b1, b2 = int(m.geom_bodyid[g1]), int(m.geom_bodyid[g2])
            if b1 in body_slot and b2 in body_slot:
                for b in (b1, b2):
                    g = self.slot_geom[body_slot[b]]
                    on = m.geom_contype[g] > 0
                    m.geom_contype[g[on]] = 2
                    m.geom_conaffinity[g[on]] = 1 | (m.geom_conaffinity[g[on]] & 4)
                    m.body_contype[b] = 2
                    m.body_conaffinity[b] = 1 | (m.body_conaffinity[b] & 4)
                changed = True
            elif hfield[g1] or hfield[g2]:
                # a body that starts inside the ground field (a wall's foot below the tiles'
                # top) would be shot out of it: it starts lifted onto the surface instead
                b = b2 if hfield[g1] else b1
                if b in body_slot:
                    lift[b] = max(lift.get(b, 0.0), float(-dist))
            else:
                for g, b in ((g1, b1), (g2, b2)):
                    if b == 0 and 1 <= g <= self.n:
                        m.geom_contype[g], m.geom_conaffinity[g] = 0, 0
                        changed = True
        for b, h in sorted(lift.items()):
            d.qpos[self.slot_qpos[body_slot[b]] + 2] += h
            changed = True
        if changed:
            mujoco.mj_forward(m, d)
        return {body_slot[b]: h for b, h in lift.items()}


#: Arena sizes tried, as multiples of the estimate, when heavily overlapping fragments (a
#: triangle soup) make more contacts than the estimate holds: MuJoCo then stops with
#: "mj_stackAlloc: out of memory"; the fall is simulated again, from the start, with more.
ARENA_SCALES = (1.0, 8.0, 32.0)

#: A fall MuJoCo finds unstable is simulated again with steps this many times shorter, then
#: that again; still unstable, it stops at its last sound frame.
FINER = 4


class _Unstable(Exception):
    """MuJoCo warned (bad accelerations) in a fall: simulate it again with shorter steps."""


#: The most 1-geom slots and the most slots of each compound capacity a world's pool holds:
#: compiling a model costs about the square of its bodies (10,475 slots: 69 s; 1,000: ~1 s),
#: so a fall with more bodies falls in waves (:meth:`BlockWorld.fall`).
POOL_SINGLES = 1024
POOL_COMPOUNDS = 64


def _capacity(z):
    """Geoms of the pool slot a body of ``z`` fragments takes: 1, or the next power of 4."""
    return 1 if z == 1 else 4 ** int(np.ceil(np.log(z) / np.log(4) - 1e-9))


def fall(shapes, pose_pos, pose_rot, bodies: list[Body], static_idx, ground_h, up, s: SimSettings) -> Fall:
    """One fall in a world of its own: ``bodies`` among the fragments ``static_idx`` (all
    fragments at ``pose_pos``/``pose_rot``; ``shapes`` per fragment, rest orientation,
    centroid at 0). The collapse keeps one :class:`BlockWorld` per block instead."""
    world = BlockWorld(shapes, pose_pos, up, ground_h, s)
    present = np.zeros(len(shapes), bool)
    present[np.asarray(static_idx, np.int64)] = True
    return world.fall(pose_pos, pose_rot, bodies, present)

"""Rigid-body fall of fragments and islands with MuJoCo.

Why MuJoCo: measured on this (shared, 2-core) machine with piles of random convex hulls
(see docs/collapse.md): CG solver, 20 iterations, 5 ms steps: 500 hulls 1.2-1.8 s per
simulated second, 2,000 hulls 6.6-10.6 s; PyBullet 3.2.7 (10 solver iterations, 5 ms):
2.5 s and 18 s. MuJoCo is maintained, deterministic single-threaded, takes convex hulls of
mesh assets itself and is already a dependency. (Newton needs a CUDA device and Warp; not
measured here.)

The world, in scene units along the stage's up axis: an infinite ground plane, every
standing or resting fragment near the fall as a static convex hull, and one free body per
falling island (the island's fragments are geoms of that body: it falls as one rigid body).
An island whose velocity changes by more than ``break_speed`` within one frame (a hard
impact) splits into its fragments, each keeping the velocity of its point of the island;
the model is rebuilt and the fall goes on. The fall stops when everything has been slower
than ``rest_speed`` for ``rest_time``, or after ``max_seconds``.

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
    rest_speed: float = 0.15  # m/s
    rest_time: float = 0.3  # s
    max_seconds: float = 6.0
    step: float = 1 / 120  # s, upper bound; the real step divides a frame evenly
    iterations: int = 20
    reach: float = 3.0  # m: static fragments farther than this from the fall are left out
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


def _matrix_to_quat(m):
    q = Rotation.from_matrix(m).as_quat()
    return q[..., [3, 0, 1, 2]]


def _frame_zup(up: np.ndarray) -> np.ndarray:
    """Rotation taking world vectors into a frame where ``up`` is +z (MuJoCo's gravity)."""
    up = up / np.linalg.norm(up)
    if abs(up[2] - 1.0) < 1e-12:
        return np.eye(3)
    return Rotation.align_vectors([[0, 0, 1]], [up])[0].as_matrix()


class _World:
    """One compiled MuJoCo model of statics + free bodies (rebuilt when an island splits)."""

    def __init__(self, shapes, pose_pos, pose_rot, bodies, static_idx, ground_h, frame, s: SimSettings, step):
        self.bodies = bodies
        self.static_idx = np.asarray(static_idx, np.int64)
        spec = mujoco.MjSpec()
        spec.option.timestep = step
        spec.option.solver = mujoco.mjtSolver.mjSOL_CG
        spec.option.iterations = s.iterations
        spec.option.gravity = [0.0, 0.0, -G / s.meters_per_unit]
        if s.sleep > 0:  # MuJoCo 4 puts bodies at rest to sleep: no solver work for them
            spec.option.enableflags |= mujoco.mjtEnableBit.mjENBL_SLEEP
            spec.option.sleep_tolerance = s.sleep / s.meters_per_unit
        spec.compiler.degree = False
        # MuJoCo's arena (contacts, constraints) is sized up front; its default is too small
        # for thousands of bodies in contact
        spec.memory = int((32e6 + 40e3 * len(bodies) + 2e3 * len(static_idx)) * s.arena_scale)
        # stiffer contacts than MuJoCo's default (timeconst 0.02 s): resting piles sink less
        spec.default.geom.solref = [max(0.01, 2.5 * step), 1.0]
        spec.default.geom.solimp = [0.95, 0.99, 0.001, 0.5, 2.0]
        w = spec.worldbody
        plane = w.add_geom()
        plane.type = mujoco.mjtGeom.mjGEOM_PLANE
        plane.size = [0, 0, 1]
        plane.pos = [0.0, 0.0, float(ground_h)]
        plane.friction = [s.friction, 0.005, 0.0001]
        dens = s.density * s.meters_per_unit ** 3  # kg per cubic scene unit
        self.R = frame

        def add_mesh(name, verts):
            m = spec.add_mesh()
            m.name = name
            m.uservert = np.ascontiguousarray(verts, float).ravel().tolist()
            # static hulls need no inertia: the cheaper legacy computation (about 20 % less
            # compile time); moving ones get the exact inertia of their convex hull
            m.inertia = (mujoco.mjtMeshInertia.mjMESH_INERTIA_LEGACY if name.startswith("s")
                         else mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX)

        # collision classes (contype, conaffinity): ground and statics (1, 1), moving geoms
        # (3, 3); :meth:`ignore_overlaps` changes them at run time, no recompile
        for i in static_idx:
            add_mesh(f"s{i}", (shapes[i] @ (frame @ pose_rot[i]).T))
            g = w.add_geom()
            g.type = mujoco.mjtGeom.mjGEOM_MESH
            g.meshname = f"s{i}"
            g.pos = (frame @ pose_pos[i]).tolist()
            g.friction = [s.friction, 0.005, 0.0001]
        self.origins = []
        for k, b in enumerate(bodies):
            origin = frame @ pose_pos[b.frags].mean(0)
            self.origins.append(origin)
            body = w.add_body()
            body.name = f"b{k}"
            body.pos = origin.tolist()
            body.add_freejoint()
            for i in b.frags:
                add_mesh(f"d{i}", shapes[i] @ (frame @ pose_rot[i]).T + (frame @ pose_pos[i] - origin))
                g = body.add_geom()
                g.type = mujoco.mjtGeom.mjGEOM_MESH
                g.meshname = f"d{i}"
                g.density = dens
                g.friction = [s.friction, 0.005, 0.0001]
                g.contype, g.conaffinity = (2, 1) if b.ghost else (3, 3)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        for k, b in enumerate(bodies):
            adr = self.model.jnt_dofadr[k]
            self.data.qvel[adr:adr + 3] = frame @ b.v
            self.data.qvel[adr + 3:adr + 6] = frame @ b.w  # body starts unrotated: local == world axes
        mujoco.mj_forward(self.model, self.data)

    def overlaps(self, depth):
        """Pairs that start interpenetrating by more than ``depth``: ({(static frag, body)},
        {(body, body)})."""
        m, d = self.model, self.data
        nb = len(self.bodies)
        statics, dyn = set(), set()
        if d.ncon == 0:
            return statics, dyn
        c = d.contact
        geoms = np.stack([c.geom1[:d.ncon], c.geom2[:d.ncon]], 1) if hasattr(c, "geom1") else c.geom[:d.ncon]
        deep = c.dist[:d.ncon] < -depth
        world_geoms = np.nonzero(m.geom_bodyid == 0)[0]
        static_of = {int(g): int(i) for g, i in zip(world_geoms[1:], [i for i in self.static_idx])}
        for (g1, g2) in geoms[deep]:
            b1, b2 = int(m.geom_bodyid[g1]), int(m.geom_bodyid[g2])
            if 1 <= b1 <= nb and 1 <= b2 <= nb:
                dyn.add((min(b1, b2) - 1, max(b1, b2) - 1))
            elif 1 <= b1 <= nb and int(g2) in static_of:
                statics.add((static_of[int(g2)], b1 - 1))
            elif 1 <= b2 <= nb and int(g1) in static_of:
                statics.add((static_of[int(g1)], b2 - 1))
        return statics, dyn

    def ignore_overlaps(self, statics, dyn):
        """Stop the pairs that start interpenetrating from colliding (MuJoCo would resolve the
        overlap by shooting the body out): a static that a body starts inside (a pane in its
        frame's hull) collides with nothing; bodies that start inside each other collide with
        the ground, the statics and the other bodies, not with each other (class (2, 1))."""
        m = self.model
        world_geoms = np.nonzero(m.geom_bodyid == 0)[0][1:]  # after the ground plane, in static order
        geom_of = dict(zip(self.static_idx.tolist(), world_geoms.tolist()))
        for i, _ in statics:
            g = geom_of[i]
            m.geom_contype[g] = 0
            m.geom_conaffinity[g] = 0
        for pair in dyn:
            for k in pair:
                sel = m.geom_bodyid == k + 1
                m.geom_contype[sel] = 2
                m.geom_conaffinity[sel] = 1
        mujoco.mj_forward(m, self.data)

    def states(self):
        """All free bodies at once: origins (b, 3), rotations (b, 3, 3), linear velocities at
        the origins (b, 3) and angular velocities (b, 3), world frame (not z-up)."""
        d, R = self.data, self.R
        nb = len(self.bodies)
        rz = d.xmat[1:nb + 1].reshape(nb, 3, 3)
        qv = d.qvel.reshape(nb, 6)
        pos = d.xpos[1:nb + 1] @ R
        rot = np.einsum("ji,bjk,kl->bil", R, rz, R)
        v = qv[:, :3] @ R
        w = np.einsum("bij,bj->bi", rz, qv[:, 3:]) @ R
        return pos, rot, v, w

    def clamp(self, max_lin, max_ang):
        qv = self.data.qvel.reshape(len(self.bodies), 6)
        for sl, top in ((slice(0, 3), max_lin), (slice(3, 6), max_ang)):
            sp = np.linalg.norm(qv[:, sl], axis=1)
            fast = sp > top
            if fast.any():
                qv[fast, sl] *= (top / sp[fast])[:, None]


_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
             mujoco.mjtWarning.mjWARN_CONTACTFULL, mujoco.mjtWarning.mjWARN_CNSTRFULL, mujoco.mjtWarning.mjWARN_INERTIA)


def warning_count(data) -> int:
    """MuJoCo warnings raised on ``data`` so far (instability: MuJoCo then resets the state)."""
    return int(sum(data.warning[w].number for w in _WARNINGS))


def _make_world(shapes, pose_pos, pose_rot, bodies, statics, ground_h, frame, s, step):
    world = _World(shapes, pose_pos, pose_rot, bodies, statics, ground_h, frame, s, step)
    ex, ex_dyn = world.overlaps(0.5 * s.skin / s.meters_per_unit)
    if ex or ex_dyn:
        world.ignore_overlaps(sorted(ex), sorted(ex_dyn))
    return world


class _Layout:
    """Where each moving fragment sits in its body: body index, offset from the body origin
    and rotation at the body's start (world), and per body its size and reach."""

    def __init__(self, world, shapes, pose_pos, pose_rot, slot):
        R = world.R
        self.frags = np.concatenate([b.frags for b in world.bodies])
        self.slots = np.array([slot[int(i)] for i in self.frags], np.int64)
        self.bidx = np.concatenate([np.full(len(b.frags), k) for k, b in enumerate(world.bodies)])
        origins = np.asarray(world.origins) @ R  # z-up frame -> world
        self.rel = pose_pos[self.frags] - origins[self.bidx]
        self.start = pose_rot[self.frags].copy()
        self.size = np.array([len(b.frags) for b in world.bodies])
        ext = np.zeros(len(world.bodies))
        np.maximum.at(ext, self.bidx, np.linalg.norm(self.rel, axis=1))
        for k, b in enumerate(world.bodies):
            if len(b.frags) == 1:
                ext[k] = np.linalg.norm(np.ptp(shapes[b.frags[0]], axis=0)) / 2
        self.extent = ext


def shrink(verts: np.ndarray, skin: float) -> np.ndarray:
    """Collision hull pulled in by about ``skin`` (corners move ``skin * sqrt(3)`` towards the
    centroid): neighbours that touch exactly would otherwise start in contact, and a contact
    normal between coplanar faces is arbitrary enough to pin a thrown fragment in place."""
    r = np.linalg.norm(verts, axis=1, keepdims=True)
    step = np.minimum(skin * np.sqrt(3.0), 0.25 * r)
    return verts - verts / np.maximum(r, 1e-30) * step


def nearby(shapes, pose_pos, pose_rot, candidates, moving, reach):
    """Static candidates whose bounding spheres come within ``reach`` of a moving fragment's
    bounding sphere. Per fragment, not the bounds of them all: a wall top crumbling on four
    sides of a building needs the fragments near each piece, not the whole building."""
    from scipy.spatial import cKDTree

    if not len(candidates) or not len(moving):
        return np.zeros(0, np.int64)
    radius = np.array([np.sqrt((shapes[i] ** 2).sum(axis=1).max()) for i in moving])
    cand = np.asarray(candidates, np.int64)
    rc = np.array([np.sqrt((shapes[i] ** 2).sum(axis=1).max()) for i in cand])
    tree = cKDTree(pose_pos[cand])
    hits = tree.query_ball_point(pose_pos[moving], radius + reach + rc.max())
    idx = np.unique(np.concatenate([np.asarray(h, np.int64) for h in hits])) if len(hits) else np.zeros(0, np.int64)
    if not len(idx):
        return np.zeros(0, np.int64)
    # exact test per pair is not needed: the ball already bounds the largest static; trim
    # the ones that only the largest radius let in
    d, _ = cKDTree(pose_pos[moving]).query(pose_pos[cand[idx]])
    keep = d <= radius.max() + reach + rc[idx]
    return cand[idx[keep]]


#: Arena sizes tried, as multiples of the estimate, when heavily overlapping fragments (a
#: triangle soup) make more contacts than the estimate holds: MuJoCo then stops with
#: "mj_stackAlloc: out of memory"; the fall is simulated again, from the start, with more.
ARENA_SCALES = (1.0, 8.0, 32.0)


def fall(shapes, pose_pos, pose_rot, bodies: list[Body], static_idx, ground_h, up, s: SimSettings) -> Fall:
    """:func:`_fall`, again with a larger MuJoCo arena when the contacts overflow it."""
    from dataclasses import replace

    from ruinkit.errors import RuinkitError

    for scale in ARENA_SCALES:
        try:
            return _fall(shapes, pose_pos, pose_rot, bodies, static_idx, ground_h, up, replace(s, arena_scale=scale))
        except mujoco.FatalError as exc:
            if "out of memory" not in str(exc):
                raise
    raise RuinkitError(f"collapse: {sum(len(b.frags) for b in bodies)} falling fragments make more contacts than "
                       f"{ARENA_SCALES[-1]:g} times MuJoCo's estimated arena holds (the parts overlap heavily); "
                       "fix the overlapping meshes or --exclude the building")


def _fall(shapes, pose_pos, pose_rot, bodies: list[Body], static_idx, ground_h, up, s: SimSettings) -> Fall:
    """Simulate ``bodies`` falling among the static fragments; see the module docstring.

    shapes : list of (k, 3) float vertices per fragment (rest orientation, centroid at 0)
    pose_pos : (n, 3) float; pose_rot : (n, 3, 3) float; current poses of all fragments
    static_idx : (m,) int, fragments that do not move (standing, rubble)
    ground_h : height of the ground plane along ``up`` (a unit (3,) vector)
    """
    frame = _frame_zup(np.asarray(up, float))
    sub = max(1, int(np.ceil((1.0 / s.fps) / s.step)))
    step = (1.0 / s.fps) / sub
    mpu = s.meters_per_unit
    max_frames = int(np.floor(s.max_seconds * s.fps + 1e-9))
    rest_frames = max(1, int(np.ceil(s.rest_time * s.fps)))
    pose_pos = pose_pos.copy()
    pose_rot = pose_rot.copy()
    moving = np.concatenate([b.frags for b in bodies]) if bodies else np.zeros(0, np.int64)
    out = Fall({}, {})
    if not bodies:
        return out
    statics = nearby(shapes, pose_pos, pose_rot, static_idx, moving, s.reach / mpu + max(
        [np.linalg.norm(b.v) for b in bodies]) / mpu)
    out.statics = len(statics)
    skin = s.skin / mpu
    shapes = {int(i): shrink(shapes[i], skin) for i in np.concatenate([moving, statics])}
    bodies = [Body(np.asarray(b.frags, np.int64), np.asarray(b.v, float) / mpu, np.asarray(b.w, float), b.ghost)
              for b in bodies]
    order = np.concatenate([b.frags for b in bodies])  # fragment order of the frame arrays
    slot = {int(i): k for k, i in enumerate(order)}
    base_rot = pose_rot[order].copy()
    pos_frames, rot_frames = [pose_pos[order].copy()], [np.repeat(np.eye(3)[None], len(order), axis=0)]
    world = _make_world(shapes, pose_pos, pose_rot, bodies, statics, ground_h, frame, s, step)
    lay = _Layout(world, shapes, pose_pos, pose_rot, slot)
    prev_v = None
    quiet = 0
    frame_no = 0
    while frame_no < max_frames:
        mujoco.mj_step(world.model, world.data, nstep=sub)
        world.clamp(s.max_speed / mpu, 60.0)
        frame_no += 1
        out.steps += sub
        P, Rw, v, w = world.states()
        x = np.einsum("fij,fj->fi", Rw[lay.bidx], lay.rel) + P[lay.bidx]
        rot = Rw[lay.bidx] @ lay.start
        xs = np.empty_like(pos_frames[0])
        rs = np.empty_like(rot_frames[0])
        xs[lay.slots] = x
        rs[lay.slots] = rot @ np.transpose(base_rot[lay.slots], (0, 2, 1))
        pos_frames.append(xs)
        rot_frames.append(rs)
        pose_pos[lay.frags] = x
        pose_rot[lay.frags] = rot
        speed = (np.linalg.norm(v, axis=1) + np.linalg.norm(w, axis=1) * lay.extent) * mpu
        split = None
        if prev_v is not None:
            jump = np.linalg.norm(v - prev_v, axis=1) * mpu
            hard = np.nonzero((lay.size > 1) & (jump > s.break_speed))[0]
            split = set(hard.tolist()) if len(hard) else None  # all islands hit this frame: one rebuild
        prev_v = v.copy()
        quiet = quiet + 1 if speed.max() < s.rest_speed else 0
        if s.sleep > 0 and world.data.nbody_awake <= 1:
            quiet = rest_frames
        if quiet >= rest_frames:
            break
        if split is not None:
            out.splits += len(split)
            new_bodies = []
            for k, b in enumerate(world.bodies):
                if k not in split:
                    new_bodies.append(Body(b.frags, v[k], w[k], b.ghost))
                    continue
                for i in b.frags:
                    new_bodies.append(Body(np.array([i]), v[k] + np.cross(w[k], pose_pos[i] - P[k]), w[k],
                                           b.ghost))
            # velocities above are per scene unit: _World takes them as given
            out.warnings += warning_count(world.data)
            world = _make_world(shapes, pose_pos, pose_rot, new_bodies, statics, ground_h, frame, s, step)
            lay = _Layout(world, shapes, pose_pos, pose_rot, slot)
            prev_v = None
    out.warnings += warning_count(world.data)
    out.at_rest = quiet >= rest_frames
    out.seconds = frame_no / s.fps
    pos_all = np.stack(pos_frames, axis=1)  # (m, frames, 3)
    rot_all = np.stack(rot_frames, axis=1)  # (m, frames, 3, 3)
    quat_all = _matrix_to_quat(rot_all.reshape(-1, 3, 3)).reshape(len(order), -1, 4)
    out.pos = {int(i): pos_all[k] for k, i in enumerate(order)}
    out.quat = {int(i): quat_all[k] for k, i in enumerate(order)}
    return out

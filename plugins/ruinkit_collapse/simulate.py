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
    rest_speed: float = 0.1  # m/s
    rest_time: float = 0.3  # s
    max_seconds: float = 6.0
    step: float = 1 / 120  # s, upper bound; the real step divides a frame evenly
    iterations: int = 20
    reach: float = 3.0  # m: static fragments farther than this from the fall are left out
    sleep: float = 0.02  # m/s: MuJoCo's sleep tolerance (0: off)
    skin: float = 0.003  # m: collision hulls are this much smaller than the fragments


@dataclass
class Body:
    """A falling body: fragment indices, initial linear (at its first fragment's centroid
    mean) and angular velocity, world, in m/s and rad/s."""

    frags: np.ndarray
    v: np.ndarray = field(default_factory=lambda: np.zeros(3))
    w: np.ndarray = field(default_factory=lambda: np.zeros(3))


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


def _quat_to_matrix(q):
    return Rotation.from_quat(np.asarray(q)[..., [1, 2, 3, 0]]).as_matrix()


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
        spec.memory = int(32e6 + 40e3 * len(bodies) + 2e3 * len(static_idx))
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
            m.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX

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
            body.pos = origin.tolist()
            body.add_freejoint()
            for i in b.frags:
                add_mesh(f"d{i}", shapes[i] @ (frame @ pose_rot[i]).T + (frame @ pose_pos[i] - origin))
                g = body.add_geom()
                g.type = mujoco.mjtGeom.mjGEOM_MESH
                g.meshname = f"d{i}"
                g.density = dens
                g.friction = [s.friction, 0.005, 0.0001]
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        for k, b in enumerate(bodies):
            adr = self.model.jnt_dofadr[k]
            self.data.qvel[adr:adr + 3] = frame @ b.v
            self.data.qvel[adr + 3:adr + 6] = frame @ b.w  # body starts unrotated: local == world axes
        mujoco.mj_forward(self.model, self.data)

    def state(self, k):
        """(origin pos, rotation matrix, linear v at origin, angular w), world frame (not z-up)."""
        d, R = self.data, self.R
        bid = k + 1
        adr = self.model.jnt_dofadr[k]
        rot = d.xmat[bid].reshape(3, 3)
        v = d.qvel[adr:adr + 3]
        w = rot @ d.qvel[adr + 3:adr + 6]
        return R.T @ d.xpos[bid], R.T @ rot @ R, R.T @ v, R.T @ w

    def clamp(self, max_lin, max_ang):
        for k in range(len(self.bodies)):
            adr = self.model.jnt_dofadr[k]
            v = self.data.qvel[adr:adr + 3]
            sp = np.linalg.norm(v)
            if sp > max_lin:
                self.data.qvel[adr:adr + 3] = v * (max_lin / sp)
            w = self.data.qvel[adr + 3:adr + 6]
            sp = np.linalg.norm(w)
            if sp > max_ang:
                self.data.qvel[adr + 3:adr + 6] = w * (max_ang / sp)


def shrink(verts: np.ndarray, skin: float) -> np.ndarray:
    """Collision hull pulled in by about ``skin`` (corners move ``skin * sqrt(3)`` towards the
    centroid): neighbours that touch exactly would otherwise start in contact, and a contact
    normal between coplanar faces is arbitrary enough to pin a thrown fragment in place."""
    r = np.linalg.norm(verts, axis=1, keepdims=True)
    step = np.minimum(skin * np.sqrt(3.0), 0.25 * r)
    return verts - verts / np.maximum(r, 1e-30) * step


def nearby(shapes, pose_pos, pose_rot, candidates, moving, reach):
    """Static candidates whose bounds come within ``reach`` of the moving fragments' bounds
    (and anything below them: falls go down)."""
    if not len(candidates) or not len(moving):
        return np.zeros(0, np.int64)
    lo = np.min([(shapes[i] @ pose_rot[i].T).min(0) + pose_pos[i] for i in moving], axis=0) - reach
    hi = np.max([(shapes[i] @ pose_rot[i].T).max(0) + pose_pos[i] for i in moving], axis=0) + reach
    keep = []
    for i in candidates:
        p = shapes[i] @ pose_rot[i].T + pose_pos[i]
        if (p.max(0) >= lo).all() and (p.min(0) <= hi).all():
            keep.append(i)
    return np.asarray(keep, np.int64)


def fall(shapes, pose_pos, pose_rot, bodies: list[Body], static_idx, ground_h, up, s: SimSettings) -> Fall:
    """Simulate ``bodies`` falling among the static fragments; see the module docstring.

    shapes : list of (k, 3) float vertices per fragment (rest orientation, centroid at 0)
    pose_pos : (n, 3) float; pose_rot : (n, 3, 3) float; current poses of all fragments
    static_idx : (m,) int, fragments that do not move (standing, rubble)
    ground_h : height of the ground plane along ``up`` (a unit (3,) vector)
    """
    frame = _frame_zup(np.asarray(up, float))
    shapes = [shrink(q, s.skin / s.meters_per_unit) for q in shapes]
    sub = max(1, int(np.ceil((1.0 / s.fps) / s.step)))
    step = (1.0 / s.fps) / sub
    mpu = s.meters_per_unit
    max_frames = int(np.floor(s.max_seconds * s.fps + 1e-9))
    rest_frames = max(1, int(np.ceil(s.rest_time * s.fps)))
    pose_pos = pose_pos.copy()
    pose_rot = pose_rot.copy()
    moving = np.concatenate([b.frags for b in bodies]) if bodies else np.zeros(0, np.int64)
    out = Fall({int(i): [pose_pos[i].copy()] for i in moving}, {int(i): [np.eye(3)] for i in moving})
    if not bodies:
        return out
    statics = nearby(shapes, pose_pos, pose_rot, static_idx, moving, s.reach / mpu + max(
        [np.linalg.norm(b.v) for b in bodies]) / mpu)
    out.statics = len(statics)
    bodies = [Body(np.asarray(b.frags, np.int64), np.asarray(b.v, float) / mpu, np.asarray(b.w, float)) for b in bodies]
    base_rot = {int(i): pose_rot[i].copy() for i in moving}
    world = _World(shapes, pose_pos, pose_rot, bodies, statics, ground_h, frame, s, step)
    rel = [[(frame.T @ (world.R @ pose_pos[i] - world.origins[k])) for i in b.frags] for k, b in enumerate(bodies)]
    start_rot = [[pose_rot[i].copy() for i in b.frags] for b in bodies]
    prev_v = [b.v.copy() for b in bodies]
    quiet = 0
    frame_no = 0
    while frame_no < max_frames:
        mujoco.mj_step(world.model, world.data, nstep=sub)
        world.clamp(s.max_speed / mpu, 60.0)
        frame_no += 1
        out.steps += sub
        fastest = 0.0
        split = None
        for k, b in enumerate(world.bodies):
            p, r, v, w = world.state(k)
            for j, i in enumerate(b.frags):
                x = r @ rel[k][j] + p
                rot = r @ start_rot[k][j]
                out.pos[int(i)].append(x)
                out.quat[int(i)].append(rot @ base_rot[int(i)].T)
                pose_pos[i] = x
                pose_rot[i] = rot
            extent = max(np.linalg.norm(rr) for rr in rel[k]) if len(b.frags) > 1 else np.linalg.norm(
                np.ptp(shapes[b.frags[0]], axis=0)) / 2
            fastest = max(fastest, np.linalg.norm(v) * mpu + np.linalg.norm(w) * extent * mpu)
            if split is None and len(b.frags) > 1 and frame_no > 1 and np.linalg.norm(v - prev_v[k]) * mpu > s.break_speed:
                split = k
            prev_v[k] = v.copy()
        quiet = quiet + 1 if fastest < s.rest_speed else 0
        if s.sleep > 0 and world.data.nbody_awake <= 1:
            quiet = rest_frames
        if quiet >= rest_frames:
            break
        if split is not None:
            out.splits += 1
            new_bodies = []
            for k, b in enumerate(world.bodies):
                p, r, v, w = world.state(k)
                if k != split:
                    new_bodies.append(Body(b.frags, v, w))
                    continue
                for i in b.frags:
                    new_bodies.append(Body(np.array([i]), v + np.cross(w, pose_pos[i] - p), w))
            # velocities above are per scene unit: _World takes them as given
            world = _World(shapes, pose_pos, pose_rot, new_bodies, statics, ground_h, frame, s, step)
            rel = [[(frame.T @ (world.R @ pose_pos[i] - world.origins[k])) for i in b.frags]
                   for k, b in enumerate(new_bodies)]
            start_rot = [[pose_rot[i].copy() for i in b.frags] for b in new_bodies]
            prev_v = [b.v.copy() for b in new_bodies]
    out.at_rest = quiet >= rest_frames
    out.seconds = frame_no / s.fps
    out.pos = {i: np.asarray(v) for i, v in out.pos.items()}
    out.quat = {i: _matrix_to_quat(np.asarray(v)) for i, v in out.quat.items()}
    return out

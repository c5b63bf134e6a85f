"""The collapse of one building over the years: events, support graph, falls. No USD here.

:func:`collapse_building` takes a :class:`BuildingTask` (plain arrays, picklable, so
``ctx.map`` can run buildings in parallel) and returns a :class:`BuildingResult`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import chain

import numpy as np
from scipy.sparse.csgraph import connected_components

from ruinkit_collapse import decay, graph, schedule
from ruinkit_collapse.simulate import BlockWorld, Body, SimSettings, quat_of_matrix


@dataclass
class BuildingTask:
    """One building's fragments in world space (scene units unless said otherwise).

    shapes : list of (k, 3) float, vertices relative to the centroid, world orientation
    centres : (n, 3) float; volume : (n,) float (scene units^3)
    part : (n,) int index into ``parts`` (list of (path, category))
    edges : (e, 2) int, i < j; areas : (e,) float m^2; edge_scale : (e,) float strength multiplier
    anchored : (n,) bool; up : (3,) float; ground_h : float
    """

    path: str
    seed: int
    shapes: list
    centres: np.ndarray
    volume: np.ndarray
    part: np.ndarray
    parts: list
    edges: np.ndarray
    areas: np.ndarray
    edge_scale: np.ndarray
    anchored: np.ndarray
    up: np.ndarray
    ground_h: float
    years: float
    onset: float  # authored onset year, or -1
    destruction: list  # per part
    explosions: list
    params: dict
    sim: SimSettings
    years_per_second: float = 5.0  # the timeline's
    roles: list = field(default_factory=list)  # per part: wall, floor, roof, ... (discovery)
    materials: list = field(default_factory=list)  # per part: structural material class (decay.py)
    rates: np.ndarray | None = None  # per part: decay speed multiplier (ruin:decay:rate x decay)
    terrain: object = None  # terrain.Terrain of the building's physics world (its block), or None


@dataclass
class Motion:
    """A fragment's fall: ``start`` year, centroid positions (k, 3) and rotations (k, 4) wxyz,
    one per frame (1/fps simulated seconds apart), world."""

    year: float
    pos: np.ndarray
    quat: np.ndarray


@dataclass
class BuildingResult:
    path: str
    onset: float
    break_year: np.ndarray
    standing: np.ndarray
    edge_alive: np.ndarray
    motions: dict = field(default_factory=dict)  # frag index -> [Motion, ...] (rubble can fall again)
    final_pos: np.ndarray | None = None
    final_rot: np.ndarray | None = None
    events: list = field(default_factory=list)  # (year, kind, removed, fell, sim seconds, at rest)
    sim_seconds: float = 0.0
    durability: float = 1.0
    stuck: int = 0  # fragments that broke loose but did not move (put back, not flagged)
    warnings: int = 0  # MuJoCo warnings in the falls this building took part in


def _schedule(task: BuildingTask, rng: np.random.Generator):
    """One building's onset, durability and events (indices into its own arrays)."""
    p = task.params
    n = len(task.centres)
    up = np.asarray(task.up, float)
    members = [np.nonzero(task.part == k)[0] for k in range(len(task.parts))]
    small = [k for k, (_, cat) in enumerate(task.parts) if cat == "small" and len(members[k])]
    # falls play over fallYears per simulated second: automatic events end early enough for
    # the longest fall to end within the timeline (the last frame shows rubble at rest)
    fall_years = p["fallYears"] if p["fallYears"] > 0 else task.years_per_second
    # (and two frames to spare: the last frames show everything at rest)
    last = max(0.0, task.years - p["maxFallSeconds"] * fall_years - 2.0 * task.years_per_second / task.sim.fps)
    onset = schedule.draw_onset(rng, task.onset, task.years, p["onsetFrom"], p["onsetTo"])
    events = schedule.plan(rng, onset, task.years, small, members, small_years=p["smallYears"],
                           small_speed=p["smallSpeed"], last_year=last / task.years,
                           explosions=[dict(e, year=onset if e["year"] is None else e["year"])
                                       for e in task.explosions])
    a, b = sorted((p["durabilityFrom"], p["durabilityTo"]))
    durability = float(np.exp(rng.uniform(np.log(max(a, 1e-6)), np.log(max(b, 1e-6)))))
    # a share of the buildings is sturdy (well built, or kept up longer): they mostly stand at
    # the end, beside the others' shells and stumps (a stream of its own: the other draws
    # do not move)
    if np.random.default_rng([task.seed, 0x57A7D]).random() < p.get("sturdyShare", 0.0):
        durability *= p.get("sturdyFactor", 1.0)
    rates = np.asarray(task.rates if task.rates is not None else np.ones(len(task.parts)), float).copy()
    rates[[k for k, (_, cat) in enumerate(task.parts) if cat == "small"]] = 0.0
    tops = np.array([float((q @ up).max()) for q in task.shapes]) + task.centres @ up if n else np.zeros(0)
    roles = task.roles or ["part"] * len(task.parts)
    mats = task.materials or ["masonry"] * len(task.parts)
    fail, whole = decay.failure_years(rng, onset, min(task.years, last), task.centres, tops, task.part, roles,
                                      mats, rates, durability, up, task.anchored, task.sim.meters_per_unit)
    fail = _cap(rng, fail, members, task.destruction)
    events += decay_events(fail, whole, p["mergeYears"])
    return onset, durability, events, fail, whole


def merge(tasks: list[BuildingTask]) -> BuildingTask:
    """The buildings of one block as one task (fragment, part and edge indices offset)."""
    if len(tasks) == 1:
        return tasks[0]
    t0 = tasks[0]
    fo = np.cumsum([0] + [len(t.centres) for t in tasks])
    po = np.cumsum([0] + [len(t.parts) for t in tasks])
    cat = np.concatenate
    return BuildingTask(
        "+".join(t.path for t in tasks), t0.seed, [q for t in tasks for q in t.shapes],
        cat([t.centres for t in tasks]), cat([t.volume for t in tasks]),
        cat([t.part + po[k] for k, t in enumerate(tasks)]), [x for t in tasks for x in t.parts],
        cat([t.edges.reshape(-1, 2) + fo[k] for k, t in enumerate(tasks)]).astype(np.int64),
        cat([t.areas for t in tasks]), cat([t.edge_scale for t in tasks]), cat([t.anchored for t in tasks]),
        t0.up, float(min(t.ground_h for t in tasks)), t0.years, -1.0, [d for t in tasks for d in t.destruction],
        [], t0.params, t0.sim, t0.years_per_second, [r for t in tasks for r in (t.roles or ["part"] * len(t.parts))],
        [m for t in tasks for m in (t.materials or ["masonry"] * len(t.parts))],
        cat([np.ones(len(t.parts)) if t.rates is None else t.rates for t in tasks]), t0.terrain)


def collapse_building(task: BuildingTask) -> BuildingResult:
    """One building in a world of its own."""
    return collapse_block([task])[0]


def collapse_block(tasks: list[BuildingTask]) -> list[BuildingResult]:
    """Buildings whose rubble can reach each other in one physics world: each runs its own
    schedule (seeded by its path), their falls share the world (rubble lands on rubble and
    on the neighbours), ordered by year. See schedule.py and decay.py for the events,
    graph.py for what stands."""
    offsets = np.cumsum([0] + [len(t.centres) for t in tasks])
    part_off = np.cumsum([0] + [len(t.parts) for t in tasks])
    onsets, durabilities, events, fails, wholes = [], [], [], [], []
    for k, t in enumerate(tasks):
        onset, dur, evs, fail, whole = _schedule(t, np.random.default_rng(t.seed))
        for ev in evs:
            if ev.fragments is not None:
                ev.fragments = ev.fragments + offsets[k]
            if ev.part >= 0:
                ev.part += part_off[k]
            ev.extra["building"] = k
        onsets.append(onset)
        durabilities.append(dur)
        events += evs
        fails.append(fail)
        wholes.append(whole)
    for i, e in enumerate(events):
        e.order = i
    events.sort(key=lambda e: (e.year, e.order))
    task = merge(tasks)
    p = task.params
    n = len(task.centres)
    rng = np.random.default_rng(task.seed)
    mpu = task.sim.meters_per_unit
    up = np.asarray(task.up, float)
    mass = np.asarray(task.volume, float) * mpu ** 3 * task.sim.density
    tensile = p["strength"] * task.edge_scale
    compressive = tensile * p["compressionRatio"]
    members = [np.nonzero(task.part == k)[0] for k in range(len(task.parts))]
    fail, whole = np.concatenate(fails), np.concatenate(wholes)
    owner = np.repeat(np.arange(len(tasks)), np.diff(offsets))
    ground = np.array([t.ground_h for t in tasks])[owner]
    alive = np.ones(n, bool)
    edge_alive = np.ones(len(task.edges), bool)
    rubble = np.zeros(n, bool)
    pose_pos = np.asarray(task.centres, float).copy()
    pose_rot = np.repeat(np.eye(3)[None], n, axis=0)
    result = BuildingResult(task.path, 0.0, np.full(n, -1.0), alive, edge_alive)
    seconds = np.zeros(len(tasks))
    warned = np.zeros(len(tasks), np.int64)
    stuck = np.zeros(len(tasks), np.int64)
    log = [[] for _ in tasks]
    rest_pos = pose_pos.copy()
    resting = np.zeros(n, bool)  # broke loose, did not move: static where it stood, unflagged
    radius = np.array([float(np.sqrt((q ** 2).sum(1).max())) for q in task.shapes]) if n else np.zeros(0)
    # throws point away from each fragment's own building
    home = np.array([t.centres.mean(0) if len(t.centres) else np.zeros(3) for t in tasks])[owner]
    size = float(np.ptp(pose_pos, axis=0).max()) if n else 0.0
    facing = _facing_neighbour(tasks, owner, home, up, 2.0 / mpu)
    foot = np.array([np.linalg.norm(q - np.outer(q @ up, up), axis=1).max() for q in task.shapes]) if n else np.zeros(0)
    capacity = graph.intact_capacity(task.anchored, task.edges, task.centres, mass, up, task.areas, tensile,
                                     compressive, p["intactMargin"]) if len(task.edges) else None
    # crumbling takes a fragment once nothing stands on it (what is on top goes first); one
    # whose year has come waits in ``pending`` until then
    pending = np.zeros(n, bool)
    touch = graph.adjacency(n, task.edges) if len(task.edges) else None
    low = np.array([float((q @ up).min()) for q in task.shapes]) if n else np.zeros(0)
    world = None  # one MuJoCo model for the block, compiled at its first fall
    for group in _groups(events, p["mergeYears"]):
        if not alive.any():
            break
        removed, bodies, year, kinds = [], [], group[0].year, []
        if (pending & alive).any():
            group = [schedule.Event(year, "crumble", fragments=np.nonzero(pending & alive)[0])] + group
        for ev in group:
            if ev.kind == "crumble":
                ev = _exposed(ev, alive, pending, touch, task.centres @ up, low)
            got = _event_bodies(rng, ev, task, alive, members, home, size, up, p, facing)
            if got is None:
                continue
            r_ev, b_ev = got
            kinds.append(ev.kind)
            alive[r_ev] = False
            removed.extend(r_ev.tolist())
            bodies.extend(b_ev)
        if not kinds:
            continue
        edge_alive, standing = graph.settle(alive, task.anchored, task.edges, edge_alive, task.centres, mass, up,
                                            task.areas, tensile, compressive, capacity=capacity, foot=foot,
                                            rule=p["structure"])
        loose = alive & ~standing
        alive = standing
        if loose.any():
            ok = edge_alive & loose[task.edges[:, 0]] & loose[task.edges[:, 1]]
            _, labels = connected_components(graph.adjacency(n, task.edges, ok), directed=False)
            for lab in np.unique(labels[loose]):
                bodies.append(Body(np.nonzero(loose & (labels == lab))[0]))
        kind = "+".join(sorted(set(kinds)))
        if not bodies:
            continue
        for _ in range(RETRY_ROUNDS + 1):  # a fall, then the resting pieces it undermined
            before = pose_pos.copy()
            if world is None:
                world = BlockWorld(task.shapes, task.centres, up, task.ground_h, task.sim, task.terrain)
            f = world.fall(pose_pos, pose_rot, bodies, alive | rubble)
            back, fell = [], []
            for i in np.concatenate([b.frags for b in bodies]):
                i = int(i)
                # the fall's rotations are relative to the start pose: absolute ones from here
                rots = np.einsum("kij,jl->kil", _quat_matrix_all(f.quat[i]), pose_rot[i])
                quat = _matrix_quat_all(rots)
                pos = _above_ground(task.shapes[i], f.pos[i], quat, up, ground[i], task.terrain)
                shift = task.shapes[i] @ (rots[-1] - pose_rot[i]).T + (pos[-1] - pose_pos[i])
                if np.linalg.norm(shift, axis=1).max() * mpu < STUCK_M:
                    if result.break_year[i] < 0:
                        back.append(i)  # broke loose and did not move: it rests where it stood
                    else:
                        rubble[i] = True  # rubble that stays where it lies
                    continue
                home_shift = task.shapes[i] @ (rots[-1] - np.eye(3)).T + (pos[-1] - rest_pos[i])
                if np.linalg.norm(home_shift, axis=1).max() * mpu < STUCK_M:
                    # rubble that rocked back into its place: it never fell, for the bake
                    result.motions.pop(i, None)
                    result.break_year[i] = -1.0
                    pose_pos[i], pose_rot[i] = rest_pos[i], np.eye(3)
                    back.append(i)
                    continue
                result.motions.setdefault(i, []).append(Motion(year, pos, quat))
                if result.break_year[i] < 0:
                    result.break_year[i] = year
                pose_pos[i] = pos[-1]
                pose_rot[i] = rots[-1]
                rubble[i] = True
                resting[i] = False
                fell.append(i)
            if back:
                # out of the support graph, a static collider where it stands, unflagged;
                # it is let go again when something it may rest on falls
                back = np.array(back, np.int64)
                np.add.at(stuck, owner[back[~resting[back]]], 1)
                resting[back] = True
                rubble[back] = True
            involved = np.unique(owner[np.concatenate([b.frags for b in bodies])])
            seconds[involved] += f.seconds
            warned[involved] += f.warnings
            for k in involved:
                log[k].append((year, kind, len(removed), len(fell), f.seconds, f.at_rest))
            # resting pieces and rubble that lay on what just fell come down after it
            lying = resting | (rubble & (result.break_year >= 0))
            again = _undermined(lying, np.array(fell, np.int64), touch, before, pose_pos, radius)
            if not again.any():  # and nothing the adjacency missed hangs in the air
                again = _unsupported(lying, alive | rubble, task.shapes, pose_pos, pose_rot, radius, up, ground,
                                     0.05 / mpu)
            if not again.any():
                break
            rubble[again] = False
            bodies = [Body(np.array([i]), -up * 0.2) for i in np.nonzero(again)[0]]
            kind = "undermined"
    out = []
    eo = np.cumsum([0] + [len(t.edges) for t in tasks])
    for k, t in enumerate(tasks):
        lo, hi = offsets[k], offsets[k + 1]
        r = BuildingResult(t.path, onsets[k], result.break_year[lo:hi].copy(), alive[lo:hi].copy(),
                           edge_alive[eo[k]:eo[k + 1]].copy(), final_pos=pose_pos[lo:hi].copy(),
                           final_rot=pose_rot[lo:hi].copy(), events=log[k], sim_seconds=float(seconds[k]),
                           durability=durabilities[k], stuck=int(stuck[k]), warnings=int(warned[k]))
        r.motions = {i - lo: m for i, m in result.motions.items() if lo <= i < hi}
        out.append(r)
    return out


STUCK_M = 0.05  # m: a fragment that moved less than this did not fall
RETRY_ROUNDS = 8  # falls of undermined resting pieces after an event's fall, at the same year


def _unsupported(lying, solid, shapes, pos, rot, radius, up, ground, tol):
    """(n,) bool: lying fragments with nothing under them: not on the ground (lowest point
    within ``tol``) and no other standing or lying fragment whose bounding sphere overlaps
    theirs with its centre not above their own."""
    from scipy.spatial import cKDTree

    out = np.zeros(len(lying), bool)
    idx = np.nonzero(lying)[0]
    other = np.nonzero(solid)[0]
    if not len(idx) or not len(other):
        return out
    tree = cKDTree(pos[other])
    hits = tree.query_ball_point(pos[idx], radius[idx] + radius.max())
    h_up = pos @ up
    # every (lying, candidate) pair at once (the same numbers as one fragment at a time)
    count = np.fromiter((len(h) for h in hits), np.int64, len(hits))
    a = np.repeat(idx, count)
    b = other[np.fromiter(chain.from_iterable(hits), np.int64, int(count.sum()))]
    under = (a != b) & (np.linalg.norm(pos[b] - pos[a], axis=1) <= radius[a] + radius[b]) \
        & (h_up[b] <= h_up[a] + 0.25 * radius[a])
    held = np.zeros(len(lying), bool)
    held[a[under]] = True
    for i in idx[~held[idx]]:
        low = float(((shapes[i] @ rot[i].T) @ up).min() + h_up[i])
        if low > ground[i] + tol:
            out[i] = True
    return out


def _undermined(lying, fell, touch, before, now, radius):
    """(n,) bool: of the ``lying`` fragments (resting in place, or rubble), those that touched
    (fracture adjacency, for the ones still in place) or overlapped (bounding spheres) a
    fragment that just fell, where that one was before its fall: what they may rest on is gone."""
    from scipy.spatial import cKDTree

    out = np.zeros(len(lying), bool)
    if not len(fell) or not lying.any():
        return out
    if touch is not None:
        out[touch[fell].indices] = True
    idx = np.nonzero(lying)[0]
    tree = cKDTree(now[idx])
    hits = tree.query_ball_point(before[fell], radius[fell] + radius.max())
    for k, h in enumerate(hits):
        h = idx[np.asarray(h, np.int64)]
        if len(h):
            out[h[np.linalg.norm(now[h] - before[fell[k]], axis=1) <= radius[fell[k]] + radius[h]]] = True
    out[fell] = False
    return out & lying


def _exposed(ev, alive, pending, touch, height, low):
    """The crumble event restricted to fragments with nothing standing on them (no touching
    neighbour that stays whose centre is above their own by more than a third of their
    height); the others wait in ``pending``."""
    going = ev.fragments[alive[ev.fragments]]
    if touch is None or not len(going):
        pending[ev.fragments] = False
        return ev
    keep = np.zeros(len(alive), bool)
    keep[going] = True
    while True:
        blocked = []
        for i in np.nonzero(keep)[0]:
            nb = touch.indices[touch.indptr[i]:touch.indptr[i + 1]]
            nb = nb[alive[nb] & ~keep[nb]]
            if len(nb) and (height[nb] - height[i] > (height[i] - low[i]) * 0.66).any():
                blocked.append(i)
        if not blocked:
            break
        keep[blocked] = False
    pending[going] = ~keep[going]
    return schedule.Event(ev.year, ev.kind, fragments=np.nonzero(keep)[0], order=ev.order)


def _cap(rng, fail, members, destruction):
    """Decay takes at most ``destruction`` of each part (its first failures; ties at random)."""
    fail = fail.copy()
    for k, idx in enumerate(members):
        cap = destruction[k] if k < len(destruction) else 1.0
        if cap >= 1.0 or not len(idx):
            continue
        keep = int(np.floor(cap * len(idx) + 1e-9))
        order = idx[np.lexsort((rng.random(len(idx)), fail[idx]))]
        fail[order[keep:]] = np.inf
    return fail


def decay_events(fail, whole, window):
    """Decay failures as events: fragments failing within ``window`` years go together;
    whole-part failures (roofs, floors) and crumbling are separate events of one group."""
    out = []
    finite = np.nonzero(np.isfinite(fail))[0]
    if not len(finite):
        return out
    order = finite[np.argsort(fail[finite], kind="stable")]
    start = 0
    while start < len(order):
        y0 = fail[order[start]]
        stop = start
        while stop < len(order) and fail[order[stop]] - y0 <= max(window, 1e-9):
            stop += 1
        idx = order[start:stop]
        for kind, sel in (("release", whole[idx]), ("crumble", ~whole[idx])):
            if sel.any():
                out.append(schedule.Event(float(y0), kind, fragments=np.sort(idx[sel])))
        start = stop
    return out


def _groups(events, window):
    """Events within ``window`` years of a group's first one happen together (one fall)."""
    group = []
    for ev in events:
        if group and ev.year - group[0].year > window:
            yield group
            group = []
        group.append(ev)
    if group:
        yield group


def _facing_neighbour(tasks, owner, home, up, dist):
    """(n,) bool: fragments whose outward direction (away from their building's centre) meets
    another building of the block within ``dist``: their wall is a party wall, it crumbles
    inwards, not into the neighbour."""
    n = len(owner)
    out = np.zeros(n, bool)
    if len(tasks) < 2:
        return out
    boxes = [(np.min([q.min(0) + c for q, c in zip(t.shapes, t.centres)], axis=0),
              np.max([q.max(0) + c for q, c in zip(t.shapes, t.centres)], axis=0)) for t in tasks]
    centres = np.concatenate([t.centres for t in tasks])
    d = centres - home
    d -= np.outer(d @ up, up)
    d /= np.maximum(np.linalg.norm(d, axis=1), 1e-12)[:, None]
    for step in (0.5, 1.0):
        probe = centres + d * dist * step
        for k, (lo, hi) in enumerate(boxes):
            out |= (owner != k) & ((probe >= lo) & (probe <= hi)).all(axis=1)
    return out


def _event_bodies(rng, ev, task, alive, members, home, size, up, p, facing=None):
    """Fragments an event takes out and the bodies it throws; None when it does nothing."""
    if ev.fragments is not None:
        removed = ev.fragments[alive[ev.fragments]]
    else:
        dist = np.linalg.norm(task.centres - ev.point, axis=1)
        removed = np.nonzero(alive & (dist <= ev.radius))[0]
    if not len(removed):
        return None
    bodies = []
    if ev.kind == "release":
        return removed, _release_bodies(rng, removed, task, up, home)
    centre = home[removed].mean(0)
    side = _blast_side(rng, ev, task.centres, alive, centre, up, size)
    for i in removed:
        if ev.kind == "crumble":  # toppling off the wall top: a slow push out or in, a tilt
            d = task.centres[i] - home[i]
            d -= (d @ up) * up
            outward = rng.random() < 0.65 and not (facing is not None and facing[i])
            d = d / max(np.linalg.norm(d), 1e-12) * (1.0 if outward else -1.0)
            v = d * rng.uniform(0.6, 1.4) + up * rng.uniform(0.2, 0.5)
            w = np.cross(up, d) * rng.uniform(2.0, 4.0) + rng.normal(0.0, 0.3, 3)  # top tips over first
            bodies.append(Body(np.array([i]), v, w))
            continue
        if ev.fragments is not None:  # blown out of the facade: outwards, a little up
            d = task.centres[i] - home[i]
            d -= (d @ up) * up
            d = d / max(np.linalg.norm(d), 1e-12) + 0.3 * up
            speed = ev.strength
        else:
            d = task.centres[i] - ev.point
            dist_i = np.linalg.norm(d)
            d = d / dist_i if dist_i > 1e-12 else up.copy()
            d = d + 1.5 * side + 0.3 * up
            speed = ev.strength * (1.0 - min(dist_i / max(ev.radius, 1e-12), 1.0) * 0.7)
        d = d / np.linalg.norm(d)
        v = d * speed * rng.uniform(0.8, 1.2)
        w = rng.normal(0.0, 1.0, 3) * min(speed, 5.0) * 0.5
        bodies.append(Body(np.array([i]), v, w))
    return removed, bodies


def _release_bodies(rng, removed, task, up, home):
    """A roof or floor that gives way falls in chunks: its bonds to other parts go, and about
    four fifths of its inner bonds (the rotten ones): the pieces are the pieces that hold.
    The pieces do not collide with each other (ghost bodies): loose pieces of a pitched roof
    would otherwise lean on each other like an arch and stay up."""
    inside = np.zeros(len(task.centres), bool)
    inside[removed] = True
    e = task.edges
    keep = inside[e[:, 0]] & inside[e[:, 1]] & (task.part[e[:, 0]] == task.part[e[:, 1]])
    keep &= rng.random(len(e)) < 0.2
    n = len(task.centres)
    _, labels = connected_components(graph.adjacency(n, e, keep), directed=False)
    bodies = []
    for lab in np.unique(labels[removed]):
        frags = removed[labels[removed] == lab]
        inward = home[frags].mean(0) - task.centres[frags].mean(0)
        inward -= (inward @ up) * up
        inward /= max(np.linalg.norm(inward), 1e-12)
        # down and a little inwards: rafters give way, the pieces slide off the wall heads
        v = -up * rng.uniform(0.3, 0.8) + inward * rng.uniform(0.2, 0.6)
        w = rng.normal(0.0, 0.4, 3)
        # the pieces cave in: they do not hold each other up (no arch of loose pieces), they
        # land on what is below (statics, rubble, other bodies)
        bodies.append(Body(frags, v, w, ghost=True))
    return bodies


def _quat_matrix_all(q):
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()


def _matrix_quat_all(m):
    q = quat_of_matrix(m)
    # one hemisphere: interpolation takes the short way (each sample flips when it points
    # away from the one before as that one ends up)
    turn = np.where((q[1:] * q[:-1]).sum(1) < 0, -1.0, 1.0)
    return q * np.concatenate([[1.0], np.cumprod(turn)])[:, None]


def _quat_matrix(q):
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()


def _perp(v):
    a = np.array([1.0, 0, 0]) if abs(v[0]) < 0.9 else np.array([0, 1.0, 0])
    p = np.cross(v, a)
    return p / np.linalg.norm(p)


def _blast_side(rng, ev, centres, alive, centre, up, size):
    """Direction a blast throws fragments: out of the wall it hits (the normal of the nearby
    fragments' best-fit plane, pointing away from the building's centre), down for floors
    and roofs; small parts are thrown away from the centre."""
    if ev.point is None:
        return np.zeros(3)
    near = alive & (np.linalg.norm(centres - ev.point, axis=1) <= max(2 * ev.radius, 0.1 * size))
    normal = None
    if near.sum() >= 3:
        c = centres[near] - centres[near].mean(0)
        w, v = np.linalg.eigh(c.T @ c)
        if w[1] > 1e-9 * max(w[2], 1e-30):
            normal = v[:, 0]
    if normal is None:
        a = rng.uniform(0, 2 * np.pi)
        normal = np.cross(up, _perp(up)) * np.cos(a) + _perp(up) * np.sin(a)
    if abs(normal @ up) > 0.7:
        return -0.5 * up
    normal = normal - (normal @ up) * up
    normal /= np.linalg.norm(normal)
    out = ev.point - centre
    s = normal @ (out - (out @ up) * up)
    if abs(s) < 1e-6 * max(size, 1e-12):
        s = rng.choice([-1.0, 1.0])
    return normal * np.sign(s)


def _above_ground(shape, pos, quat, up, ground_h, terrain=None):
    """Lift the frames where soft contact let the fragment sink into the ground (a few cm on
    hard impacts): the bake never shows a fragment below the ground plane, nor below the
    ground field where its world has one (``terrain``, physics frame): a 2 cm sliver falling
    at 9 m/s passed through the Kenney tiles' field in one step and sank to the plane under
    them, 0.39 m under what a viewer sees."""
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_quat(quat[:, [1, 2, 3, 0]]).as_matrix()  # (k, 3, 3)
    verts = np.einsum("kij,vj->kvi", rot, shape) + pos[:, None, :]  # (k, v, 3) world
    deficit = np.maximum(ground_h - np.min(verts @ up, axis=1), 0.0)
    if terrain is not None:
        from ruinkit_collapse.simulate import frame_zup
        from ruinkit_collapse.terrain import height_at

        q = verts.reshape(-1, 3) @ frame_zup(up).T  # physics frame: up is +z
        below = (height_at(terrain, q[:, :2]) - q[:, 2]).reshape(verts.shape[:2])
        deficit = np.maximum(deficit, below.max(axis=1))
    if not deficit.any():
        return pos
    return pos + deficit[:, None] * up[None]

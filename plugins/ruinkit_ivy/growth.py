"""Thomas Luft's ivy growth, vectorised over every growing tip of every plant.

The model (Luft, "Ivy Generator", 2007), as we implement it:

* A plant is a set of branches; each branch grows from its tip, one node per step.
* A step moves the tip by ``size * unit(primary * p + random * r + adhesion * a)`` plus
  ``size * gravity * (floating / maxFloat) ** 0.7`` downwards. ``primary`` is the smoothed
  previous direction, ``random`` a random unit vector bent towards the light by
  ``lightBias`` and upwards by ``climbBias`` (Luft's own upward bias, 0.2 in his code), ``adhesion`` points at the nearest surface within ``maxAdhesion`` with
  strength ``1 - d / maxAdhesion``. (Luft does not normalise the weighted sum; we do, so
  that a step is ``size`` long and ``growthSpeed`` is the speed of the tip.)
* A step that would cross a surface is deflected along it (its component into the surface
  is removed and the tip kept ``clearance`` off it), up to three times; a tip that still
  cannot move dies.
* A node with a surface within ``2.5 * size`` (and ``maxAdhesion``) clings: its floating
  length is 0. Otherwise the floating length adds up, gravity grows with it, and a tip
  floating more than ``maxFloat`` dies. (Luft counts a tip as climbing when it touches a
  surface; a distance of a few sizes is our reading of "touching" for a tip that steps
  ``size`` at a time.)
* Each step a live branch sprouts a new branch with probability ``branching`` (times 0.3
  where the sprouting node does not cling) from one of its nodes, drawn towards the middle
  of the branch; at most ``maxBranches`` branches of a plant grow at once (one that stops
  makes room for a new one).
* A branch stops at ``maxLength`` of stem from the root, and a tip creeping over the ground
  (clinging to an up-facing surface) stops after ``GROUND_RUN_SIZES`` sizes without
  finding something to climb (ours, not Luft's: ivy carpets a wall's foot, it does not
  cross the street).

Time: a plant steps every ``size / speed`` years from its start year. Growth runs in epochs
of ``epoch`` years; during an epoch every query uses the triangles standing at the start of
the epoch (a superset of what stands at any moment inside it, so no segment crosses what
stands at its birth). A node remembers the year its support (the mesh it clings to, or the
last one its branch clung to) falls: ``doom``. Tips stop growing at their doom year, and the
writer withers what they carry.

All randomness comes from a counter-based hash of (plant seed, branch, node, channel), so a
plant's shape does not depend on which other plants grow beside it, nor on epoch lengths.
"""

from __future__ import annotations

import time as _time
from dataclasses import dataclass, field

import numpy as np

from ruinkit_ivy.geometry import Geometry, StandingIndex, fan_directions, fan_groups

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLD = np.uint64(0x9E3779B97F4A7C15)
_INV53 = 1.0 / float(1 << 53)
#: a node clings when a surface is this many ivy sizes away or closer (and within maxAdhesion)
CLING_SIZES = 2.5
#: a tip creeping over the ground (clinging to an up-facing surface) dies after this many
#: ivy sizes without finding something to climb (2.4 m at the default 4 cm): ivy carpets
#: the foot of a wall, it does not cross the street
GROUND_RUN_SIZES = 60.0


def hash_uniform(seed: np.ndarray, a: np.ndarray, b: np.ndarray, channel: int) -> np.ndarray:
    """Uniform [0, 1) floats from a splitmix64 hash of (seed, a, b, channel), elementwise."""
    with np.errstate(over="ignore"):
        x = np.asarray(seed, np.uint64) ^ (np.asarray(a, np.uint64) * _GOLD)
        x = _mix(x)
        x = _mix(x ^ (np.asarray(b, np.uint64) * _M1) ^ np.uint64(channel * 0x632BE59BD9B4E019 & 0xFFFFFFFFFFFFFFFF))
    return (x >> np.uint64(11)).astype(np.float64) * _INV53


def _mix(x):
    x = x ^ (x >> np.uint64(30))
    x = x * _M1
    x = x ^ (x >> np.uint64(27))
    x = x * _M2
    return x ^ (x >> np.uint64(31))


def hash_unit_vectors(seed, a, b, channel: int) -> np.ndarray:
    """(n, 3) random unit vectors, uniform on the sphere."""
    z = 2.0 * hash_uniform(seed, a, b, channel) - 1.0
    phi = 2.0 * np.pi * hash_uniform(seed, a, b, channel + 1)
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("ij,ij->i", v, v))


def _unit(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    n = _norm(v)
    ok = n > 1e-12
    out = np.where(ok[:, None], v / np.where(ok, n, 1.0)[:, None], fallback)
    return out


def _climb_direction(up, r, light_bias, to_light, cling, normal) -> np.ndarray:
    """A new shoot's direction: upwards (Luft), a little at random (``r``) and towards the
    light, kept in the surface of the nodes that cling."""
    v = up[None] + 0.5 * r + light_bias[:, None] * to_light[None]
    v = v - np.where(cling, np.einsum("ij,ij->i", v, normal), 0.0)[:, None] * normal
    return _unit(v, r)


@dataclass(frozen=True)
class PlantSpec:
    """Per-plant inputs, all lengths in stage units, speed in units per year.

    root : (p, 3); start : (p,) year; seed : (p,) uint64; the other fields (p,) floats
    (``max_branches`` ints).
    """

    root: np.ndarray
    start: np.ndarray
    seed: np.ndarray
    size: np.ndarray
    primary: np.ndarray
    random: np.ndarray
    adhesion: np.ndarray
    gravity: np.ndarray
    branching: np.ndarray
    max_float: np.ndarray
    max_adhesion: np.ndarray
    max_length: np.ndarray
    speed: np.ndarray
    light_bias: np.ndarray
    max_branches: np.ndarray
    climb: np.ndarray

    @property
    def count(self) -> int:
        return len(self.root)


@dataclass
class GrowthResult:
    """The grown nodes, sorted by (branch, k).

    pos : (n, 3); birth : (n,) year; plant, branch, k : (n,) int (branch is global, k the
    node's index in its branch); cling : (n,) bool; normal : (n, 3) surface normal facing
    the node (zero where floating); doom : (n,) year its support falls (inf: never);
    path : (n,) stem length from the root; floating : (n,) floating length; support : (n,)
    support index or -1. branch_plant, branch_local : (b,) int.
    """

    pos: np.ndarray
    birth: np.ndarray
    plant: np.ndarray
    branch: np.ndarray
    k: np.ndarray
    cling: np.ndarray
    normal: np.ndarray
    doom: np.ndarray
    path: np.ndarray
    floating: np.ndarray
    support: np.ndarray
    branch_plant: np.ndarray
    branch_local: np.ndarray
    truncated: bool = False
    timings: dict = field(default_factory=dict)
    epochs: int = 0
    fell: np.ndarray | None = None  # (n,) year the node's own support falls (inf: never, or floating)

    @property
    def count(self) -> int:
        return len(self.pos)


class _Buffer:
    """Column arrays that grow by doubling (appending blocks stays O(n) overall)."""

    def __init__(self, spec: dict[str, tuple[tuple, type]], capacity: int = 4096):
        self.n = 0
        self.cols = {k: np.zeros((capacity,) + shape, dtype) for k, (shape, dtype) in spec.items()}

    def append(self, **values) -> None:
        m = len(next(iter(values.values())))
        need = self.n + m
        cap = len(next(iter(self.cols.values())))
        if need > cap:
            new = max(need, 2 * cap)
            for key, arr in self.cols.items():
                grown = np.zeros((new,) + arr.shape[1:], arr.dtype)
                grown[: self.n] = arr[: self.n]
                self.cols[key] = grown
        for key, v in values.items():
            self.cols[key][self.n: need] = v
        self.n = need

    def view(self, key: str) -> np.ndarray:
        return self.cols[key][: self.n]


def grow(geometry: Geometry, plants: PlantSpec, *, up: np.ndarray, to_light: np.ndarray,
         end_year: float, epoch_years: float = 1.0, max_nodes: int = 2_000_000,
         progress=None, index: StandingIndex | None = None) -> GrowthResult:
    """Grow every plant from its start year to ``end_year`` over the standing geometry.

    up, to_light : (3,) unit vectors. ``max_nodes`` caps the total (the result says when
    it was reached). ``progress``: optional callable(epoch_index, epoch_count). ``index``:
    a :class:`StandingIndex` of ``geometry`` already built (the caller's, to build its BVHs
    once; it is moved on through the years).
    """
    up = np.asarray(up, float)
    to_light = np.asarray(to_light, float)
    fan = fan_directions()
    P = plants.count
    timings = {"index": 0.0, "rays": 0.0, "total": 0.0, "cpu": 0.0}
    t_all = _time.perf_counter()
    c_all = _time.process_time()
    dt = plants.size / plants.speed
    clearance = 0.05 * plants.size
    cling_dist = np.minimum(CLING_SIZES * plants.size, plants.max_adhesion)

    nodes = _Buffer({"pos": ((3,), np.float64), "birth": ((), np.float64), "plant": ((), np.int32),
                     "branch": ((), np.int64), "k": ((), np.int32), "cling": ((), bool),
                     "normal": ((3,), np.float64), "doom": ((), np.float64), "path": ((), np.float64),
                     "floating": ((), np.float64), "support": ((), np.int32), "key": ((), np.int64)})
    # which global iteration each plant step happened in (for finding a branch's j-th node)
    plant_iters = np.zeros((P, 64), np.int64)
    plant_steps = np.zeros(P, np.int64)
    branch_plant = _Buffer({"plant": ((), np.int32), "local": ((), np.int32), "step": ((), np.int64)})
    branch_count = np.zeros(P, np.int64)

    # tips (one per live branch), kept sorted by global branch id
    tip = {}
    t0 = _time.perf_counter()
    standing = StandingIndex(geometry) if index is None or index.geometry is not geometry else index
    timings["index"] += _time.perf_counter() - t0

    def index_at(year: float) -> StandingIndex:
        t0 = _time.perf_counter()
        out = standing.at(year)
        timings["index"] += _time.perf_counter() - t0
        return out

    groups = fan_groups()

    def query(index, pts, last_normal, plant_of, k=None):
        t0 = _time.perf_counter()
        if k is None:  # the full fan
            dirs = np.concatenate([np.broadcast_to(fan[None], (len(pts),) + fan.shape),
                                   -last_normal[:, None, :]], axis=1)
        else:
            dirs = np.concatenate([groups[k % 3], -last_normal[:, None, :]], axis=1)
        d, n, tri = index.nearest(pts, dirs, plants.max_adhesion[plant_of])
        timings["rays"] += _time.perf_counter() - t0
        near = np.isfinite(d)
        cling = d <= cling_dist[plant_of]
        support = np.where(cling, geometry.tri_support[np.maximum(tri, 0)], -1).astype(np.int32)
        return d, n, near, cling, support

    iteration = 0
    truncated = False
    # roots: main branch of every plant, node 0 at its start
    alive_plants = plants.start < end_year
    first_year = float(np.min(plants.start[alive_plants])) if alive_plants.any() else end_year
    idx0 = index_at(max(first_year, 0.0))
    pid = np.nonzero(alive_plants)[0].astype(np.int32)
    if len(pid):
        d, n, near, cling, support = query(idx0, plants.root[pid], np.zeros((len(pid), 3)), pid)
        bids = np.arange(len(pid), dtype=np.int64)
        branch_plant.append(plant=pid, local=np.zeros(len(pid), np.int32), step=np.zeros(len(pid), np.int64))
        branch_count[pid] = 1
        doom = np.full(len(pid), np.inf)  # a root stands in the soil: what it touches may fall, it stays
        root_node = np.full(P, -1, np.int64)
        root_node[pid] = np.arange(len(pid))
        nodes.append(pos=plants.root[pid], birth=plants.start[pid], plant=pid, branch=bids,
                     k=np.zeros(len(pid), np.int32), cling=cling, normal=n, doom=doom,
                     path=np.zeros(len(pid)), floating=np.zeros(len(pid)), support=support,
                     key=bids)
        plant_iters[pid, 0] = 0
        plant_steps[pid] = 1
        reach = plants.max_adhesion[pid]
        adh = np.where(near[:, None], -n * (1.0 - np.minimum(d, reach) / reach)[:, None], 0.0)
        pdir = np.broadcast_to(up, (len(pid), 3)).copy()  # Luft: a root starts upwards
        tip = dict(pos=plants.root[pid].astype(float), pdir=pdir, adh=adh, normal=n,
                   floating=np.zeros(len(pid)), ground=np.zeros(len(pid)), path=np.zeros(len(pid)), doom=doom,
                   plant=pid, branch=bids, local=np.zeros(len(pid), np.int64),
                   k=np.zeros(len(pid), np.int64), node=np.arange(len(pid), dtype=np.int64))
    else:
        root_node = np.full(P, -1, np.int64)
    clock = plants.start.astype(float).copy()

    n_epochs = max(1, int(np.ceil(end_year / epoch_years - 1e-9)))
    for e in range(n_epochs):
        y0 = e * epoch_years
        y1 = min(end_year, (e + 1) * epoch_years)
        if progress is not None:
            progress(e, n_epochs)
        if tip and iteration > 0:  # ivy shoots again from its root when stems have stopped
            shoots, iteration, plant_iters = _basal_shoots(tip, iteration, plants, nodes, plant_iters, plant_steps,
                                                           branch_plant, branch_count, root_node, clock, y0, y1,
                                                           up, to_light)
            if shoots:
                tip = _sorted({k: np.concatenate([tip[k], shoots[k]]) for k in tip})
        if not tip or not len(tip["pos"]):
            break
        index = index_at(y0)
        while True:
            if not len(tip["pos"]):
                break
            p_of = tip["plant"]
            now = clock[p_of]
            go = now < y1
            # tips whose support has fallen stop growing
            dead = go & (tip["doom"] <= now)
            if dead.any():
                tip = {k: v[~dead] for k, v in tip.items()}
                continue
            if not go.any():
                break
            if nodes.n + int(go.sum()) * 2 > max_nodes:
                truncated = True
                tip = {k: v[:0] for k, v in tip.items()}
                break
            iteration += 1
            stepping_plants = np.unique(p_of[go])
            if plant_iters.shape[1] <= plant_steps.max():
                plant_iters = np.pad(plant_iters, ((0, 0), (0, plant_iters.shape[1])))
            plant_iters[stepping_plants, plant_steps[stepping_plants]] = iteration
            tip = _step(tip, go, iteration, index, geometry, plants, nodes, query, clock, dt,
                        clearance, up, to_light, plant_iters, plant_steps, branch_plant,
                        branch_count, timings)
            plant_steps[stepping_plants] += 1
            clock[stepping_plants] += dt[stepping_plants]
        if truncated:
            break

    order = np.lexsort((nodes.view("k"), nodes.view("branch")))
    sup = nodes.view("support")[order]
    fell = np.where(sup >= 0, geometry.break_year[np.maximum(sup, 0)] if len(geometry.break_year) else np.inf, np.inf)
    timings["total"] = _time.perf_counter() - t_all
    timings["cpu"] = _time.process_time() - c_all
    return GrowthResult(
        pos=nodes.view("pos")[order], birth=nodes.view("birth")[order], plant=nodes.view("plant")[order],
        branch=nodes.view("branch")[order], k=nodes.view("k")[order], cling=nodes.view("cling")[order],
        normal=nodes.view("normal")[order], doom=nodes.view("doom")[order], path=nodes.view("path")[order],
        floating=nodes.view("floating")[order], support=nodes.view("support")[order],
        branch_plant=branch_plant.view("plant").copy(), branch_local=branch_plant.view("local").copy(),
        truncated=truncated, timings=timings, epochs=n_epochs, fell=fell)


def _step(tip, go, iteration, index, geometry, plants, nodes, query, clock, dt, clearance, up,
          to_light, plant_iters, plant_steps, branch_plant, branch_count, timings):
    """One growth step of the tips selected by ``go``; returns the new tip table."""
    if go.all():  # the usual case: every plant on the same clock
        T, rest = tip, None
    else:
        T = {k: v[go] for k, v in tip.items()}
        rest = {k: v[~go] for k, v in tip.items()}
    p = T["plant"]
    m = len(p)
    seed = plants.seed[p]
    size = plants.size[p]
    k_next = T["k"] + 1
    rnd = hash_unit_vectors(seed, T["local"], k_next, 0)
    rnd = _unit(rnd + plants.light_bias[p][:, None] * to_light[None] + plants.climb[p][:, None] * up[None], rnd)
    g = (plants.primary[p][:, None] * T["pdir"] + plants.random[p][:, None] * rnd
         + plants.adhesion[p][:, None] * T["adh"])
    grow_v = size[:, None] * _unit(g, T["pdir"])
    mf = plants.max_float[p]
    ratio = np.where(mf > 0, np.minimum(T["floating"] / np.maximum(mf, 1e-12), 1.0), (T["floating"] > 0) * 1.0)
    grav = -(size * plants.gravity[p] * ratio ** 0.7)[:, None] * up[None]
    disp = grow_v + grav

    # collisions: deflect along the surface, at most three times
    pos = T["pos"]
    ok = np.zeros(m, bool)
    pending = np.arange(m)
    clr = clearance[p]
    for attempt in range(4):
        if not len(pending):
            break
        dv = disp[pending]
        length = _norm(dv)
        moving = length > 1e-12
        dirs = np.where(moving[:, None], dv / np.where(moving, length, 1.0)[:, None], up)
        t0 = _time.perf_counter()
        t, n, _ = index.cast(pos[pending], dirs, length + clr[pending])
        timings["rays"] += _time.perf_counter() - t0
        hit = np.isfinite(t) & moving
        ok[pending[~hit]] = True
        pending = pending[hit]
        if not len(pending) or attempt == 3:
            break
        n = n[hit]
        dv = dv[hit]
        h = t[hit] * -np.einsum("ij,ij->i", dirs[hit], n)  # tip's distance to the plane
        along = dv - np.einsum("ij,ij->i", dv, n)[:, None] * n
        disp[pending] = along + n * (clr[pending] - h)[:, None]
    # tips that could not move die here
    if not ok.all():
        T = {k: v[ok] for k, v in T.items()}
        disp, grav, p, size = disp[ok], grav[ok], p[ok], size[ok]
    m = len(p)
    if m == 0:
        return _sorted(rest) if rest is not None else {k: v[:0] for k, v in tip.items()}
    new = T["pos"] + disp
    seg = _norm(disp)
    pdir = _unit(0.5 * T["pdir"] + 0.5 * _unit(disp - grav, T["pdir"]), T["pdir"])
    d, n, near, cling, support = query(index, new, T["normal"], p, T["k"] + 1)
    reach = plants.max_adhesion[p]
    adh = np.where(near[:, None], -n * (1.0 - np.minimum(d, reach) / reach)[:, None], 0.0)
    floating = np.where(cling, 0.0, T["floating"] + seg)
    on_ground = cling & (np.einsum("ij,j->i", n, up) > 0.7)
    ground = np.where(on_ground, T["ground"] + seg, np.where(cling, 0.0, T["ground"]))
    path = T["path"] + seg
    doom = np.where(cling, np.minimum(T["doom"], geometry.break_year[np.maximum(support, 0)]), T["doom"])
    birth = clock[p] + dt[p]
    k_new = T["k"] + 1
    first = nodes.n
    nodes.append(pos=new, birth=birth, plant=p.astype(np.int32), branch=T["branch"], k=k_new.astype(np.int32),
                 cling=cling, normal=n, doom=doom, path=path, floating=floating, support=support,
                 key=(np.int64(iteration) << np.int64(32)) + T["branch"])
    grown = dict(pos=new, pdir=pdir, adh=adh, normal=np.where(near[:, None], n, T["normal"]),
                 floating=floating, ground=ground, path=path, doom=doom, plant=p, branch=T["branch"],
                 local=T["local"], k=k_new, node=np.arange(first, first + m, dtype=np.int64))
    live = (floating <= plants.max_float[p]) & (path < plants.max_length[p]) \
        & (ground <= GROUND_RUN_SIZES * plants.size[p])
    if not live.all():
        grown = {k: v[live] for k, v in grown.items()}
        birth = birth[live]

    live = np.bincount(grown["plant"], minlength=plants.count)
    if rest is not None:
        live += np.bincount(rest["plant"], minlength=plants.count)
    sprouts = _branch(grown, iteration, plants, nodes, plant_iters, plant_steps, branch_plant,
                      branch_count, live, birth, up, to_light)
    parts = ([rest] if rest is not None else []) + [grown] + ([sprouts] if sprouts else [])
    if len(parts) == 1:
        return grown
    merged = {k: np.concatenate([part[k] for part in parts]) for k in grown}
    # sprouts have the newest branch ids: only waiting tips break the order
    return _sorted(merged) if rest is not None else merged


def _basal_shoots(tip, iteration, plants, nodes, plant_iters, plant_steps, branch_plant, branch_count,
                  root_node, clock, y0, y1, up, to_light):
    """One new shoot from the root of every started plant that grows fewer than
    ``maxBranches`` stems (ivy shoots again from its base when stems stop: their wall fell,
    they reached maxLength). Returns (tip table or None, iteration, plant_iters).

    Node keys must stay sorted and a branch's j-th node must lie j plant steps after its
    first: a plant that stepped in the last iteration gets its shoot as made in that step;
    a plant with no stem left gets a step of its own (a new iteration), which no other
    growing branch of it can miss."""
    P = plants.count
    live = np.bincount(tip["plant"], minlength=P) if len(tip["plant"]) else np.zeros(P, np.int64)
    started = (root_node >= 0) & (plant_steps > 0) & (clock < y1) & (branch_count < plants.max_branches * 64)
    last = plant_iters[np.arange(P), np.maximum(plant_steps - 1, 0)]
    stepped = np.nonzero(started & (live > 0) & (live < plants.max_branches) & (last == iteration))[0]
    bare = np.nonzero(started & (live == 0) & (clock >= plants.start))[0]
    if not len(stepped) and not len(bare):
        return None, iteration, plant_iters
    steps = plant_steps.copy()
    steps[stepped] -= 1
    key_it = np.full(P, iteration, np.int64)
    if len(bare):
        iteration += 1
        key_it[bare] = iteration
        clock[bare] = np.maximum(clock[bare], y0)  # a bare plant's clock stood still: it shoots now
        if plant_iters.shape[1] <= plant_steps.max():
            plant_iters = np.pad(plant_iters, ((0, 0), (0, plant_iters.shape[1])))
        plant_iters[bare, plant_steps[bare]] = iteration
        plant_steps[bare] += 1
    pc = np.concatenate([stepped, bare])  # in key order: this step's shoots, then the new step's
    n_new = len(pc)
    bids = np.arange(branch_plant.n, branch_plant.n + n_new, dtype=np.int64)
    local = branch_count[pc].copy()
    branch_count[pc] += 1
    branch_plant.append(plant=pc.astype(np.int32), local=local.astype(np.int32), step=steps[pc])
    src = root_node[pc]
    pos = nodes.view("pos")[src].copy()
    normal = nodes.view("normal")[src].copy()
    scling = nodes.view("cling")[src].copy()
    support = nodes.view("support")[src].copy()
    seed = plants.seed[pc]
    r = hash_unit_vectors(seed, local, np.zeros(n_new, np.int64), 7)
    pdir = _climb_direction(up, r, plants.light_bias[pc], to_light, scling, normal)
    first = nodes.n
    zeros = np.zeros(n_new)
    doom = np.full(n_new, np.inf)
    nodes.append(pos=pos, birth=clock[pc], plant=pc.astype(np.int32), branch=bids, k=np.zeros(n_new, np.int32),
                 cling=scling, normal=normal, doom=doom, path=zeros, floating=zeros, support=support,
                 key=(key_it[pc] << np.int64(32)) + bids)
    adh = np.where(scling[:, None], -0.5 * normal, 0.0)
    return dict(pos=pos, pdir=pdir, adh=adh, normal=normal, floating=zeros.copy(), ground=zeros.copy(),
                path=zeros.copy(), doom=doom,
                plant=pc, branch=bids, local=local, k=np.zeros(n_new, np.int64),
                node=np.arange(first, first + n_new, dtype=np.int64)), iteration, plant_iters


def _sorted(t):
    order = np.argsort(t["branch"], kind="stable")
    return {k: v[order] for k, v in t.items()}


def _branch(grown, iteration, plants, nodes, plant_iters, plant_steps, branch_plant, branch_count,
            live, birth, up, to_light):
    """New branches sprouting from live branches (Luft: more in the middle of a branch)."""
    m = len(grown["plant"])
    if m == 0:
        return None
    p = grown["plant"]
    seed = plants.seed[p]
    u = hash_uniform(seed, grown["local"], grown["k"], 3)
    f = 0.5 * (hash_uniform(seed, grown["local"], grown["k"], 4) + hash_uniform(seed, grown["local"], grown["k"], 5))
    j = np.minimum((f * (grown["k"] + 1)).astype(np.int64), grown["k"])
    # the sprouting node: branch b's j-th node was made at plant step (birth step of b) + j
    bstep = branch_plant.view("step")[grown["branch"]]
    it = plant_iters[p, bstep + j]
    keys = nodes.view("key")
    node = np.searchsorted(keys, (it << np.int64(32)) + grown["branch"])
    node = np.minimum(node, nodes.n - 1)
    cling = nodes.view("cling")[node]
    chance = plants.branching[p] * np.where(cling, 1.0, 0.3)
    ok = (u < chance) & (nodes.view("doom")[node] > birth) & (nodes.view("path")[node] < plants.max_length[p])
    if not ok.any():
        return None
    cand = np.nonzero(ok)[0]
    # at most max_branches growing at once per plant: keep the first candidates of each
    # plant (branch order); a branch that stops (its support fell, it reached maxLength)
    # leaves room for a new one, so a plant keeps taking what still stands
    order = np.argsort(p[cand], kind="stable")
    cand = cand[order]
    pc = p[cand]
    starts = np.searchsorted(pc, pc, side="left")
    rank = np.arange(len(cand)) - starts
    cand = cand[rank < (plants.max_branches[pc] - live[pc])]
    if not len(cand):
        return None
    cand = np.sort(cand)
    pc = p[cand]
    src = node[cand]
    n_new = len(cand)
    first_branch = branch_plant.n
    bids = np.arange(first_branch, first_branch + n_new, dtype=np.int64)
    # local ids: per plant, counting on from its current count
    order = np.argsort(pc, kind="stable")
    spc = pc[order]
    rank = np.arange(n_new) - np.searchsorted(spc, spc, side="left")
    local = np.empty(n_new, np.int64)
    local[order] = branch_count[spc] + rank
    np.add.at(branch_count, pc, 1)
    # born at this plant step (the step counter is bumped after the step)
    branch_plant.append(plant=pc.astype(np.int32), local=local.astype(np.int32), step=plant_steps[pc])
    pos = nodes.view("pos")[src].copy()
    normal = nodes.view("normal")[src].copy()
    scling = nodes.view("cling")[src]
    doom = nodes.view("doom")[src].copy()
    path = nodes.view("path")[src].copy()
    floating = nodes.view("floating")[src].copy()
    support = nodes.view("support")[src].copy()
    seed = plants.seed[pc]
    r = hash_unit_vectors(seed, local, np.zeros(n_new, np.int64), 6)
    pdir = _climb_direction(up, r, plants.light_bias[pc], to_light, scling, normal)
    nb = birth[cand]
    first = nodes.n
    nodes.append(pos=pos, birth=nb, plant=pc.astype(np.int32), branch=bids, k=np.zeros(n_new, np.int32),
                 cling=scling, normal=normal, doom=doom, path=path, floating=floating, support=support,
                 key=(np.int64(iteration) << np.int64(32)) + bids)
    adh = np.where(scling[:, None], -0.5 * normal, 0.0)
    return dict(pos=pos, pdir=pdir, adh=adh, normal=normal, floating=floating, ground=np.zeros(n_new), path=path,
                doom=doom,
                plant=pc, branch=bids, local=local, k=np.zeros(n_new, np.int64),
                node=np.arange(first, first + n_new, dtype=np.int64))

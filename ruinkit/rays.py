"""Rays through Embree, for every processor that needs them: one BVH over world-space
triangles, asked in batches that use every core.

Ivy feels for walls, moss looks for shade and trees for open sky, each with millions of
rays a run. Embree is asked directly where it can be (:mod:`ruinkit.embree`: shared buffers,
16 rays a call) and through embreex's classes otherwise; both give the same bits. Either casts
without holding Python's lock, so a large batch is cut into one slice per core and cast on
threads. A ray's answer does not depend on the slice it is in, so the results are the same
bits on one core or many. Set
``RUINKIT_THREADS`` to use fewer cores (1: the calling thread only), for instance where a
machine is shared by several worker processes.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ruinkit import embree

try:  # a real ray engine; ships with ruinkit's dependencies
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh
except ImportError:  # pragma: no cover - depends on the install
    rtcs = TriangleMesh = None

__all__ = ["Triangles", "available", "first_hits", "threads"]

#: below this many rays per thread a batch is cast on the calling thread (threads cost more:
#: ivy's batches of ~650 rays cast 20 % slower on two threads, measured on the town)
MIN_RAYS_PER_THREAD = 16_384
#: rays per Embree call: bounds the float32 copies of a very large batch
CHUNK = 1 << 19

_pool: tuple | None = None  # (process id, size, executor): a forked child makes its own


def available() -> bool:
    """Embree is installed."""
    return rtcs is not None


def threads() -> int:
    """Threads a batch may use: ``RUINKIT_THREADS`` if set, else the cores this process may run on."""
    env = os.environ.get("RUINKIT_THREADS", "").strip()
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise ValueError(f"RUINKIT_THREADS must be a whole number, not {env!r}") from None
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


class Triangles:
    """An Embree BVH over (t, 3, 3) world-space triangles; primitive ids are row numbers."""

    def __init__(self, triangles: np.ndarray, direct: bool | None = None):
        """``direct``: ask Embree through :mod:`ruinkit.embree` (default: where it loads)."""
        if rtcs is None:  # pragma: no cover - depends on the install
            raise ImportError("embreex is missing: pip install embreex")
        tris = np.ascontiguousarray(np.asarray(triangles, dtype=np.float32).reshape(-1, 3, 3))
        self.count = len(tris)
        if direct is None:
            direct = embree.library() is not None
        self.direct = embree.Scene(tris) if direct else None
        if direct:
            return
        self.scene = rtcs.EmbreeScene()
        if self.count:
            self._mesh = TriangleMesh(self.scene, tris)  # kept alive with the scene

    def intersect(self, origins, dirs, tmax):
        """First hit of each ray within ``tmax`` (scalar or (n,)).

        Returns (triangle (n,) int64, -1 for a miss; distance (n,) float64, inf for a miss;
        geometric normal (n, 3) float32 as Embree gives it: not unit, wound as the triangle).
        """
        n = len(origins)
        tri = np.full(n, -1, np.int64)
        t = np.full(n, np.inf)
        ng = np.zeros((n, 3), np.float32)
        if not self.count or not n:
            return tri, t, ng
        o, d, far = _inputs(origins, dirs, tmax, n)
        if self.direct is not None:
            for lo in range(0, n, CHUNK):
                hi = min(n, lo + CHUNK)
                buf = self.direct.pack(o[lo:hi], d[lo:hi], far[lo:hi], embree.HIT_FIELDS)
                _spread_packets(lambda a, b: self.direct.cast(buf, hi - lo, a, b, occluded=False), len(buf))
                tri[lo:hi], t[lo:hi], ng[lo:hi] = self.direct.hits(buf, hi - lo)
            return tri, t, ng

        def one(a: int, b: int) -> None:
            res = self.scene.run(o[a:b], d[a:b], dists=far[a:b].copy(), output=1)
            prim = np.asarray(res["primID"], np.int64)
            hit = prim >= 0
            tri[a:b] = np.where(hit, prim, -1)
            t[a:b] = np.where(hit, np.asarray(res["tfar"], np.float64), np.inf)
            ng[a:b] = res["Ng"]

        _spread(one, n)
        return tri, t, ng

    def occluded(self, origins, dirs, tmax) -> np.ndarray:
        """(n,) bool: the ray meets a triangle within ``tmax`` (scalar or (n,))."""
        n = len(origins)
        out = np.zeros(n, bool)
        if not self.count or not n:
            return out
        o, d, far = _inputs(origins, dirs, tmax, n)
        if self.direct is not None:
            for lo in range(0, n, CHUNK):
                hi = min(n, lo + CHUNK)
                buf = self.direct.pack(o[lo:hi], d[lo:hi], far[lo:hi], embree.RAY_FIELDS)
                _spread_packets(lambda a, b: self.direct.cast(buf, hi - lo, a, b, occluded=True), len(buf))
                out[lo:hi] = self.direct.blocked(buf, hi - lo)
            return out

        def one(a: int, b: int) -> None:
            out[a:b] = self.scene.run(o[a:b], d[a:b], dists=far[a:b].copy(), query="OCCLUDED") >= 0

        _spread(one, n)
        return out


def first_hits(bvhs, origins, dirs, tmax):
    """The nearest hit of each ray over several BVHs, an earlier BVH winning a tie: the same
    answer as casting on each in turn, with the hit so far as the ray's end, and keeping a
    later hit only when it is strictly nearer.

    Returns (which BVH (n,) int64, -1 for a miss; triangle in it; distance; normal), the last
    three as :meth:`Triangles.intersect`. With the direct binding the rays are packed once and
    cast on each BVH in place: one packing and unpacking per batch, not one per BVH (ivy's
    two-BVH casts on the town: 2.57 -> 2.24 s, timed by instrumenting them).
    """
    n = len(origins)
    which = np.full(n, -1, np.int64)
    tri = np.full(n, -1, np.int64)
    t = np.full(n, np.inf)
    ng = np.zeros((n, 3), np.float32)
    live = [(k, b) for k, b in enumerate(bvhs) if b.count]
    if not n or not live:
        return which, tri, t, ng
    if any(b.direct is None for _, b in live):
        for k, b in live:
            tri_k, t_k, ng_k = b.intersect(origins, dirs, np.minimum(tmax, t))
            nearer = t_k < t
            which[nearer], tri[nearer], t[nearer], ng[nearer] = k, tri_k[nearer], t_k[nearer], ng_k[nearer]
        return which, tri, t, ng
    o, d, far = _inputs(origins, dirs, tmax, n)
    for lo in range(0, n, CHUNK):
        hi = min(n, lo + CHUNK)
        m = hi - lo
        buf = live[0][1].direct.pack(o[lo:hi], d[lo:hi], far[lo:hi], embree.HIT_FIELDS)
        part = np.full(buf.shape[::2], -1, np.int64)  # (packets, 16)
        for k, b in live:
            kept = embree.Scene.begin_later_cast(buf) if part.max() >= 0 else None
            _spread_packets(lambda a, z: b.direct.cast(buf, m, a, z, occluded=False), len(buf))
            part[embree.Scene.end_later_cast(buf, kept)] = k
        tri[lo:hi], t[lo:hi], ng[lo:hi] = embree.Scene.hits(buf, m)
        which[lo:hi] = part.reshape(-1)[:m]
    return which, tri, t, ng


def _inputs(origins, dirs, tmax, n):
    o = np.ascontiguousarray(origins, dtype=np.float32).reshape(n, 3)
    d = np.ascontiguousarray(np.broadcast_to(np.asarray(dirs, np.float32), (n, 3)))
    far = np.ascontiguousarray(np.broadcast_to(np.asarray(tmax, np.float32), (n,)))
    return o, d, far


def _pool_of(parts: int) -> ThreadPoolExecutor:
    global _pool
    if _pool is None or _pool[0] != os.getpid() or _pool[1] < parts:
        _pool = (os.getpid(), parts, ThreadPoolExecutor(max_workers=parts, thread_name_prefix="ruinkit-rays"))
    return _pool[2]


def _spread_packets(cast, packets: int) -> None:
    """Call ``cast(a, b)`` over packet ranges covering ``range(packets)``, one per thread
    when there are enough rays."""
    parts = min(threads(), packets * embree.PACKET // MIN_RAYS_PER_THREAD)
    if parts <= 1:
        cast(0, packets)
        return
    cuts = np.linspace(0, packets, parts + 1).astype(int)
    pool = _pool_of(parts)
    for f in [pool.submit(cast, int(a), int(b)) for a, b in zip(cuts[:-1], cuts[1:])]:
        f.result()


def _spread(one, n: int) -> None:
    """Call ``one(a, b)`` over slices covering ``range(n)``: in chunks of at most
    :data:`CHUNK`, each cut into one slice per thread when it is large enough."""
    k = threads()
    for lo in range(0, n, CHUNK):
        hi = min(n, lo + CHUNK)
        parts = min(k, (hi - lo) // MIN_RAYS_PER_THREAD)
        if parts <= 1:
            one(lo, hi)
            continue
        cuts = np.linspace(lo, hi, parts + 1).astype(int)
        pool = _pool_of(parts)
        for f in [pool.submit(one, int(a), int(b)) for a, b in zip(cuts[:-1], cuts[1:])]:
            f.result()

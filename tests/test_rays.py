"""The core's Embree rays (ruinkit.rays): right answers, and the same bits on any number of threads."""

from __future__ import annotations

import numpy as np
import pytest

from ruinkit import rays

pytestmark = pytest.mark.skipif(not rays.available(), reason="embreex not installed")


def _scene(rng, n=400):
    centres = rng.uniform(0, 10, (n, 1, 3))
    return centres + rng.normal(size=(n, 3, 3)) * 0.4


def _rays(rng, n):
    o = rng.uniform(-1, 11, (n, 3))
    d = rng.normal(size=(n, 3))
    return o, d / np.linalg.norm(d, axis=1)[:, None]


def _brute(tris, o, d, tmax):
    """Nearest hit by Moller-Trumbore over every triangle (float64)."""
    e1, e2 = tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]
    best_t = np.full(len(o), np.inf)
    best = np.full(len(o), -1)
    for i in range(len(o)):
        p = np.cross(d[i], e2)
        det = np.einsum("ij,ij->i", e1, p)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = o[i] - tris[:, 0]
        u = np.einsum("ij,ij->i", s, p) * inv
        q = np.cross(s, e1)
        v = (q @ d[i]) * inv
        t = np.einsum("ij,ij->i", e2, q) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t <= tmax)
        if hit.any():
            j = np.argmin(np.where(hit, t, np.inf))
            best_t[i], best[i] = t[j], j
    return best, best_t


def test_intersect_and_occluded_find_the_nearest_triangle():
    rng = np.random.default_rng(3)
    tris = _scene(rng, 1500)
    o, d = _rays(rng, 300)
    bvh = rays.Triangles(tris)
    tri, t, ng = bvh.intersect(o, d, 4.0)
    ref, ref_t = _brute(tris, o, d, 4.0)
    assert (tri >= 0).sum() > 30  # the draw hits something
    # the same triangle, at the same distance (float32 inside Embree), bar grazing rays
    assert (tri == ref).mean() > 0.98
    same = tri == ref
    np.testing.assert_allclose(t[same & (tri >= 0)], ref_t[same & (ref >= 0)], rtol=1e-4, atol=1e-4)
    assert np.isinf(t[tri < 0]).all() and (ng[tri < 0] == 0).all()
    # the normal is the triangle's (up to length)
    n_ref = np.cross(tris[tri[tri >= 0], 1] - tris[tri[tri >= 0], 0], tris[tri[tri >= 0], 2] - tris[tri[tri >= 0], 0])
    cos = np.einsum("ij,ij->i", ng[tri >= 0], n_ref) / np.linalg.norm(ng[tri >= 0], axis=1) / np.linalg.norm(n_ref, axis=1)
    assert (np.abs(cos) > 0.999).all()
    np.testing.assert_array_equal(bvh.occluded(o, d, 4.0), tri >= 0)


def test_threads_give_the_same_bits(monkeypatch):
    rng = np.random.default_rng(5)
    bvh = rays.Triangles(_scene(rng, 3000))
    o, d = _rays(rng, 50_000)
    tmax = rng.uniform(0.5, 6.0, len(o))
    monkeypatch.setattr(rays, "MIN_RAYS_PER_THREAD", 1000)
    monkeypatch.setattr(rays, "CHUNK", 20_000)  # chunks and threads both
    out = {}
    for k in ("1", "2", "3"):
        monkeypatch.setenv("RUINKIT_THREADS", k)
        out[k] = bvh.intersect(o, d, tmax) + (bvh.occluded(o, d, tmax),)
    for k in ("2", "3"):
        for a, b in zip(out["1"], out[k]):
            np.testing.assert_array_equal(a, b)
    assert (out["1"][0] >= 0).mean() > 0.2


def test_empty_scene_and_bad_thread_setting(monkeypatch):
    bvh = rays.Triangles(np.zeros((0, 3, 3)))
    tri, t, _ = bvh.intersect(np.zeros((4, 3)), np.tile([0, 0, 1.0], (4, 1)), 1.0)
    assert (tri == -1).all() and np.isinf(t).all()
    assert not bvh.occluded(np.zeros((4, 3)), [0, 0, 1.0], 1.0).any()
    monkeypatch.setenv("RUINKIT_THREADS", "many")
    with pytest.raises(ValueError, match="RUINKIT_THREADS"):
        rays.threads()


def _ties(rng):
    """A grid of unit squares split in two triangles (shared edges and corners), and a
    second copy of some of them on top (coincident faces): rays through edges and onto
    doubled faces are where two engines could answer differently."""
    cells = []
    for x in range(6):
        for y in range(6):
            a, b, c, d = (x, y, 0), (x + 1, y, 0), (x + 1, y + 1, 0), (x, y + 1, 0)
            cells += [[a, b, c], [a, c, d]]
    tris = np.asarray(cells, float)
    return np.concatenate([tris, tris[rng.choice(len(tris), 20, replace=False)]])


@pytest.mark.skipif(not rays.embree._candidates(), reason="no Embree library beside embreex")
@pytest.mark.parametrize("scene", ["soup", "ties"])
def test_direct_binding_answers_as_embreex_does(scene):
    """ruinkit.embree builds on shared buffers and casts 16 rays a call; it must give the
    same bits as embreex's classes: triangle, distance and normal, hit or miss. (Where the
    library is there, its self-check must pass: a silent fallback would hide a broken binding.)"""
    assert rays.embree.library() is not None
    rng = np.random.default_rng(11)
    if scene == "soup":
        tris = _scene(rng, 2000)
        o, d = _rays(rng, 4001)  # not a whole number of packets
    else:
        tris = _ties(rng)
        o = np.column_stack([rng.integers(0, 7, 3001) + rng.choice([0, 0.5], 3001),
                             rng.integers(0, 7, 3001) + rng.choice([0, 0.5], 3001), np.full(3001, 2.0)])
        d = np.tile([0, 0, -1.0], (3001, 1))
        d[::3] = [0.3, 0.2, -1.0] / np.linalg.norm([0.3, 0.2, -1.0])
    tmax = rng.uniform(0.5, 6.0, len(o))
    direct, embreex = rays.Triangles(tris, direct=True), rays.Triangles(tris, direct=False)
    assert direct.direct is not None and embreex.direct is None
    a, b = direct.intersect(o, d, tmax), embreex.intersect(o, d, tmax)
    for x, y in zip(a, b):
        assert x.dtype == y.dtype
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(direct.occluded(o, d, tmax), embreex.occluded(o, d, tmax))
    assert 0.1 < (a[0] >= 0).mean() < 1.0  # hits and misses both
    for n in (1, 15, 16, 17):  # a lone ray, a part packet, a full one, one over
        for x, y in zip(direct.intersect(o[:n], d[:n], tmax[:n]), embreex.intersect(o[:n], d[:n], tmax[:n])):
            np.testing.assert_array_equal(x, y)


def test_without_the_library_embreex_answers(monkeypatch, tmp_path):
    """A library that is not Embree 4 (here the C maths library, or no file) is refused by the
    self-check, and the rays still come, through embreex."""
    import ctypes.util

    from ruinkit import embree

    for lib in (ctypes.util.find_library("m") or "libm.so.6", str(tmp_path / "missing.so")):
        monkeypatch.setattr(embree, "_state", {})
        monkeypatch.setenv("RUINKIT_EMBREE_LIB", lib)
        assert embree.library() is None
        bvh = rays.Triangles(_ties(np.random.default_rng(1)))
        assert bvh.direct is None
        tri, t, _ = bvh.intersect(np.array([[0.25, 0.75, 1.0]]), [0, 0, -1.0], 5.0)
        assert tri[0] >= 0 and t[0] == pytest.approx(1.0)


@pytest.mark.parametrize("direct", [True, False])
def test_first_hits_over_several_bvhs_keep_the_nearest_and_the_first_on_a_tie(direct):
    """first_hits over BVHs A, B, C equals casting on each in turn with the hit so far as
    the end and keeping a later hit only when strictly nearer; B repeats some of A's faces
    exactly, so those rays tie and must stay A's. The direct binding's one-buffer cast and
    embreex's separate casts give the same bits."""
    if direct and rays.embree.library() is None:
        pytest.skip("no Embree library beside embreex")
    rng = np.random.default_rng(21)
    a = _ties(rng)[:72]
    b = np.concatenate([a[rng.choice(len(a), 30, replace=False)], _scene(rng, 300) * 0.6])
    c = _scene(rng, 500) * 0.6 + [0, 0, 0.2]
    n = 5003
    o = np.column_stack([rng.uniform(0, 6, n), rng.uniform(0, 6, n), rng.uniform(1.0, 4.0, n)])
    d = np.where(rng.random(n)[:, None] < 0.5, [0, 0, -1.0], rng.normal(size=(n, 3)))
    d /= np.linalg.norm(d, axis=1)[:, None]
    tmax = rng.uniform(0.5, 6.0, n)
    bvhs = [rays.Triangles(x, direct=direct) for x in (a, b, c)]
    which, tri, t, ng = rays.first_hits(bvhs, o, d, tmax)
    # the definition, one BVH at a time
    ref_w, ref_tri, ref_t, ref_ng = np.full(n, -1), np.full(n, -1), np.full(n, np.inf), np.zeros((n, 3), np.float32)
    for k, bvh in enumerate(bvhs):
        tri_k, t_k, ng_k = bvh.intersect(o, d, np.minimum(tmax, ref_t))
        nearer = t_k < ref_t
        ref_w[nearer], ref_tri[nearer], ref_t[nearer], ref_ng[nearer] = k, tri_k[nearer], t_k[nearer], ng_k[nearer]
    for x, y in zip((which, tri, t, ng), (ref_w, ref_tri, ref_t, ref_ng)):
        np.testing.assert_array_equal(x, y)
    assert set(np.unique(which)) == {-1, 0, 1, 2}
    # the doubled faces: straight-down rays onto them tie between A and B; B never takes
    # them (C, above, may be nearer)
    down = (d[:, 2] == -1.0) & (which >= 0)
    on_a = bvhs[0].intersect(o[down], d[down], tmax[down])[1]
    tie = np.isfinite(on_a) & (on_a == bvhs[1].intersect(o[down], d[down], tmax[down])[1])
    assert (which[down][tie] == 0).sum() > 20 and not (which[down][tie] == 1).any()
    # an empty BVH among them changes nothing
    empty = rays.Triangles(np.zeros((0, 3, 3)), direct=direct)
    for x, y in zip(rays.first_hits([empty] + bvhs, o, d, tmax)[1:], (tri, t, ng)):
        np.testing.assert_array_equal(x, y)

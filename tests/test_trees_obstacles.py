"""The trees processor's ray queries (``ruinkit_trees.sites.Obstacles``): a ray passes through
what is absent at its year and never through what is there, also where an absent face lies
exactly on a present one (fracture's neighbouring fragments share their cut faces; a fallen
slab lay on the wall top it rested on; rubble lies on a floor)."""

from __future__ import annotations

import numpy as np
import pytest

from ruinkit import rays
from ruinkit_trees.sites import Obstacles
from test_moss_scenes import box_faces

INF = np.inf


def box_tris(lo, hi, diagonal: int = 0, flip: bool = False) -> np.ndarray:
    """A box's 12 triangles (outward), its quads cut along one diagonal or the other;
    ``flip`` winds them the other way (inward)."""
    quads = box_faces(lo, hi)[0].reshape(6, 4, 3)
    cut = ([0, 1, 2], [0, 2, 3]) if diagonal == 0 else ([0, 1, 3], [1, 2, 3])
    tris = np.concatenate([quads[:, cut[0]], quads[:, cut[1]]])
    return tris[:, ::-1] if flip else tris


def grid(n: int, lo: float, hi: float) -> np.ndarray:
    """n x n points over [lo, hi]², off the boxes' diagonals (a ray along a shared edge is
    a tie Embree settles either way)."""
    u = np.linspace(lo, hi, n) + 0.00137
    return np.stack(np.meshgrid(u, u + 0.00071, indexing="ij"), axis=-1).reshape(-1, 2)


def stack(parts):
    """[(triangles, since, until), ...] -> one Obstacles and the part each triangle is in."""
    tris = np.concatenate([p[0] for p in parts])
    since = np.concatenate([np.full(len(p[0]), p[1], float) for p in parts])
    until = np.concatenate([np.full(len(p[0]), p[2], float) for p in parts])
    part = np.concatenate([np.full(len(p[0]), i) for i, p in enumerate(parts)])
    return Obstacles(tris, since, until, solid=part), part, tris


CASES = [(order, diagonal, flip) for order in (0, 1) for diagonal in (0, 1) for flip in (False, True)]


@pytest.mark.parametrize("order,diagonal,flip", CASES)
def test_rays_stop_on_a_standing_slab_under_a_fallen_block(order, diagonal, flip):
    """A block that lay on a slab falls at year 5: at year 10 a ray down through where it
    was meets the slab's top (the face the block's underside lay on), never its underside."""
    slab = (box_tris((0, 0, 0), (4, 4, 0.2)), 0.0, INF)
    block = (box_tris((0, 0, 0.2), (4, 4, 1.2), diagonal, flip), 0.0, 5.0)
    obs, part, _ = stack([slab, block] if order == 0 else [block, slab])
    xy = grid(32, 0.05, 3.95)  # 1,024 rays over the shared face
    origins = np.column_stack([xy, np.full(len(xy), 3.0)])
    hit, dist, tri = obs.first_hit(origins, (0, 0, -1), 10.0, 10.0)
    assert hit.all()
    np.testing.assert_allclose(dist, 2.8, atol=1e-5)
    assert (part[tri] == (0 if order == 0 else 1)).all()
    # before it falls the block is hit; rays of both years in one batch
    years = np.where(np.arange(len(xy)) % 2, 2.0, 10.0)
    hit, dist, _ = obs.first_hit(origins, (0, 0, -1), 10.0, years)
    assert hit.all()
    np.testing.assert_allclose(dist, np.where(years < 5, 1.8, 2.8), atol=1e-5)


@pytest.mark.parametrize("order,diagonal,flip", CASES)
def test_rays_up_stop_under_a_standing_slab_over_a_fallen_block(order, diagonal, flip):
    """The other side: a fallen block under a standing slab; rays up meet the slab's underside."""
    slab = (box_tris((0, 0, 0), (4, 4, 0.2), diagonal), 0.0, INF)
    block = (box_tris((0, 0, -1), (4, 4, 0), 1 - diagonal, flip), 0.0, 5.0)
    obs, part, _ = stack([slab, block] if order == 0 else [block, slab])
    xy = grid(32, 0.05, 3.95)
    origins = np.column_stack([xy, np.full(len(xy), -2.0)])
    hit, dist, tri = obs.first_hit(origins, (0, 0, 1), 10.0, 10.0)
    assert hit.all()
    np.testing.assert_allclose(dist, 2.0, atol=1e-5)
    assert (part[tri] == (0 if order == 0 else 1)).all()


@pytest.mark.parametrize("order,diagonal,flip", CASES)
def test_rays_stop_on_the_cut_face_of_a_standing_fragment(order, diagonal, flip):
    """A wall fractured in two cells that share their cut face; the left one falls at year 5.
    Rays along the wall through the fallen cell meet the standing cell's cut face, and both
    cells' rubble is never in the way before it lands."""
    left = (box_tris((0, 0, 0), (2, 0.5, 3), diagonal, flip), 0.0, 5.0)
    right = (box_tris((2, 0, 0), (4, 0.5, 3)), 0.0, 30.0)
    rubble = (box_tris((0, 0, 0), (2, 0.5, 3), 1 - diagonal), 8.0, INF)  # lands where it stood, at 8
    parts = [left, right, rubble]
    obs, part, _ = stack(parts if order == 0 else parts[::-1])
    y, z = np.meshgrid(np.linspace(0.02, 0.48, 32) + 0.00137, np.linspace(0.05, 2.95, 32), indexing="ij")
    origins = np.column_stack([np.full(y.size, -1.0), y.ravel(), z.ravel()])
    for year, d in ((6.0, 3.0), (2.0, 1.0), (9.0, 1.0), (31.0, 1.0)):
        hit, dist, tri = obs.first_hit(origins, (1, 0, 0), 10.0, year)
        assert hit.all(), year
        np.testing.assert_allclose(dist, d, atol=1e-5)
        if year == 6.0:
            assert (part[tri] == 1).all()  # the standing cell, listed second either way
    # past year 30 only the rubble stands: nothing beyond it
    hit, _, _ = obs.first_hit(origins + (3.5, 0, 0), (1, 0, 0), 10.0, 31.0)
    assert not hit.any()


def test_rubble_not_yet_there_never_hides_the_floor_it_will_lie_on():
    """Rubble lands (``since``) at year 12 on a floor that stands until 30: at year 10 rays
    down meet the floor's top, at 20 the rubble's, at 40 (the floor gone) the rubble's."""
    floor = (box_tris((0, 0, 0), (4, 4, 0.2)), 0.0, 30.0)
    rubble = (box_tris((0, 0, 0.2), (4, 4, 0.6), 1, True), 12.0, INF)
    for parts in ([floor, rubble], [rubble, floor]):
        obs, _, _ = stack(parts)
        xy = grid(32, 0.05, 3.95)
        origins = np.column_stack([xy, np.full(len(xy), 3.0)])
        for year, d in ((10.0, 2.8), (20.0, 2.4), (40.0, 2.4)):
            hit, dist, _ = obs.first_hit(origins, (0, 0, -1), 10.0, year)
            assert hit.all()
            np.testing.assert_allclose(dist, d, atol=1e-5)


def _fractured_block(rng):
    """A 3 x 3 x 3 block of cells (neighbours share faces exactly), each breaking at a year
    of its own, some lying as rubble (their end pose) on a shared face of another cell."""
    parts = []
    for i in range(3):
        for j in range(3):
            for k in range(3):
                lo = np.array([i, j, k], float)
                until = float(rng.choice([INF, 5.0, 10.0, 15.0, 20.0]))
                parts.append((box_tris(lo, lo + 1, int(rng.integers(2)), bool(rng.integers(2))), 0.0, until))
    for i in range(3):  # rubble on the top, and on the side, of the block
        lo = np.array([i, float(rng.integers(3)), 3.0])
        parts.append((box_tris(lo, lo + 1, int(rng.integers(2))), float(rng.choice([6.0, 12.0, 18.0])), INF))
        lo = np.array([3.0, i, float(rng.integers(3))])
        parts.append((box_tris(lo, lo + 1, int(rng.integers(2))), float(rng.choice([6.0, 12.0, 18.0])), INF))
    order = rng.permutation(len(parts))
    return [parts[p] for p in order]


@pytest.mark.parametrize("seed", range(4))
def test_first_hits_are_those_of_a_bvh_of_what_is_there(seed):
    """Many rays at many years through a fractured block full of shared faces: each first hit
    is at the distance a BVH built over exactly what is there at that ray's year gives."""
    rng = np.random.default_rng(seed)
    obs, _, tris = stack(_fractured_block(rng))
    n = 4000
    axis = rng.integers(3, size=n)
    sign = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    dirs = np.zeros((n, 3))
    dirs[np.arange(n), axis] = sign
    origins = rng.uniform(-0.5, 4.5, (n, 3)) + 0.000313
    origins[np.arange(n), axis] = np.where(sign > 0, -1.0, 5.0)  # from outside, along an axis
    tilted = rng.random(n) < 0.3  # and some rays at a slant
    dirs[tilted] += rng.normal(0, 0.2, (int(tilted.sum()), 3))
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    years = rng.choice([0.0, 7.0, 12.0, 16.0, 25.0], n)
    hit, dist, tri = obs.first_hit(origins, dirs, 20.0, years)
    for year in np.unique(years):
        rows = years == year
        there = (obs.since <= year) & (year < obs.until)
        ref_tri, ref_t, _ = rays.Triangles(tris[there]).intersect(origins[rows], dirs[rows], 20.0)
        assert (hit[rows] == (ref_tri >= 0)).all(), year
        np.testing.assert_allclose(dist[rows][hit[rows]], ref_t[ref_tri >= 0], atol=1e-5)
        assert there[tri[rows][hit[rows]]].all()

"""Fracture's batched (numpy, many at once) paths against their one-at-a-time references."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

import ruinkit  # noqa: F401  (registers the schema)
from pxr import Sdf

from ruinkit import apply
from ruinkit_fracture import FractureProcessor
from ruinkit_fracture import polytope as PT
from ruinkit_fracture import prep, volume

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_buildings import load_obj  # noqa: E402

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


def _box_tris(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    V, faces, _ = PT.box(lo, hi)
    tris = [(f[0], f[k], f[k + 1]) for f in faces for k in (1, 2)]
    return V, np.array(tris)


def _pieces(rng):
    """Touching boxes, a rotated box, a box split into fans of triangles and a convex hull."""
    from scipy.spatial import ConvexHull

    parts = [_box_tris((0, 0, 0), (4, 0.3, 3)), _box_tris((0, 0.3, 0), (4, 2, 0.2)),
             _box_tris((1, 1, 0.2), (1.5, 1.5, 2.5))]
    V, T = _box_tris((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5))
    a = 0.4
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]) @ \
        np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    parts.append((V @ R.T + [2.5, 1.2, 1.5], T))
    # a box side as four triangles around a centre vertex (a coplanar group of more than two)
    V = np.vstack([PT.box(np.array([3, 0.5, 0.5]), np.array([3.8, 1.5, 1.2]))[0], [[3.4, 1.0, 1.2]]])
    top = [(4, 5, 8), (5, 6, 8), (6, 7, 8), (7, 4, 8)]
    T = [t for t in _box_tris((0, 0, 0), (1, 1, 1))[1].tolist() if not all(i >= 4 for i in t)] + top
    parts.append((V, np.array(T)))
    X = rng.normal(size=(30, 3)) * 0.4 + [0.8, 1.0, 1.8]
    S = ConvexHull(X).simplices.copy()
    A, B, C = X[S[:, 0]], X[S[:, 1]], X[S[:, 2]]
    inward = np.einsum("ij,ij->i", np.cross(B - A, C - A), A - X.mean(axis=0)) < 0
    S[inward] = S[inward][:, ::-1]  # wound outward
    parts.append((X, S))
    pts, tris, base = [], [], 0
    for V, T in parts:
        pts.append(V)
        tris.append(T + base)
        base += len(V)
    P = np.vstack(pts)
    T = np.vstack(tris)
    tol = float(np.linalg.norm(P.max(axis=0) - P.min(axis=0))) * prep.REL_TOL
    wp, pieces = prep.split_pieces(P, T, np.arange(len(T)), tol)
    return wp, pieces, tol


@pytest.mark.parametrize("n_sites", [1, 12, 40, 160])
def test_convex_cells_of_many_pieces_at_once_match_one_piece_at_a_time(n_sites):
    rng = np.random.default_rng(n_sites)
    wp, pieces, tol = _pieces(rng)
    assert len(pieces) == 6 and all(p.convex for p in pieces)
    sites = rng.uniform(wp.min(axis=0) - 0.2, wp.max(axis=0) + 0.2, size=(n_sites, 3))
    vor = volume.Voronoi(sites)
    many = volume.fracture_convex_many(wp, list(enumerate(pieces)), vor, tol)
    assert np.all(np.diff(many.piece * 10**6 + many.cell) > 0)  # sorted by (piece, cell)
    total = 0
    for k, p in enumerate(pieces):
        one = volume.fracture_convex(wp, p, k, vor, tol)
        got = [many.raw(q) for q in np.nonzero(many.piece == k)[0]]
        assert [c.cell for c in got] == [c.cell for c in one]
        for a, b in zip(one, got):
            assert b.piece == k and b.convex
            assert b.loops() == [list(f) for f in a.faces]
            assert list(b.labels) == list(a.labels)
            np.testing.assert_array_equal(b.V, a.V)  # the same arithmetic: the same bits
        total += len(one)
    assert total >= (len(pieces) if n_sites > 1 else 6)
    if n_sites >= 40:
        assert total > 3 * len(pieces)  # the sites really cut the pieces


def test_clip_batch_matches_clip_on_each_polytope():
    rng = np.random.default_rng(5)
    polys = []
    for _ in range(40):
        lo = rng.uniform(-1, 0, 3)
        polys.append(PT.box(lo, lo + rng.uniform(0.2, 1.5, 3), label=-7))
    for step in range(6):
        n = rng.normal(size=(len(polys), 3))
        n /= np.linalg.norm(n, axis=1)[:, None]
        d = rng.uniform(-0.6, 0.3, len(polys))
        if step == 2:
            n[:5] = [0, 0, 1]  # planes through faces and vertices: nothing or all on the plane
            d[:5] = [polys[i][0][:, 2].max() for i in range(5)]
        B = _batch(polys)
        got, alive = PT.clip_batch(B, n, d, np.arange(len(polys)) + 100, 1e-9)
        want = [PT.clip(V, f, lab, n[i], d[i], 100 + i, 1e-9) for i, (V, f, lab) in enumerate(polys)]
        assert alive.tolist() == [w is not None for w in want]
        out = _unbatch(got)
        for w, g in zip([w for w in want if w is not None], out):
            Vw, fw = PT.compact(w[0], w[1])
            Vg, fg, lg = g
            assert fg == fw and lg == list(w[2])
            np.testing.assert_array_equal(Vg, Vw)
        polys = [w for w in want if w is not None]
        polys = [(*PT.compact(p[0], p[1]), list(p[2])) for p in polys]
        if not polys:
            break


def _batch(polys):
    V = np.vstack([p[0] for p in polys])
    nv = [len(p[0]) for p in polys]
    vo = np.cumsum([0] + nv)
    cv = np.array([i + vo[k] for k, p in enumerate(polys) for f in p[1] for i in f], np.int64)
    return PT.Batch(V, np.concatenate([np.arange(n) for n in nv]), np.repeat(np.arange(len(polys)), nv),
                    np.array(nv), cv, np.repeat(np.arange(len(polys)), [len(p[1]) for p in polys]),
                    np.array([x for p in polys for x in p[2]], np.int64),
                    np.array([len(f) for p in polys for f in p[1]], np.int64))


def _unbatch(B):
    out = []
    cst = np.cumsum(B.fcount) - B.fcount
    for q in range(B.n):
        rows = np.nonzero(B.vpoly == q)[0]
        rows = rows[np.argsort(B.vid[rows])]
        local = {int(r): k for k, r in enumerate(rows)}
        faces = [[local[int(v)] for v in B.cv[cst[f]:cst[f] + B.fcount[f]]] for f in np.nonzero(B.fpoly == q)[0]]
        out.append((B.V[rows], faces, B.flabel[B.fpoly == q].tolist()))
    return out


@pytest.mark.slow
def test_touching_bench_house_has_no_contacts_of_rounding_noise(tmp_path):
    """Faces of touching solids that only share an edge overlap by ~1e-16 m^2 after clipping:
    such pairs are no contact (they were neighbours of zero area before)."""
    obj = SHARED / "bench" / "buildings" / "a_house_1floor.obj"
    if not obj.exists():
        pytest.skip("shared bench data not available")
    from pxr import Usd, UsdGeom, Vt

    verts, faces = load_obj(obj)
    stage = Usd.Stage.CreateNew(str(tmp_path / "scene.usda"))
    UsdGeom.SetStageUpAxis(stage, "Z")
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)  # the bench OBJs are in metres (USD's fallback is cm)
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    UsdGeom.Xform.Define(stage, "/World/House")
    m = UsdGeom.Mesh.Define(stage, "/World/House/walls")
    m.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.array(verts, np.float32)))
    m.CreateFaceVertexCountsAttr(Vt.IntArray([len(f) for f in faces]))
    m.CreateFaceVertexIndicesAttr(Vt.IntArray([i for f in faces for i in f]))
    stage.Save()
    sites = json.loads((SHARED / "bench" / "sites" / "a_house_1floor_gap6mm_bbox_100_seed1.json").read_text())
    apply(tmp_path / "scene.usda", tmp_path / "out.usda", only=["fracture"], layer_format="usda",
          settings={"fracture": {"method": "volume", "sitePoints": sites["points"], "minFragmentSize": 0.0}},
          processors={"fracture": FractureProcessor})
    layer = Sdf.Layer.FindOrOpen(str(tmp_path / "out_layers" / "fracture.usda"))
    xf = layer.GetPrimAtPath("/World/House/walls_fragments")
    areas = [a for c in xf.nameChildren for a in c.attributes["ruin:fragment:contactAreas"].default]
    assert len(xf.nameChildren) > 100 and len(areas) > 300
    assert min(areas) > 1e-13  # before: 60 pairs of 1e-19 to 6e-16 m^2; the smallest real one 2e-12


def test_polygon_overlaps_at_once_equal_the_per_pair_clip_bit_for_bit():
    from ruinkit_fracture import adjacency as ADJ

    rng = np.random.default_rng(11)
    xa, ya, ca, xb, yb, cb, want = [], [], [], [], [], [], []
    for k in range(300):
        polys = []
        for _ in range(2):
            n = int(rng.integers(3, 9))
            ang = np.sort(rng.uniform(0, 2 * np.pi, n))
            if rng.random() < 0.5:
                ang = ang[::-1]  # clockwise
            r = rng.uniform(0.2, 1.0)
            c = rng.uniform(-0.8, 0.8, 2) if k % 5 else np.zeros(2)
            polys.append(list(zip((c[0] + r * np.cos(ang)).tolist(), (c[1] + r * np.sin(ang)).tolist())))
        if k % 7 == 0:
            polys[1] = polys[0][::-1]  # the same face seen from the other side
        if k % 11 == 0:
            polys[1] = [(x + 5.0, y) for x, y in polys[1]]  # apart
        A, B = polys
        want.append(ADJ._clip_area(A, B))
        xa += [p[0] for p in A]; ya += [p[1] for p in A]; ca.append(len(A))
        xb += [p[0] for p in B]; yb += [p[1] for p in B]; cb.append(len(B))
    got = ADJ.clip_areas(xa, ya, ca, xb, yb, cb)
    assert got.tolist() == want
    assert sum(a > 0 for a in want) > 150 and sum(a == 0 for a in want) > 20


def test_two_triangle_patches_split_at_once_as_one_by_one():
    from ruinkit_fracture import shell

    rng = np.random.default_rng(3)
    tris, corner2 = [], []
    quads = [[(0, 0), (1, 0), (1, 1), (0, 1)], [(0, 0), (2, 0), (0.2, 0.2), (0, 2)],  # convex, dart
             [(0, 0), (1, 0), (1, 1), (0, 1)]]
    base = 0
    for q in range(60):
        P = np.array(quads[q % 3], float) * rng.uniform(0.5, 3) + rng.uniform(-5, 5, 2)
        a, b, c, d = base, base + 1, base + 2, base + 3
        kind = q % 5
        if kind == 0:
            T = [(a, b, c), (a, c, d)]      # shared diagonal a-c, consistent winding
        elif kind == 1:
            T = [(b, c, d), (b, d, a)]      # the other diagonal
        elif kind == 2:
            T = [(a, b, c), (c, a, d)]      # diagonal run the same way twice: no merge
        elif kind == 3:
            T = [(a, b, c), (a, d, b)]      # share only an edge of the outline... (a-b)
        else:
            T = [(a, b, c), (b, c, a)]      # the same triangle twice
        for t in T:
            tris.append(t)
            corner2.append([P[i - base].tolist() for i in t])
        base += 4
    tris = np.array(tris)
    corner2 = np.array(corner2)
    t = len(tris)
    order = np.arange(t)
    bounds = np.arange(0, t + 1, 2)
    got = shell._split_pairs(tris, corner2, order, bounds)
    tl, c2 = tris.tolist(), corner2.tolist()
    for k in range(t // 2):
        p = shell.Patch(np.array([2 * k, 2 * k + 1]), None, None, None, None, 0.0)
        shell._convex_split(tl, c2, p)
        if k in got:
            assert got[k] == (p.loops, p.loop_tris), k
    merged = sum(len(v[0]) == 1 for v in got.values())
    assert len(got) >= 48 and 5 < merged < len(got)


def test_edge_contacts_at_once_equal_the_pair_loop():
    from ruinkit_fracture import core

    rng = np.random.default_rng(8)
    wp = rng.normal(size=(40, 3))
    recs = []
    for _ in range(400):
        a, b = sorted(rng.choice(40, 2, replace=False).tolist())
        a, b = a % 12, b % 12 + 12  # few distinct edges: groups of 1 to many
        t0, t1 = sorted(rng.uniform(-0.2, 1.2, 2).tolist())
        whole = rng.random() < 0.5
        recs.append(((int(rng.integers(0, 2)), a, b), 0.0 if whole else t0, 1.0 if whole else t1,
                     int(rng.integers(0, 30)), -1.0 if whole else float(np.linalg.norm(wp[b] - wp[a]))))

    class F:
        def __init__(self):
            self.contacts = []

    want, got = [F() for _ in range(30)], [F() for _ in range(30)]
    # the pair loop the batched version replaced
    rs = sorted(recs, key=lambda r: (r[0], r[3], r[1]))
    by_key, pairs = {}, {}
    for r in rs:
        by_key.setdefault(r[0], []).append(r)
    for key in sorted(by_key):
        g = by_key[key]
        for x in range(len(g)):
            for y in range(x + 1, len(g)):
                a, b = g[x], g[y]
                if a[3] == b[3]:
                    continue
                length = a[4] if a[4] >= 0 else float(np.linalg.norm(wp[key[2]] - wp[key[1]]))
                over = (min(a[2], b[2]) - max(a[1], b[1])) * length
                if over > 1e-9:
                    k = (min(a[3], b[3]), max(a[3], b[3]))
                    pairs[k] = pairs.get(k, 0.0) + over * 0.1
    for (i, j), area in sorted(pairs.items()):
        want[i].contacts.append((j, area))
        want[j].contacts.append((i, area))
    core._edge_contacts(list(recs), got, 0.1, 1e-9, wp)
    for w, g in zip(want, got):
        assert [c[0] for c in g.contacts] == [c[0] for c in w.contacts]
        np.testing.assert_allclose([c[1] for c in g.contacts], [c[1] for c in w.contacts], rtol=1e-15, atol=0)
    assert sum(len(w.contacts) for w in want) > 100

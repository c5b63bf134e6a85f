"""Breakage by material: brick breaks along courses, concrete into chunky cells, timber into
planks, glass into radial shards; cut faces get their class's interior material, under the
building, with finite UVs (real fracture runs on real stages)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom, UsdShade

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fragment_faces import check_ruin  # noqa: E402
from test_fracture import BOX_FACES, add_mesh, box_points, fragments, mesh_arrays, new_stage, run  # noqa: E402

from ruinkit import materials  # noqa: E402
from ruinkit.errors import RuinkitError  # noqa: E402
from ruinkit_fracture import author, patterns  # noqa: E402

COURSE = 0.4  # the default courseHeight


def _part(stage, name, lo, hi, material=None, faces=BOX_FACES, points=None, **attrs):
    mesh = add_mesh(stage, f"/World/House/{name}", box_points(lo, hi) if points is None else points, faces, **attrs)
    if material:
        mat = UsdShade.Material.Define(stage, f"/World/Looks/{material}")
        UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(mat)
    return mesh


def _extents(frags):
    out = []
    for f in frags:
        P, _, _ = mesh_arrays(f)
        out.append((P.min(axis=0), P.max(axis=0)))
    return np.array(out)


def _volumes(frags):
    return np.array([f.GetAttribute("ruin:fragment:volume").Get() for f in frags])


def _interior_binding(frag):
    sub = frag.GetChild("interior")
    return str(UsdShade.MaterialBindingAPI(sub).GetDirectBinding().GetMaterialPath()) if sub else None


@pytest.fixture(scope="module")
def house(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("materials")
    stage = new_stage(tmp)
    _part(stage, "BrickWall", (0, 0, 0), (6, 0.3, 3), "Brick")
    _part(stage, "ConcreteWall", (0, 2, 0), (6, 2.3, 3), "Concrete")
    _part(stage, "PlainWall", (0, 4, 0), (6, 4.3, 3), "Foo")
    _part(stage, "TimberFloor", (0, 6, 0), (6, 10, 0.2), "Wood")
    _part(stage, "PlainFloor", (0, 11, 0), (6, 15, 0.2), None)
    _part(stage, "Pane", (7, 0, 1), (8.2, 0.01, 2.2), "Glass")
    # an override: a concrete-named part declared brick, on the part itself
    _part(stage, "ConcreteLooking", (0, 17, 0), (3, 17.3, 3), "Concrete")
    stage.GetPrimAtPath("/World/House/ConcreteLooking").CreateAttribute(
        materials.OVERRIDE, Sdf.ValueTypeNames.Token).Set("brick")
    out, _ = run(tmp, stage, {"method": "volume"})
    base = Usd.Stage.Open(str(tmp / "scene.usda"))
    return out, base


def test_material_classes_from_names_and_structural_classes():
    assert materials.surface_class("BrickDark") == "brick"
    assert materials.surface_class("PlasterOchre") == "plaster"
    assert materials.surface_class("RoofTiles") == "brick"
    assert materials.surface_class("WoodPainted") == "wood"
    assert materials.surface_class("WindowFrameWood") == "glass"  # glass words first, as in decay
    assert materials.surface_class("Asphalt") is None
    assert {materials.STRUCTURAL[s] for s in materials.SURFACES} == set(materials.MATERIALS)
    assert materials.material_class("PlasterOchre") == "masonry"
    assert patterns.for_material("plaster") == "courses" and patterns.for_material(None) == "uniform"


def test_brick_cells_are_bounded_by_course_planes_with_stepped_joints(house):
    out, _ = house
    frags = fragments(out, "/World/House/BrickWall")
    ext = _extents(frags)
    lo, hi = ext[:, 0], ext[:, 1]
    # every fragment lies in one course: bottom and top on course planes within 2 mm (or the wall's own
    # bottom and top, 3 m = 7.5 courses)
    for z in np.concatenate([lo[:, 2], hi[:, 2]]):
        on_plane = abs(z / COURSE - round(z / COURSE)) * COURSE < 2e-3
        assert on_plane or abs(z - 3.0) < 1e-4, z
    assert (hi[:, 2] - lo[:, 2] <= COURSE + 2e-3).all()
    courses = np.round(lo[:, 2] / COURSE).astype(int)
    assert len(set(courses.tolist())) == 8
    # the vertical joints of one course do not line up with those of the next: stepped cracks
    joints = {c: sorted(set(np.round(np.concatenate([lo[courses == c, 0], hi[courses == c, 0]]), 3).tolist())
                        - {0.0, 6.0}) for c in set(courses.tolist())}
    offset, total = 0, 0
    for c in range(7):
        a, b = np.array(joints[c]), np.array(joints[c + 1])
        if len(a) and len(b):
            offset += int((np.abs(a[:, None] - b[None]).min(axis=1) > 0.05).sum())
            total += len(a)
    assert total >= 14 and offset >= 0.7 * total
    # cells are long blocks of a course: longer along the wall than tall
    assert np.median(hi[:, 0] - lo[:, 0]) > 1.5 * COURSE
    assert _volumes(frags).sum() == pytest.approx(6 * 0.3 * 3, rel=1e-6)


def test_timber_cells_are_long_along_the_grain(house):
    out, _ = house
    def aspect(part):
        ext = _extents(fragments(out, part))
        d = ext[:, 1] - ext[:, 0]
        return np.median(d[:, 0] / d[:, 1])  # the floor's longest axis is x (6 m x 4 m)
    assert aspect("/World/House/TimberFloor") > 2.0 * aspect("/World/House/PlainFloor")
    assert _volumes(fragments(out, "/World/House/TimberFloor")).sum() == pytest.approx(6 * 4 * 0.2, rel=1e-6)


def test_concrete_cells_are_chunky_and_even(house):
    out, _ = house
    conc, plain = (_volumes(fragments(out, f"/World/House/{n}")) for n in ("ConcreteWall", "PlainWall"))
    assert np.median(conc) > 1.5 * np.median(plain)  # bigger blocks
    assert conc.std() / conc.mean() < plain.std() / plain.mean()  # more even (blue-noise sites)
    assert conc.sum() == pytest.approx(6 * 0.3 * 3, rel=1e-6)


def test_glass_breaks_into_thin_radial_shards(house):
    out, _ = house
    frags = fragments(out, "/World/House/Pane")
    assert len(frags) >= 10
    axes, mids = [], []
    for f in frags:
        P, counts, idx = mesh_arrays(f)
        # cut faces go through the pane: their normals lie in its plane (normal y)
        sub = f.GetChild("interior")
        N = np.asarray(UsdGeom.Mesh(f).GetNormalsAttr().Get())
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        for k in np.asarray(sub.GetAttribute("indices").Get()):
            assert abs(N[starts[k]][1]) < 1e-3
        Q = P[:, [0, 2]]
        c = Q - Q.mean(axis=0)
        _, s, vt = np.linalg.svd(c, full_matrices=False)
        axes.append((s[0] / max(s[1], 1e-9), vt[0]))
        mids.append(Q.mean(axis=0))
    assert np.median([a for a, _ in axes]) > 2.0  # thin, long shards
    # radial: the long axes of the shards point at one impact point (least-squares meeting point)
    A, b = np.zeros((2, 2)), np.zeros(2)
    for (_, d), m in zip(axes, mids):
        Pn = np.eye(2) - np.outer(d, d)
        A += Pn
        b += Pn @ m
    hit = np.linalg.solve(A, b)
    dist = [np.linalg.norm((np.eye(2) - np.outer(d, d)) @ (hit - m)) for (_, d), m in zip(axes, mids)]
    assert np.median(dist) < 0.1


def test_cut_faces_bound_to_their_class_material_under_the_building_with_finite_uvs(house):
    out, base = house
    expect = {"BrickWall": "Brick", "ConcreteWall": "Concrete", "PlainWall": "Default", "TimberFloor": "Wood",
              "Pane": "Glass", "ConcreteLooking": "Brick"}
    for part, cls in expect.items():
        frags = fragments(out, f"/World/House/{part}")
        for f in frags:
            path = _interior_binding(f)
            assert path is not None and path.endswith(f"/RuinMaterials/Interior_{cls}"), (part, path)
            building = path.rsplit("/RuinMaterials/", 1)[0]
            assert str(f.GetPath()).startswith(building + "/")  # the material lives under the building
            st = np.asarray(UsdGeom.PrimvarsAPI(f).GetPrimvar("st").Get(), float)
            assert np.isfinite(st).all() and len(st) == len(UsdGeom.Mesh(f).GetFaceVertexIndicesAttr().Get())
        mat = UsdShade.Material(out.GetPrimAtPath(path))
        shader = UsdShade.Shader(out.GetPrimAtPath(path + "/PreviewSurface"))
        colour = tuple(shader.GetInput("diffuseColor").Get())
        assert colour == pytest.approx(author.INTERIOR_COLORS.get(cls.lower(), (0.56, 0.54, 0.51)), abs=1e-6)
        assert mat.GetSurfaceOutput().HasConnectedSource()
    assert not out.GetPrimAtPath("/World/RuinMaterials/FractureInterior")
    # the override made the concrete-named part break along courses
    ext = _extents(fragments(out, "/World/House/ConcreteLooking"))
    assert (ext[:, 1, 2] - ext[:, 0, 2] <= COURSE + 1e-3).all()
    # every face: normal agrees with its winding, exterior UVs are the source's (tests/fragment_faces.py)
    report = check_ruin(out, base)
    assert report.bad_normal_faces == 0 and report.bad_uv_faces == 0 and report.inside_out == 0, str(report)


def test_open_brick_facade_breaks_along_courses_too(tmp_path):
    stage = new_stage(tmp_path)
    quad = np.array([[0, 0, 0], [5, 0, 0], [5, 0, 2.8], [0, 0, 2.8]], float)
    _part(stage, "Facade", None, None, "BrickRed", faces=[[0, 1, 2, 3]], points=quad)
    out, _ = run(tmp_path, stage, {"method": "shell"})
    frags = fragments(out, "/World/House/Facade")
    assert len(frags) >= 10
    for f in frags:
        P, counts, idx = mesh_arrays(f)
        outer = P[np.abs(P[:, 1]) < 1e-6]  # the face on the source surface
        for z in (outer[:, 2].min(), outer[:, 2].max()):
            assert abs(z / COURSE - round(z / COURSE)) * COURSE < 2e-3 or abs(z - 2.8) < 1e-4
    assert all(_interior_binding(f).endswith("/Interior_Brick") for f in frags)


def test_bad_material_override_is_a_clear_error(tmp_path):
    stage = new_stage(tmp_path)
    _part(stage, "Wall", (0, 0, 0), (3, 0.3, 3), "Brick")
    stage.GetPrimAtPath("/World/House/Wall").CreateAttribute(
        materials.OVERRIDE, Sdf.ValueTypeNames.Token).Set("cheese")
    with pytest.raises(RuinkitError, match="ruin:destructible:material"):
        run(tmp_path, stage, {"method": "volume"})

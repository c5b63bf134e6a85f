"""Discovery on a corpus of real-kit scene structures (tests/discovery_corpus.py): buildings,
ground, part roles, instancing, refusals and warnings, each checked against what the scene holds;
the Quaternius roles scored against a hand-labelled truth; and full applies that fracture every
building of a sample of the scenes."""

from __future__ import annotations

import json

import numpy as np
import pytest

import ruinkit  # noqa: F401
from pxr import Usd, UsdGeom

from discovery_corpus import KENNEY_SRC, QUAT_SRC, build_corpus
from ruinkit.discovery.split import discover_split, stage_over
from ruinkit.scene import discover

pytestmark = pytest.mark.skipif(not (KENNEY_SRC.is_dir() and QUAT_SRC.is_dir()),
                                reason="../shared/assets (Kenney and Quaternius kits) absent")


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    folder = tmp_path_factory.mktemp("corpus")
    return {c.name: c for c in build_corpus(folder)}


@pytest.fixture(scope="module")
def found(corpus):
    return {name: (Usd.Stage.Open(str(c.path)), None) for name, c in corpus.items()}


def _info(corpus, name, include=(), exclude=()):
    """Discovery as ``ruinkit apply`` runs it: with the discovery layer (merged blocks split,
    ruined instances of a PointInstancer expanded) when the scene asks for one."""
    stage = stage_over(corpus[name].path)
    info, _ = discover_split(stage, include, exclude)
    return stage, info


def test_corpus_has_thirty_structures(corpus):
    assert len(corpus) >= 30, sorted(corpus)


CASES = ["k_root_named_ground", "k_world_sm_names", "k_nested_mesh_names", "k_ground_group_holds_buildings",
         "k_payloads", "k_instanceable", "k_zup", "k_cm_zup", "k_cm_nokind", "k_wrong_kind", "k_other_languages",
         "k_misleading_names", "k_tiles_trees", "k_bare_meshes", "k_merged_block", "k_point_instancer",
         "k_point_instancer_zup", "k_instanced_blocks", "qf_merged_block_subsets", "k_sample_wrapped", "qf_farm", "qf_farm_anonymous", "qf_farm_zup_cm",
         "qf_farm_wrong_kind", "qf_farm_instanced_payload", "qp_town_root_ground", "qp_nested_generic",
         "qp_instanced_zup", "qp_payload_cm", "qp_merged_row", "qp_bare_zup_cm", "mixed_kits",
         "town_ground_root", "town_no_schema", "town_yup_cm", "only_ground_and_trees", "tiny_unscaled_house",
         "terrain_with_pit"]


def test_every_case_is_listed(corpus):
    assert sorted(CASES) == sorted(corpus)


@pytest.mark.parametrize("name", CASES)
def test_discovery_finds_what_the_scene_holds(corpus, name):
    case = corpus[name]
    stage, info = _info(corpus, name)
    assert {b.path for b in info.buildings} == case.buildings, "\n".join(info.summary_lines(why=True))
    if case.ground is not None:
        assert set(info.ground) == case.ground, "\n".join(info.summary_lines(why=True))
    if case.trees is not None:
        assert set(info.trees) == case.trees
    parts = {p.path: p for b in info.buildings for p in b.parts}
    for path, role in case.roles.items():
        assert path in parts, f"{path} is not a part: " + ", ".join(sorted(parts))
        assert parts[path].role == role, (path, parts[path].role, parts[path].why)
    for path in case.truth:
        assert path in parts, f"{path} (labelled) is not a part"
    # every mesh of a building is one of its parts; no building holds another
    for b in info.buildings:
        meshes = [str(p.GetPath()) for p in Usd.PrimRange(stage.GetPrimAtPath(b.path), Usd.TraverseInstanceProxies())
                  if p.IsA(UsdGeom.Mesh)]
        assert sorted(meshes) == sorted(p.path for p in b.parts), b.path
        assert all(p.why for p in b.parts) and b.why
    paths = sorted(b.path for b in info.buildings)
    assert not any(q.startswith(p + "/") for p in paths for q in paths)
    # ground never holds a building; containers are not swallowed
    for g in info.ground:
        assert not any(b.startswith(g + "/") or g.startswith(b + "/") for b in paths), g
    assert {b.path: b.merged for b in info.buildings if b.merged} == case.merged
    assert {b.path for b in info.buildings if b.instance} == case.instanced
    if case.instanced:
        assert any("de-instances" in n for n in info.notes)
    assert {p for p, _ in info.skipped} >= case.skipped
    said = [n for n in info.notes if "discovery layer" in n]
    assert {n.split(":", 1)[0] for n in said} == case.split, said  # each split said, with the layer
    assert not info.splits  # nothing left to split
    for w in case.warns:
        assert any(w in text for text in info.warnings), (w, info.warnings)
    if case.quiet:
        unexpected = [t for t in info.warnings if not any(w in t for w in case.warns)]
        assert not unexpected, unexpected


def test_quaternius_roles_match_the_hand_labelled_truth_by_area(corpus, capsys):
    from ruinkit.discovery.geometry import MeshReader

    right = total = 0.0
    farm_right = farm_total = anon_right = anon_total = 0.0
    wrong = []
    for name, case in sorted(corpus.items()):
        if not case.truth:
            continue
        stage, info = _info(corpus, name)
        reader = MeshReader(info.up_index)
        parts = {p.path: p for b in info.buildings for p in b.parts}
        for path, role in case.truth.items():
            md = reader.read(stage.GetPrimAtPath(path))
            area = md.geom.area * info.meters_per_unit ** 2
            ok = parts[path].role == role
            right += area * ok
            total += area
            if "/Farm" in path or name.startswith("qf") or "Barn_" in path:
                farm_right += area * ok
                farm_total += area
            if "/Object_" in path:  # anonymised farm buildings: names say nothing, materials and shape do
                anon_right += area * ok
                anon_total += area
            if not ok:
                wrong.append((name, path, role, parts[path].role))
    with capsys.disabled():
        print(f"\nQuaternius roles by area: {right / total:.1%} of {total:.0f} m2 "
              f"(multi-part farm buildings: {farm_right / farm_total:.1%}; those with names that say "
              f"nothing: {anon_right / anon_total:.1%}); {len(wrong)} parts differ:")
        for w in wrong:
            print("   ", *w)
    assert right / total >= 0.9, wrong
    assert farm_right / farm_total >= 0.9, wrong
    assert anon_right / anon_total >= 0.9, wrong


# ---------------------------------------------------------------------------------------------
# Full applies: every building found is fractured
# ---------------------------------------------------------------------------------------------

APPLY_CASES = ["k_root_named_ground", "k_instanceable", "qf_farm_anonymous", "k_merged_block", "qp_payload_cm",
               "k_point_instancer", "qf_merged_block_subsets"]


def _fractured(stage, part_path: str) -> bool:
    xf = stage.GetPrimAtPath(part_path + "_fragments")
    return bool(xf) and any(c.IsA(UsdGeom.Mesh) for c in xf.GetChildren())


@pytest.mark.parametrize("name", APPLY_CASES)
def test_apply_fractures_every_building(corpus, name, tmp_path, capsys):
    """``ruinkit apply --only fracture`` (few, large fragments: CI has two cores) on scenes
    discovery used to get wrong: each part of each building found gets fragments."""
    from ruinkit.cli import main

    case = corpus[name]
    out = tmp_path / "ruin.usda"
    code = main(["apply", str(case.path), "-o", str(out), "--only", "fracture",
                 "--set", "fracture.fragmentSize=4", "--set", "fracture.maxFragments=6"])
    err = capsys.readouterr().err
    assert code == 0, err
    stage = Usd.Stage.Open(str(out))
    _, info = _info(corpus, name)
    assert {b.path for b in info.buildings} == case.buildings
    for b in info.buildings:
        broken = [p.path for p in b.parts if _fractured(stage, p.path)]
        assert broken == [p.path for p in b.parts], (b.path, len(broken), len(b.parts))
    if case.instanced:
        assert "de-instances" in err  # said so
        for b in info.buildings:
            assert not stage.GetPrimAtPath(b.instance).IsInstance()
    for w in case.warns:
        assert w in err
    record = json.loads((tmp_path / "ruin.run.json").read_text())
    if case.split:  # said on the console and in the run record; the discovery layer just above the base
        assert "discovery layer" in err
        assert {n.split(":", 1)[0] for n in record["notes"] if "discovery layer" in n} == case.split
        assert record["steps"][0]["processor"] == "discovery"
        assert stage.GetRootLayer().subLayerPaths[-2] == "ruin_layers/discovery.usdc"
        for path in case.split:  # the base's prim is switched off or masked, in the ruin only
            prim = stage.GetPrimAtPath(path)
            assert not prim.IsActive() if prim.IsA(UsdGeom.Mesh) else \
                not any(UsdGeom.PointInstancer(prim).ComputeMaskAtTime(0))
    else:
        assert "discovery" not in [s["processor"] for s in record["steps"]]


def test_a_ruin_of_one_instance_leaves_the_others_instanced(corpus, tmp_path):
    case = corpus["k_instanceable"]
    out = tmp_path / "ruin.usda"
    ruinkit.apply(case.path, out, only=["fracture"], include=["/Map/Houses/Building_00"],
                  settings={"fracture": {"fragmentSize": 4.0, "maxFragments": 6}})
    stage = Usd.Stage.Open(str(out))
    assert not stage.GetPrimAtPath("/Map/Houses/Building_00").IsInstance()
    assert _fractured(stage, "/Map/Houses/Building_00/building_small_a")
    for other in ("/Map/Houses/Building_01", "/Map/Houses/Building_03"):  # same prototype, untouched
        assert stage.GetPrimAtPath(other).IsInstance()


def _world_triangles(stage, mesh_paths, up):
    """(area, centroid) of every fan triangle of the meshes, in world space, sorted."""
    from ruinkit.discovery.geometry import MeshReader

    reader = MeshReader(up)
    rows = []
    for path in mesh_paths:
        md = reader.read(stage.GetPrimAtPath(path))
        t = md.points[md.tris]
        area = 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
        rows.append(np.column_stack([area, t.mean(axis=1)]))
    rows = np.concatenate(rows)
    return rows[np.lexsort(rows.T[::-1])]


def test_a_merged_block_is_split_with_its_materials_uvs_and_normals(corpus):
    """One Mesh per building cluster and material subset, in the discovery layer: the same
    triangles in world space, every corner's UV and normal carried, each part bound to its
    subset's material; muting the layer gives the merged mesh back."""
    from pxr import UsdShade

    case = corpus["qf_merged_block_subsets"]
    base = Usd.Stage.Open(str(case.path))
    stage, info = _info(corpus, "qf_merged_block_subsets")
    parts = [p.path for b in info.buildings for p in b.parts]
    rest = [str(p.GetPath()) for p in Usd.PrimRange(stage.GetPrimAtPath("/Farm/Block_split/Rest"))
            if p.IsA(UsdGeom.Mesh)] if stage.GetPrimAtPath("/Farm/Block_split/Rest") else []
    before = _world_triangles(base, ["/Farm/Block"], info.up_index)
    after = _world_triangles(stage, parts + rest, info.up_index)
    assert before.shape == after.shape
    np.testing.assert_allclose(after, before, rtol=1e-6, atol=1e-4)  # float32 points, cm
    src = UsdGeom.Mesh(base.GetPrimAtPath("/Farm/Block"))
    src_pts = np.asarray(src.GetPointsAttr().Get())
    src_idx = np.asarray(src.GetFaceVertexIndicesAttr().Get())
    src_st = np.asarray(UsdGeom.PrimvarsAPI(src).GetPrimvar("st").Get())
    src_n = np.asarray(src.GetNormalsAttr().Get())
    src_counts = np.asarray(src.GetFaceVertexCountsAttr().Get())
    seen_faces = []
    looks = {}
    for path in parts:
        m = UsdGeom.Mesh(stage.GetPrimAtPath(path))
        idx = np.asarray(m.GetFaceVertexIndicesAttr().Get())
        pv = UsdGeom.PrimvarsAPI(m)
        st = pv.GetPrimvar("st")
        assert st.GetInterpolation() == UsdGeom.Tokens.faceVarying and m.GetNormalsInterpolation() == "faceVarying"
        corner = np.asarray(pv.GetPrimvar("cornerId").Get())  # each corner is the merged mesh's corner ...
        face = np.asarray(pv.GetPrimvar("faceId").Get())  # ... and each face its face (uniform)
        assert pv.GetPrimvar("faceId").GetInterpolation() == UsdGeom.Tokens.uniform
        assert len(corner) == len(idx) and len(face) == len(m.GetFaceVertexCountsAttr().Get())
        np.testing.assert_array_equal(np.asarray(m.GetFaceVertexCountsAttr().Get()), src_counts[face])
        np.testing.assert_allclose(np.asarray(m.GetPointsAttr().Get())[idx], src_pts[src_idx[corner]])
        np.testing.assert_allclose(np.asarray(st.Get()), src_st[corner])
        np.testing.assert_allclose(np.asarray(m.GetNormalsAttr().Get()), src_n[corner])
        seen_faces.append(face)
        mat, _ = UsdShade.MaterialBindingAPI(m.GetPrim()).ComputeBoundMaterial()
        assert mat and mat.GetPath().name == path.rsplit("/", 1)[1]
        looks[path] = str(mat.GetPath())
    assert all(v.startswith("/Farm/Looks/") for v in looks.values())
    seen = np.concatenate(seen_faces)
    assert len(np.unique(seen)) == len(seen)  # no face twice
    # the base is untouched; muting the discovery layer gives the scene back as it was
    assert base.GetPrimAtPath("/Farm/Block").IsActive() and not stage.GetPrimAtPath("/Farm/Block").IsActive()
    layer = next(lyr for lyr in stage.GetLayerStack() if "discovery" in lyr.identifier)
    stage.MuteLayer(layer.identifier)
    assert stage.GetPrimAtPath("/Farm/Block").IsActive() and not stage.GetPrimAtPath("/Farm/Block_split")


def test_point_instancer_instances_are_expanded_one_by_one(corpus):
    """Each instance to ruin becomes a prim referencing its prototype where the instancer put
    it, masked in the instancer; --exclude and --include keep the others instanced."""
    case = corpus["k_point_instancer_zup"]
    base = Usd.Stage.Open(str(case.path))
    pi = UsdGeom.PointInstancer(base.GetPrimAtPath("/World/Houses"))
    xf = pi.ComputeInstanceTransformsAtTime(0, 0)
    bbox = UsdGeom.BBoxCache(Usd.TimeCode.Default(), ["default", "render"])
    stage, info = _info(corpus, "k_point_instancer_zup", exclude=["/World/Houses_instances/House_B_12"])
    assert {b.path for b in info.buildings} == case.buildings - {"/World/Houses_instances/House_B_12"}
    assert not stage.GetPrimAtPath("/World/Houses_instances/House_B_12")
    mask = UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Houses")).ComputeMaskAtTime(0)
    assert list(mask) == [False, False, True, False]  # id 12 (the third) still drawn by the instancer
    assert any("3 instance(s)" in n and "1 left instanced" in n for n in info.notes), info.notes
    proto = {10: "House_A", 11: "House_B", 13: "House_A"}
    for k, iid in enumerate((10, 11, 12, 13)):
        if iid not in proto:
            continue
        prim = stage.GetPrimAtPath(f"/World/Houses_instances/{proto[iid]}_{iid}")
        world = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
        np.testing.assert_allclose(np.array(world), np.array(xf[k]), atol=1e-9)  # placed as the instancer did
        b = bbox.ComputeWorldBound(prim).ComputeAlignedRange()
        assert b.GetMin()[2] >= -1e-6 and b.GetSize()[2] > 2.0
    only, info = _info(corpus, "k_point_instancer_zup", include=["/World/Houses_instances/House_A_10"])
    assert [b.path for b in info.buildings] == ["/World/Houses_instances/House_A_10"]
    assert list(UsdGeom.PointInstancer(only.GetPrimAtPath("/World/Houses")).ComputeMaskAtTime(0)) == \
        [False, True, True, True]


def test_include_picks_one_building_of_a_merged_block(corpus):
    _, info = _info(corpus, "k_merged_block", include=["/City/Block_Merged_001_split/Building_01"])
    assert [b.path for b in info.buildings] == ["/City/Block_Merged_001_split/Building_01"]
    _, info = _info(corpus, "k_merged_block", exclude=["/City/Block_Merged_001"])
    assert info.buildings == [] and "/City/Block_Merged_001" in info.props  # left whole, unsplit


def test_a_merged_block_falls_through_collapse(corpus, tmp_path):
    """fracture and collapse on the split buildings of a merged block: each building's
    fragments get their own motion (cheap settings: large fragments, a short timeline)."""
    from ruinkit.timeline import Timeline

    case = corpus["k_merged_block"]
    out = tmp_path / "ruin.usda"
    res = ruinkit.apply(case.path, out, only=["fracture", "collapse"], seed=2, timeline=Timeline(20.0, 4.0, 12.0),
                        settings={"fracture": {"fragmentSize": 4.0, "maxFragments": 6}, "collapse": {"onset": 1.0}})
    assert [s.processor for s in res.steps] == ["discovery", "fracture", "collapse"]
    stage = Usd.Stage.Open(str(out))
    moved = set()
    for b in res.scene.buildings:
        for prim in Usd.PrimRange(stage.GetPrimAtPath(b.path)):
            if prim.IsA(UsdGeom.Xformable) and "_fragments/" in str(prim.GetPath()):
                if any(a.GetNumTimeSamples() > 1 for a in UsdGeom.Xformable(prim).GetOrderedXformOps()
                       for a in [a.GetAttr()]):
                    moved.add(b.path)
                    break
    assert moved == {b.path for b in res.scene.buildings}, moved


# ---------------------------------------------------------------------------------------------
# What the user sees: --dry-run reasons, warnings with candidates, --include as the fix
# ---------------------------------------------------------------------------------------------


def test_dry_run_shows_why_each_prim_got_its_role(corpus, capsys):
    from ruinkit.cli import main

    assert main(["apply", str(corpus["qf_farm_anonymous"].path), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "building /Scene/Mesh_000: 14 part(s)" in out
    assert "door    small /Scene/Mesh_000/Object_1/Mesh_0  <- thin vertical panels at the base" in out
    assert "roof    large /Scene/Mesh_000/Object_0/Mesh_3  <- material 'RoofBlack'" in out
    assert "ground /Scene/Mesh_999  <- lies like the ground" in out


def test_dry_run_says_what_the_discovery_layer_would_change(corpus, capsys):
    from ruinkit.cli import main

    assert main(["apply", str(corpus["k_point_instancer_zup"].path), "--dry-run",
                 "--exclude", "/World/Houses_instances/House_A_13"]) == 0
    cap = capsys.readouterr()
    assert "discovery: /World/Houses: 3 instance(s) of building prototypes de-instanced" in cap.out
    assert "1 left instanced" in cap.out and cap.err.count("de-instanced") == 1  # said once
    assert "building /World/Houses_instances/House_B_12" in cap.out
    assert "House_A_13" not in cap.out.split("would run:")[0]


def test_a_doubtful_scene_warns_with_candidates_and_include_fixes_it(corpus, tmp_path, capsys):
    from ruinkit.cli import main

    scene = str(corpus["tiny_unscaled_house"].path)
    assert main(["apply", scene, "--dry-run"]) == 0
    err = capsys.readouterr().err
    assert "warning: found no building among 2 mesh(es); likely candidates: /World/Thing_1" in err
    assert "--include" in err and "ruin:role" in err
    assert main(["apply", scene, "--dry-run", "--include", "/World/Thing_1"]) == 0
    cap = capsys.readouterr()
    assert "building /World/Thing_1: 1 part(s)" in cap.out and "--include names it" in cap.out
    assert "warning" not in cap.err


def test_roles_from_material_names_in_other_languages_and_opacity(ruin_stage):
    from pxr import Gf, Sdf, UsdShade

    s = ruin_stage

    def box(path, lo, hi, material=None, opacity=None):
        m = UsdGeom.Mesh.Define(s, path)
        (x0, y0, z0), (x1, y1, z1) = lo, hi
        m.CreatePointsAttr([(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0),
                            (x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)])
        m.CreateFaceVertexCountsAttr([4] * 6)
        m.CreateFaceVertexIndicesAttr([0, 3, 2, 1, 4, 5, 6, 7, 0, 1, 5, 4, 1, 2, 6, 5, 2, 3, 7, 6, 3, 0, 4, 7])
        if material:
            mat = UsdShade.Material.Define(s, f"/World/Looks/{material}")
            sh = UsdShade.Shader.Define(s, f"/World/Looks/{material}/S")
            sh.CreateIdAttr("UsdPreviewSurface")
            if opacity is not None:
                sh.CreateInput("opacity", Sdf.ValueTypeNames.Float).Set(opacity)
            mat.CreateSurfaceOutput().ConnectToSource(sh.ConnectableAPI(), "surface")
            UsdShade.MaterialBindingAPI.Apply(m.GetPrim()).Bind(mat)

    UsdGeom.Xform.Define(s, "/World/Obj_1")
    box("/World/Obj_1/M0", (0, 0, 0), (8, 0.3, 6))
    box("/World/Obj_1/M1", (0, 5.7, 0), (8, 6, 6))
    box("/World/Obj_1/M2", (0, 0.3, 0), (0.3, 5.7, 6))
    box("/World/Obj_1/M3", (7.7, 0.3, 0), (8, 5.7, 6))
    box("/World/Obj_1/M4", (-0.3, -0.3, 6), (8.3, 6.3, 6.4), material="Dachziegel_rot")  # no roof word: geometry
    box("/World/Obj_1/M5", (1, -0.1, 3.5), (2, 0.0, 4.5), material="Verre_Fenetre")
    box("/World/Obj_1/M6", (5, -0.1, 3.5), (6, 0.0, 4.5), material="Mat_07", opacity=0.3)
    box("/World/Obj_1/M7", (3.5, -0.1, 0), (4.5, 0.0, 2.1), material="Holz")
    box("/World/Obj_1/M8", (2, 0.3, 2.9), (6, 5.7, 3.1))
    box("/World/Ground_Mesh", (-30, -30, -0.1), (30, 30, 0))
    info = discover(s)
    assert [b.path for b in info.buildings] == ["/World/Obj_1"]
    roles = {p.path.rsplit("/", 1)[1]: (p.role, p.why) for p in info.buildings[0].parts}
    assert roles["M4"][0] == "roof"
    assert roles["M5"] == ("window", "material 'Verre_Fenetre'")
    assert roles["M6"][0] == "glass" and "transparent" in roles["M6"][1]
    assert roles["M7"][0] == "door" and roles["M8"][0] == "floor"
    assert all(roles[f"M{i}"][0] == "wall" for i in range(4))
    assert info.ground == ["/World/Ground_Mesh"]


def test_broken_meshes_count_as_no_geometry_and_do_not_stop_discovery(ruin_stage):
    s = ruin_stage
    UsdGeom.Xform.Define(s, "/World/House_1")
    m = UsdGeom.Mesh.Define(s, "/World/House_1/Bad_Indices")
    m.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (1, 1, 0)])
    m.CreateFaceVertexCountsAttr([3])
    m.CreateFaceVertexIndicesAttr([0, 1, 7])
    n = UsdGeom.Mesh.Define(s, "/World/House_1/NaN_Points")
    n.CreatePointsAttr([(0, 0, float("nan")), (1, 0, 0), (1, 1, 0)])
    n.CreateFaceVertexCountsAttr([3])
    n.CreateFaceVertexIndicesAttr([0, 1, 2])
    e = UsdGeom.Mesh.Define(s, "/World/House_1/Empty")
    g = UsdGeom.Mesh.Define(s, "/World/Ground")
    g.CreatePointsAttr([(-20, -20, 0), (20, -20, 0), (20, 20, 0), (-20, 20, 0)])
    g.CreateFaceVertexCountsAttr([4])
    g.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    info = discover(s)
    assert info.ground == ["/World/Ground"]
    assert info.buildings == []  # no readable geometry: not a building, and said so
    assert any("found no building" in w for w in info.warnings)
    del e

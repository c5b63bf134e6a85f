"""Another USD implementation plays the ruin: Blender 5.0 (``bpy`` as a Python module, in its own
venv, GPL-3, a test tool only) imports it with ``bpy.ops.wm.usd_import``; at several years its
fragment world matrices, ivy points and radii (widths / 2), leaf instance matrices and moss
primvars match what usd-core reads, to 1e-5.

Set up with ``make interop`` (creates ``.venv-blender`` and runs this file). Skipped cleanly when
that venv is absent. ``RUINKIT_BLENDER_PYTHON`` may point at another Python with bpy 5.0.
The sample town test runs only with ``RUINKIT_INTEROP_RUIN`` set (``make interop`` sets it to
``out/town.ruin.usda`` when ``make demo`` has made it): it takes minutes.
"""

from __future__ import annotations

import json
import os
import subprocess
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from ruinkit.preview import sample_scenes

REPO = Path(__file__).resolve().parents[1]
HELPER = Path(__file__).resolve().parent / "interop" / "blender_dump.py"
TOL = 1e-5

pytestmark = pytest.mark.interop


def _blender_python() -> Path:
    env = os.environ.get("RUINKIT_BLENDER_PYTHON")
    path = Path(env) if env else REPO / ".venv-blender" / "bin" / "python"
    if not path.exists():
        pytest.skip(f"no Blender venv at {path} (run `make interop` to create it)")
    probe = subprocess.run([str(path), "-c", "import bpy; print(bpy.app.version_string)"],
                           capture_output=True, text=True, timeout=120)
    if probe.returncode != 0:
        pytest.skip(f"{path} cannot import bpy: {probe.stderr.strip().splitlines()[-1:]}")
    if not probe.stdout.strip().startswith("5."):
        pytest.skip(f"Blender {probe.stdout.strip()} found; this test is written for 5.0")
    return path


def _dump(ruin: Path, frames, tmp_path: Path) -> dict:
    python = _blender_python()
    out = tmp_path / "blender.json"
    proc = subprocess.run([str(python), str(HELPER), str(ruin), str(out), *[repr(float(f)) for f in frames]],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out.read_text())


def _usd_chain(prim) -> str:
    """The parent chain of names Blender gives an object: it stops at typeless or non-Xformable prims."""
    from pxr import UsdGeom

    names = [prim.GetName()]
    q = prim.GetParent()
    while q and not q.IsPseudoRoot() and q.GetTypeName() and q.IsA(UsdGeom.Xformable):
        names.insert(0, q.GetName())
        q = q.GetParent()
    return "/".join(names)


def _match(dump: dict, prims) -> tuple[dict, dict]:
    """(Blender name -> prim) for unique matches, and {chain: ([blender names], [prims])} for the rest."""
    by_chain = defaultdict(list)
    for p in prims:
        by_chain[_usd_chain(p)].append(p)
    by_path = {str(p.GetPath()): p for p in prims}
    unique, groups = {}, defaultdict(lambda: ([], []))
    for name, meta in dump["objects"].items():
        if meta["usd_path"] and meta["usd_path"] in by_path:
            unique[name] = by_path[meta["usd_path"]]
    taken = {str(p.GetPath()) for p in unique.values()}
    for name, meta in dump["objects"].items():
        if name in unique:
            continue
        cands = [p for p in by_chain.get(meta["chain"], []) if str(p.GetPath()) not in taken]
        if len(cands) == 1:
            unique[name] = cands[0]
        elif cands:
            groups[meta["chain"]][0].append(name)
    for chain, (names, _) in groups.items():
        groups[chain][1].extend(p for p in by_chain[chain] if str(p.GetPath()) not in taken)
    return unique, dict(groups)


def _world(prim, tc) -> np.ndarray:
    """usd-core's world matrix in Blender's column-vector convention."""
    from pxr import Usd, UsdGeom

    return np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode(tc))).T


def _same_set(got: np.ndarray, want: np.ndarray) -> bool:
    """Rows equal to TOL in the same order, or (Blender may order instances otherwise) each
    row of ``got`` matches a distinct row of ``want``."""
    if np.allclose(got, want, atol=TOL):
        return True
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(want).query(got)
    return len(set(idx.tolist())) == len(got) and bool(np.all(np.abs(got - want[idx]) <= TOL))


def _check_sizes(stage) -> None:
    """Blender validates no array sizes: usd-core checks them first."""
    from pxr import UsdGeom

    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.BasisCurves):
            c = UsdGeom.BasisCurves(prim)
            for t in c.GetPointsAttr().GetTimeSamples() or [0.0]:
                n = len(c.GetPointsAttr().Get(t))
                assert sum(c.GetCurveVertexCountsAttr().Get(t)) == n, prim.GetPath()
                w = c.GetWidthsAttr().Get(t)
                assert w is None or len(w) in (1, n, len(c.GetCurveVertexCountsAttr().Get(t))), prim.GetPath()
        elif prim.IsA(UsdGeom.PointInstancer):
            i = UsdGeom.PointInstancer(prim)
            n = len(i.GetProtoIndicesAttr().Get() or [])
            for attr in (i.GetPositionsAttr(), i.GetOrientationsAttr(), i.GetScalesAttr()):
                for t in attr.GetTimeSamples() or [None]:
                    v = attr.Get(t) if t is not None else attr.Get()
                    assert v is None or len(v) == n, attr.GetPath()


def compare(ruin: Path, years, tmp_path: Path) -> dict:
    """Compare Blender's reading of ``ruin`` with usd-core's at ``years``; returns counts."""
    from pxr import Usd, UsdGeom

    from ruinkit import tokens
    from ruinkit.preview.frames import open_ruin, timeline_of

    stage = open_ruin(ruin)
    _check_sizes(stage)
    tl = timeline_of(stage)
    tcs = [float(tl.timecode(y)) for y in years]
    dump = _dump(ruin, tcs, tmp_path)
    drawn = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh) or p.IsA(UsdGeom.BasisCurves) or p.IsA(UsdGeom.PointInstancer)]
    unique, groups = _match(dump, drawn)
    frags = {str(p.GetPath()) for p in stage.Traverse() if p.HasAPI(tokens.FRAGMENT_API)}
    counts = defaultdict(int)
    for tc in tcs:
        frame = dump["frames"][repr(tc)]
        # fragment (and every other object's) world matrices
        for name, prim in unique.items():
            got = np.array(frame["matrices"][name])
            want = _world(prim, tc)
            if prim.IsA(UsdGeom.PointInstancer) or "Prototypes" in str(prim.GetPath()):
                continue
            assert np.allclose(got, want, atol=TOL), (str(prim.GetPath()), tc, got, want)
            counts["fragment matrices" if str(prim.GetPath()) in frags else "other matrices"] += 1
        for chain, (names, prims) in groups.items():
            prims = [p for p in prims if "Prototypes" not in str(p.GetPath())]
            if len(names) != len(prims):
                continue
            got = np.array([frame["matrices"][n] for n in names]).reshape(-1, 16)
            want = np.array([_world(p, tc) for p in prims]).reshape(-1, 16)
            assert _same_set(got, want), (chain, tc)
            counts["fragment matrices"] += sum(str(p.GetPath()) in frags for p in prims)
        # ivy stems: points (object space) and radii = widths / 2
        for name, data in frame["curves"].items():
            curves = UsdGeom.BasisCurves(unique[name])
            pts = np.array(curves.GetPointsAttr().Get(Usd.TimeCode(tc)), float)
            widths = np.array(curves.GetWidthsAttr().Get(Usd.TimeCode(tc)) or [], float)
            assert np.allclose(np.array(data["points"]), pts, atol=TOL), (name, tc)
            assert data["counts"] == list(curves.GetCurveVertexCountsAttr().Get(Usd.TimeCode(tc)))
            if len(widths) == len(pts):
                assert np.allclose(np.array(data["radius"]), widths / 2, atol=TOL), (name, tc)
                counts["curve radii"] += len(widths)
            counts["curve points"] += len(pts)
        # leaves: the point instancer's instance matrices in world space
        for name, mats in frame["instances"].items():
            prim = unique.get(name)
            if prim is None or not prim.IsA(UsdGeom.PointInstancer):
                continue
            inst = UsdGeom.PointInstancer(prim)
            xf = np.array(inst.ComputeInstanceTransformsAtTime(Usd.TimeCode(tc), Usd.TimeCode(tc)), float).reshape(-1, 4, 4)
            world = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode(tc)))
            protos = inst.GetPrototypesRel().GetForwardedTargets()
            idx = np.array(inst.GetProtoIndicesAttr().Get(Usd.TimeCode(tc)))
            cache = UsdGeom.XformCache(Usd.TimeCode(tc))
            want = []
            for k, m in enumerate(xf):
                proto = stage.GetPrimAtPath(protos[idx[k]])
                meshes = [q for q in Usd.PrimRange(proto) if q.IsA(UsdGeom.Mesh)]
                for q in meshes:  # Blender instances the prototype's mesh objects
                    rel = np.array(cache.ComputeRelativeTransform(q, proto)[0]) if q != proto else np.eye(4)
                    want.append((rel @ m @ world).T)
            got = np.array(mats).reshape(-1, 16)
            want = np.array(want).reshape(-1, 16)
            assert len(got) == len(want), (name, tc, len(got), len(want))
            assert _same_set(got, want), (name, tc)
            counts["leaf instances"] += len(got)
        # moss primvars
        for name, data in frame["moss"].items():
            prim = unique.get(name)
            if prim is None:  # a name Blender made unique (frag_0000.010): not matched to one prim
                continue
            pv = UsdGeom.PrimvarsAPI(prim).GetPrimvar(data["name"])
            want = np.array(pv.ComputeFlattened(Usd.TimeCode(tc)), float)
            assert np.allclose(np.array(data["values"]), want, atol=TOL), (name, tc)
            counts["moss values"] += len(want)
    counts["import seconds"] = round(dump["import_seconds"], 2)
    return dict(counts)


def test_blender_plays_tiny_ruin(tmp_path):
    _blender_python()
    ruin = tmp_path / "tiny.usda"
    sample_scenes.tiny_ruin(ruin)
    counts = compare(ruin, [0, 10, 25, 50], tmp_path)
    assert counts["fragment matrices"] == 4 * 4
    assert counts["curve points"] == 12 * 4 and counts["curve radii"] == 12 * 4
    assert counts["leaf instances"] == 6 * 4
    assert counts["moss values"] == 8 * 4


@pytest.mark.slow
def test_blender_plays_sample_town_ruin(tmp_path):
    _blender_python()
    env = os.environ.get("RUINKIT_INTEROP_RUIN")
    if not env:  # minutes on a shared 2-core machine: only when asked (make interop sets it)
        pytest.skip("set RUINKIT_INTEROP_RUIN=out/town.ruin.usda (make interop does, after make demo)")
    ruin = Path(env)
    if not ruin.exists():
        pytest.skip(f"no ruin at {ruin} (run `make demo` first)")
    counts = compare(ruin, [0, 10, 25, 50], tmp_path)
    print("compared:", counts)
    assert counts.get("fragment matrices", 0) > 0


def test_blender_engine_stills(tmp_path, monkeypatch):
    """``ruinkit render --engine workbench``: Blender draws the tiles, ruinkit labels them."""
    python = _blender_python()
    from ruinkit.preview import font
    from ruinkit.preview.frames import GAP, label_scale, render
    from ruinkit.preview.images import read_image, read_metadata

    monkeypatch.setenv("RUINKIT_BLENDER_PYTHON", str(python))
    ruin = tmp_path / "tiny.usda"
    sample_scenes.tiny_ruin(ruin)
    out = tmp_path / "sheet.png"
    render(ruin, out, frames="0,50", size="160x90", engine="workbench")
    img, meta = read_image(out), read_metadata(out)
    assert meta["engine"] == "workbench" and meta["years"] == [0, 50]
    for t in meta["tiles"]:
        scale = label_scale(t["height"])
        mask = font.label_mask(t["label"], scale)
        gx, gy = t["x"] + GAP + 2 * scale, t["y"] + GAP + 2 * scale
        assert np.array_equal(img[gy:gy + mask.shape[0], gx:gx + mask.shape[1]].min(axis=2) > 128, mask)
    tile = img[meta["tiles"][1]["y"]:, meta["tiles"][1]["x"]:][:90, :160]
    assert tile.std() > 10  # a picture, not a blank

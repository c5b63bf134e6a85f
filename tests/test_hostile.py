"""Hostile input and faults: every case ends in a checked ruin or one clear line (issue 16).

Cases, by group: options, config files, paths and permissions, stage structure and metadata,
crafted files, faults (SIGKILL at random moments and at every step of the commit, SIGINT,
SIGTERM, disk full, file-size limit, two writers). The rule for each: exit 0 with a ruin whose
layers are finite and complete, or exit != 0 with one ``ruinkit: error:`` line -- never a
traceback, a signal, a hang, a caught bug (``failed: ValueError``, ``internal error``), a
mixed set of layers, or a changed input file.

Options, config and paths run in-process with the test processors (fast); crafted files go
through the CLI's child-process opening; faults run the CLI in subprocesses.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from importlib.metadata import EntryPoint
from pathlib import Path

import numpy as np
import pytest
from pxr import Sdf, Usd, UsdGeom

import ruinkit
from ruinkit import registry
from ruinkit.cli import main
from ruinkit.errors import RuinkitError
from ruinkit.timeline import Timeline

from conftest import write_small_town
from hostile_scenes import (CHEAP, assert_finite_layer, box, mesh_scene, nested_dicts, nested_lists, nested_prims, nested_tuples,
                            patched_points_count)

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent


@pytest.fixture
def fake_plugins(monkeypatch):
    eps = [EntryPoint("lift", "ruin_test_processors:Lift", registry.GROUP),
           EntryPoint("paint", "ruin_test_processors:Paint", registry.GROUP)]
    monkeypatch.setattr(registry, "entry_points", lambda group: [e for e in eps if e.group == group])


def snapshot(*paths):
    return {Path(p): hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in paths}


def assert_unchanged(snap):
    for p, d in snap.items():
        assert hashlib.sha256(p.read_bytes()).hexdigest() == d, f"{p} changed"


def assert_one_line_error(code, err, needle=None):
    assert code not in (0, None), err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    errors = [ln for ln in lines if "error:" in ln]
    assert len(errors) == 1, err
    assert "Traceback" not in err and "internal error" not in err, err
    assert not re.search(r"failed: \w+(Error|Exception)", err), err
    if needle:
        assert needle.lower() in errors[0].lower(), err


def assert_ruin(out: Path, seed=None):
    """A complete ruin: the root opens, every sublayer exists, all layers finite and of one run."""
    root = Sdf.Layer.OpenAsAnonymous(str(out))
    rec = dict(root.customLayerData["ruinkit"])
    for sub in root.subLayerPaths:
        f = out.parent / sub
        assert f.is_file(), f"{sub} is missing"
        if "_layers" not in sub:
            continue
        layer = Sdf.Layer.OpenAsAnonymous(str(f))
        lrec = dict(layer.customLayerData.get("ruinkit", {}))
        assert lrec.get("seed") == rec["seed"], f"{sub} is from another run (mixed layers)"
        assert_finite_layer(layer)
    stage = Usd.Stage.Open(str(out))
    assert stage.GetEndTimeCode() > 0
    if seed is not None:
        assert rec["seed"] == seed
    return rec




def run_cli(args, capsys):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


# --------------------------------------------------------------------------------- options
OPTION_CASES = {
    "fps 1e6": (["--fps", "1e6"], "fps must be at most"),
    "fps 0": (["--fps", "0"], "fps must be a positive"),
    "fps nan": (["--fps", "nan"], "fps must be a positive"),
    "fps inf": (["--fps", "inf"], "fps must be a positive"),
    "fps negative": (["--fps", "-24"], "fps must be a positive"),
    "seconds 1e-9": (["--seconds", "1e-9"], "less than one frame"),
    "seconds 1e9": (["--seconds", "1e9"], "time codes"),
    "years 1e9": (["--years", "1e9"], "years must be at most"),
    "years nan": (["--years", "nan"], "years must be"),
    "years 0": (["--years", "0"], "years must be"),
    "jobs 0": (["--jobs", "0"], "--jobs must be a positive integer"),
    "jobs negative": (["--jobs", "-3"], "--jobs must be a positive integer"),
    "seed 2^70": (["--seed", str(2**70)], "63 bits"),
    "seed not a number": (["--seed", "abc"], "invalid int value"),
    "set nan": (["--set", "lift.height=nan"], "lift.height"),
    "set inf": (["--set", "lift.height=1e400"], "lift.height"),
    "set below min": (["--set", "lift.height=-1"], "lift.height"),
    "set vec3 short": (["--set", "lift.offset=1,2"], "lift.offset"),
    "set vec3 words": (["--set", "lift.offset=a,b,c"], "lift.offset"),
    "set choice": (["--set", "lift.mode=sideways"], "lift.mode"),
    "set bool": (["--set", "lift.enabled=maybe"], "lift.enabled"),
    "set unknown processor": (["--set", "nosuch.x=1"], "unknown processor 'nosuch'"),
    "set unknown param": (["--set", "lift.nosuch=1"], "unknown parameter"),
    "set no key": (["--set", "=3"], "expected PROCESSOR.PARAM=VALUE"),
    "only unknown": (["--only", "nosuch"], "unknown processor"),
    "skip a requirement": (["--skip", "lift"], "needs 'lift'"),
    "only without earlier layer": (["--only", "paint"], "needs 'lift'"),
    "layer format": (["--layer-format", "obj"], "invalid choice"),
}


@pytest.mark.parametrize("case", sorted(OPTION_CASES))
def test_bad_options_give_one_line(case, small_town, tmp_path, capsys, fake_plugins):
    args, needle = OPTION_CASES[case]
    snap = snapshot(small_town)
    out = tmp_path / "o" / "r.usda"
    try:
        code, _, err = run_cli(["apply", small_town, "-o", out, *args], capsys)
    except SystemExit as exc:  # argparse's own errors: usage line + one error line, exit 2
        code, err = exc.code, capsys.readouterr().err
    assert_one_line_error(code, err, needle)
    assert not out.exists() and not (out.parent / "r_layers").exists()
    assert not list(out.parent.glob(".r_layers.*")) if out.parent.exists() else True
    assert_unchanged(snap)


@pytest.mark.parametrize("case", ["jobs 1000", "seed negative", "quiet after command", "verbose after command",
                                  "quiet both sides", "include bracket", "exclude all", "dry run"])
def test_odd_but_valid_options_give_a_ruin(case, small_town, tmp_path, capsys, fake_plugins):
    out = tmp_path / "o" / "r.usda"
    args = {"jobs 1000": ["--jobs", "1000"], "seed negative": ["--seed", "-5"], "quiet after command": ["-q"],
            "verbose after command": ["-v"], "quiet both sides": ["-qq"], "include bracket": ["--include", "["],
            "exclude all": ["--exclude", "*"], "dry run": ["--dry-run"]}[case]
    pre = ["-q"] if case == "quiet both sides" else []
    code, stdout, err = run_cli([*pre, "apply", small_town, "-o", out, "--seconds", "1", *args], capsys)
    assert code == 0, err
    if case == "dry run":
        assert "would run" in stdout and not out.exists()
        return
    assert_ruin(out, seed=-5 if case == "seed negative" else 0)
    if case == "jobs 1000":
        assert "--jobs 1000 capped to" in err
    if case.startswith("quiet"):
        assert err == ""  # -q after the command works like before it
    if case == "verbose after command":
        assert "lift: r_layers/lift.usdc" in err


def test_deep_json_in_set_is_refused(small_town, tmp_path, capsys):
    deep = "[" * 100_000 + "]" * 100_000
    code, _, err = run_cli(["apply", small_town, "-o", tmp_path / "r.usda", "--set", f"fracture.sitePoints={deep}"],
                           capsys)
    assert_one_line_error(code, err, "fracture.sitePoints")
    code, _, err = run_cli(["apply", small_town, "-o", tmp_path / "r.usda", "--set",
                            "collapse.explosions=" + "[" * 40 + "]" * 40], capsys)
    assert_one_line_error(code, err, "collapse.explosions")


# ---------------------------------------------------------------------------------- config
CONFIG_CASES = {
    "folder": (None, "is a folder"),
    "missing": ("<missing>", "not found"),
    "binary": (b"\x00\xff\xfe garbage \x01", "not valid TOML"),
    "utf16": ("seed = 3\n".encode("utf-16"), "not valid TOML"),
    "jobs many": ('jobs = "many"\n', "jobs = 'many' must be an integer"),
    "seed abc": ('seed = "abc"\n', "seed = 'abc' must be an integer"),
    "include 3": ("include = 3\n", "include = 3 must be a list of strings"),
    "seed 2e200": ("seed = 2e200\n", "must be an integer"),
    "years bool": ("years = true\n", "years = True must be a number"),
    "unknown key": ("colour = 3\n", "unknown setting 'colour'"),
    "fps 1e6": ("fps = 1e6\n", "fps must be at most"),
    "param type": ('[lift]\nheight = "x"\n', "lift.height"),
    "param table": ("[lift.height]\nx = 1\n", "lift.height"),
    "deep arrays": ("x = " + "[" * 5000 + "]" * 5000 + "\n", "config"),
    "bad syntax": ("seed = \n", "not valid TOML"),
    "only number": ("only = [1]\n", "only = [1] must be a list of strings"),
}


@pytest.mark.parametrize("case", sorted(CONFIG_CASES))
def test_bad_config_gives_one_line(case, small_town, tmp_path, capsys, fake_plugins):
    text, needle = CONFIG_CASES[case]
    cfg = tmp_path / "ruin.toml"
    if text is None:
        cfg.mkdir()
    elif text == "<missing>":
        pass
    elif isinstance(text, bytes):
        cfg.write_bytes(text)
    else:
        cfg.write_text(text)
    code, _, err = run_cli(["apply", small_town, "-o", tmp_path / "r.usda", "--config", cfg], capsys)
    assert_one_line_error(code, err, needle)
    assert not (tmp_path / "r.usda").exists()


def test_empty_config_is_fine(small_town, tmp_path, capsys, fake_plugins):
    cfg = tmp_path / "ruin.toml"
    cfg.write_text("")
    code, _, err = run_cli(["apply", small_town, "-o", tmp_path / "r.usda", "--config", cfg, "--seconds", "1"], capsys)
    assert code == 0, err
    assert_ruin(tmp_path / "r.usda")


# ------------------------------------------------------------------------ paths, data loss
def _scene_with_dependencies(folder: Path) -> dict[str, Path]:
    """A base with a sublayer, a reference, a payload and a texture, each in its own file."""
    folder.mkdir(parents=True, exist_ok=True)
    town = write_small_town(folder / "parts" / "town.usda")
    sub = Usd.Stage.CreateNew(str(folder / "sub.usda"))
    sub.DefinePrim("/World/FromSub")
    sub.GetRootLayer().Save()
    ref = Usd.Stage.CreateNew(str(folder / "ref.usda"))
    r = UsdGeom.Xform.Define(ref, "/Thing").GetPrim()
    ref.SetDefaultPrim(r)
    ref.GetRootLayer().Save()
    pay = Usd.Stage.CreateNew(str(folder / "pay.usda"))
    pay.SetDefaultPrim(UsdGeom.Xform.Define(pay, "/Load").GetPrim())
    pay.GetRootLayer().Save()
    (folder / "tex.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    base = Usd.Stage.CreateNew(str(folder / "base.usda"))
    base.GetRootLayer().subLayerPaths = ["./sub.usda", "./parts/town.usda"]
    base.SetDefaultPrim(base.DefinePrim("/World"))
    base.DefinePrim("/World/Ref").GetReferences().AddReference("./ref.usda")
    base.DefinePrim("/World/Pay").GetPayloads().AddPayload("./pay.usda")
    base.DefinePrim("/World/Ref").CreateAttribute("tex", Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath("./tex.png"))
    base.GetRootLayer().Save()
    return {"base": folder / "base.usda", "sub": folder / "sub.usda", "ref": folder / "ref.usda",
            "pay": folder / "pay.usda", "town": town, "tex": folder / "tex.png"}


@pytest.mark.parametrize("target", ["base", "sub", "ref", "pay", "town"])
def test_output_never_overwrites_a_file_the_base_uses(target, tmp_path, capsys, fake_plugins):
    files = _scene_with_dependencies(tmp_path / "s")
    snap = snapshot(*files.values())
    code, _, err = run_cli(["apply", files["base"], "-o", files[target]], capsys)
    assert_one_line_error(code, err, "overwrite")
    assert_unchanged(snap)


def test_layers_folder_holding_base_files_is_refused(tmp_path, capsys, fake_plugins):
    files = _scene_with_dependencies(tmp_path / "s")
    # an output named "parts.usda" would own the folder "parts_layers"; make the base use one
    folder = tmp_path / "s" / "x_layers"
    folder.mkdir()
    (folder / "t.png").write_bytes(b"\x89PNG")
    base = Sdf.Layer.FindOrOpen(str(files["base"]))
    stage = Usd.Stage.Open(base)
    stage.GetPrimAtPath("/World/Ref").CreateAttribute("tex2", Sdf.ValueTypeNames.Asset).Set(
        Sdf.AssetPath("./x_layers/t.png"))
    base.Save()
    snap = snapshot(*files.values(), folder / "t.png")
    code, _, err = run_cli(["apply", files["base"], "-o", tmp_path / "s" / "x.usda"], capsys)
    assert_one_line_error(code, err, "which the base scene uses")
    assert_unchanged(snap)


PATH_CASES = {
    "suffix": (lambda t: t / "r.txt", "output must end in"),
    "output is folder": (lambda t: (t / "r.usda").mkdir() or t / "r.usda", "folder"),
    "under a file": (lambda t: (t / "blocker").write_text("") or t / "blocker" / "r.usda", "cannot write"),
    "name too long": (lambda t: t / ("n" * 300 + ".usda"), "too long"),
    "not a ruin": (lambda t: ((t / "r.usda").write_text("#usda 1.0\n"), t / "r.usda")[-1], "not a ruin"),
    "foreign layers folder": (lambda t: ((t / "r_layers").mkdir(), (t / "r_layers" / "mine.txt").write_text("x"),
                                         t / "r.usda")[-1], "no ruin at"),
}


@pytest.mark.parametrize("case", sorted(PATH_CASES))
def test_bad_output_paths(case, small_town, tmp_path, capsys, fake_plugins):
    make, needle = PATH_CASES[case]
    out = make(tmp_path)
    before = sorted(p.name for p in tmp_path.rglob("*"))
    code, _, err = run_cli(["apply", small_town, "-o", out], capsys)
    assert_one_line_error(code, err, needle)
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing written, nothing removed


SCENE_CASES = {
    "missing": (lambda t: t / "nope.usda", "not found"),
    "folder": (lambda t: (t / "d.usda").mkdir() or t / "d.usda", "folder"),
    "broken symlink": (lambda t: os.symlink(t / "gone.usda", t / "l.usda") or t / "l.usda", "not found"),
    "symlink loop": (lambda t: (os.symlink(t / "b.usda", t / "a.usda"), os.symlink(t / "a.usda", t / "b.usda"),
                                t / "a.usda")[-1], "not found"),
    "empty file": (lambda t: ((t / "e.usda").write_text(""), t / "e.usda")[-1], "usd"),
    "text not usd": (lambda t: ((t / "x.usda").write_text("hello\n"), t / "x.usda")[-1], "not a readable USD file"),
    "garbage usdc": (lambda t: ((t / "x.usdc").write_bytes(os.urandom(4096)), t / "x.usdc")[-1], "usd"),
    "zip not usdz": (lambda t: ((t / "x.usdz").write_bytes(b"PK\x03\x04" + b"\0" * 100), t / "x.usdz")[-1], "usd"),
    "unknown suffix": (lambda t: ((t / "x.obj").write_text("v 0 0 0\n"), t / "x.obj")[-1], "usd"),
}


@pytest.mark.parametrize("case", sorted(SCENE_CASES))
def test_bad_scene_paths(case, tmp_path, capsys, fake_plugins):
    scene = SCENE_CASES[case][0](tmp_path)
    code, _, err = run_cli(["apply", scene, "-o", tmp_path / "o" / "r.usda"], capsys)
    assert_one_line_error(code, err, SCENE_CASES[case][1])
    assert not (tmp_path / "o" / "r.usda").exists()


def test_scene_path_with_spaces_and_unicode(tmp_path, capsys, fake_plugins):
    scene = write_small_town(tmp_path / "my scènes ✓" / "town house.usda")
    out = tmp_path / "out dir ü" / "ruin ✓.usda"
    code, _, err = run_cli(["apply", scene, "-o", out, "--seconds", "1"], capsys)
    assert code == 0, err
    assert_ruin(out)


# ---------------------------------------------------------------- stage structure, metadata
def _pi_of_buildings(stage):
    from pxr import Vt

    pi = UsdGeom.PointInstancer.Define(stage, "/World/Town")
    proto = UsdGeom.Xform.Define(stage, "/World/Town/Prototypes/House")
    m = UsdGeom.Mesh.Define(stage, "/World/Town/Prototypes/House/Wall")
    pts, counts, idx = box()
    m.CreatePointsAttr(pts)
    m.CreateFaceVertexCountsAttr(counts)
    m.CreateFaceVertexIndicesAttr(idx)
    pi.CreatePrototypesRel().SetTargets([proto.GetPath()])
    pi.CreateProtoIndicesAttr(Vt.IntArray([0, 0, 0]))
    pi.CreatePositionsAttr([(20, 0, 0), (30, 0, 0), (40, 0, 0)])


def _deep_xforms(stage, depth=300):
    path = "/World"
    for i in range(depth):
        path += f"/X{i}"
    UsdGeom.Xform.Define(stage, path)


def _unused_nan_point():
    pts, c, i = box()
    return pts + [(float("nan"), 0.0, 0.0)], c, i


def _inf_point():
    pts, c, i = box()
    pts[2] = (float("inf"), 0, 0)
    return pts, c, i


BIG = np.diag([1e9, 1e9, 1e9, 1.0])
NAN_XF = np.eye(4)
NAN_XF[3, 0] = float("nan")

STAGE_CASES = {
    # name: (mesh, kwargs, expected: "ok" or a needle of the error)
    "metersPerUnit 0": (box(), {"mpu": 0.0}, "metersPerUnit"),
    "metersPerUnit negative": (box(), {"mpu": -1.0}, "metersPerUnit"),
    "metersPerUnit nan": (box(), {"mpu": float("nan")}, "metersPerUnit"),
    "upAxis X": (box(), {"up": "X"}, "upAxis"),
    "NaN in an unused point": (_unused_nan_point(), {}, "not finite"),
    "inf point": (_inf_point(), {}, "not finite"),
    "NaN transform": (box(), {"xform": NAN_XF}, "transform is not finite"),
    "1e9 m building": (box(), {"xform": BIG}, "ruinkit takes buildings up to"),
    "1e30 m building": (box((0, 0, 0), (1e30, 1e30, 1e30)), {}, "ruinkit takes buildings up to"),
    "1e9 m by units": (box(), {"mpu": 1e9}, "ruinkit takes buildings up to"),
    # left whole with a warning (a documented skip), so no copy falls the way the others do
    "PointInstancer of buildings": (box(), {"extra": _pi_of_buildings}, "expanded:/World/Town"),
    "prims 300 deep": (box(), {"extra": _deep_xforms}, "levels deep"),
    "index out of range": ((box()[0], [4] * 6, box()[2][:-1] + [99]), {}, "ok-or-error"),
    "negative index": ((box()[0], [4] * 6, box()[2][:-1] + [-1]), {}, "ok-or-error"),
    "counts do not add up": ((box()[0], [4] * 6, box()[2][:-3]), {}, "ok-or-error"),
    "zero-corner faces": ((box()[0], [4, 4, 4, 4, 4, 4, 0], box()[2]), {}, "ok-or-error"),
    "no points": (([], [], []), {}, "ok-or-error"),
    "one huge n-gon": (([(np.cos(a) * 3, 0, np.sin(a) * 3 + 3) for a in np.linspace(0, 6.28, 500, endpoint=False)],
                        [500], list(range(500))), {}, "ok-or-error"),
    "all points equal": (([(1, 1, 1)] * 8, [4] * 6, box()[2]), {}, "ok-or-error"),
    "tiny building": (box((0, 0, 0), (1e-6, 1e-6, 1e-6)), {}, "ok-or-error"),
    "tiny units": (box(), {"mpu": 1e-9}, "ok-or-error"),
    "mixed winding": ((box()[0], [4] * 6, [i for k, q in enumerate(np.reshape(box()[2], (-1, 4)))
                                        for i in (q if k % 2 else q[::-1])]), {}, "ok-or-error"),
    "far from origin": (box((1e5, 1e5, 0), (1e5 + 4, 1e5 + 0.3, 3)), {}, "ok-or-error"),
}


@pytest.mark.parametrize("case", sorted(STAGE_CASES))
def test_stage_structure_and_metadata(case, tmp_path):
    """Through the real processors (cheap settings): a checked ruin or one clear message."""
    (pts, counts, idx), kw, expected = STAGE_CASES[case]
    scene = mesh_scene(tmp_path / "scene.usda", pts, counts, idx, **kw)
    snap = snapshot(scene)
    out = tmp_path / "o" / "r.usda"
    try:
        result = ruinkit.apply(scene, out, timeline=Timeline(5, 1, 4), settings=CHEAP,
                               contain=case == "prims 300 deep")
    except RuinkitError as exc:
        msg = str(exc)
        assert "\n" not in msg and not re.search(r"failed: \w+(Error|Exception)", msg), msg
        if expected != "ok-or-error":
            assert expected.lower() in msg.lower(), msg
        assert not out.exists()
    else:
        if expected.startswith("skipped:"):
            skipped = expected.split(":", 1)[1]
            assert skipped in [p for p, _ in result.scene.skipped], result.scene.skipped
            assert any(skipped in w for w in result.scene.warnings), result.scene.warnings
            assert not any(b.path.startswith(skipped) for b in result.scene.buildings)
        elif expected.startswith("expanded:"):  # its instances ruined one by one, never its prototypes
            pi = expected.split(":", 1)[1]
            assert pi in [p for p, _ in result.scene.skipped], result.scene.skipped
            assert any(n.startswith(pi + ":") and "de-instanced" in n for n in result.notes), result.notes
            assert not any(b.path.startswith(pi + "/") for b in result.scene.buildings)
            assert {b.path for b in result.scene.buildings} >= {f"{pi}_instances/House_{i}" for i in range(3)}
        else:
            assert expected == "ok-or-error", f"{case} should have been refused"
        assert_ruin(out)
    assert_unchanged(snap)


def test_no_meshes_and_missing_dependencies(tmp_path, capsys, fake_plugins):
    empty = tmp_path / "empty.usda"
    Usd.Stage.CreateNew(str(empty)).Save()
    code, _, err = run_cli(["apply", empty, "-o", tmp_path / "r.usda"], capsys)
    assert_one_line_error(code, err, "no meshes")
    # a missing sublayer and a missing reference: USD composes what exists; the ruin is made
    town = write_small_town(tmp_path / "town.usda")
    stage = Usd.Stage.Open(str(town))
    stage.GetRootLayer().subLayerPaths.append("./gone.usda")
    stage.GetPrimAtPath("/World/Bench").GetReferences().AddReference("./also_gone.usda")
    stage.GetRootLayer().Save()
    code, _, err = run_cli(["apply", town, "-o", tmp_path / "r2.usda", "--seconds", "1"], capsys)
    assert code == 0, err
    assert_ruin(tmp_path / "r2.usda")


def test_cyclic_sublayers_and_references(tmp_path, capsys, fake_plugins):
    town = write_small_town(tmp_path / "town.usda")
    a, b = tmp_path / "a.usda", tmp_path / "b.usda"
    a.write_text('#usda 1.0\n(\n subLayers = [@./b.usda@, @./town.usda@]\n)\n')
    b.write_text('#usda 1.0\n(\n subLayers = [@./a.usda@]\n)\ndef "Loop" (references = @./b.usda@</Loop>) {}\n')
    snap = snapshot(a, b, town)
    code, _, err = run_cli(["apply", a, "-o", tmp_path / "r.usda", "--seconds", "1"], capsys)
    if code == 0:
        assert_ruin(tmp_path / "r.usda")
    else:
        assert_one_line_error(code, err)
    assert_unchanged(snap)


def test_too_many_faces_are_refused_before_any_work(tmp_path):
    from hostile_scenes import too_many_faces_scene

    scene = too_many_faces_scene(tmp_path / "scan.usda", faces=50_001)
    with pytest.raises(RuinkitError, match=r"50,001 faces; fracture takes at most 50,000 per part"):
        ruinkit.apply(scene, tmp_path / "r.usda")
    assert not (tmp_path / "r.usda").exists()
    big = too_many_faces_scene(tmp_path / "scan2.usda", faces=2_000_001)
    with pytest.raises(RuinkitError, match=r"2,000,001 faces; ruinkit takes at most 2,000,000 per mesh"):
        ruinkit.apply(big, tmp_path / "r.usda", skip=["fracture", "collapse"])


# ------------------------------------------------------------------------- crafted files
CRAFTED = {
    "50k nested dictionaries": lambda: nested_dicts(50_000),
    "300k nested lists": lambda: nested_lists(300_000),
    "100k nested prims": lambda: nested_prims(100_000),
    "30k nested tuples": lambda: nested_tuples(30_000),
    "syntax error": lambda: '#usda 1.0\ndef Xform "A" {\n  double x = 1\n  def Mesh "B" (\n}\n',
}


@pytest.mark.parametrize("case,command", [(c, cmd) for c in sorted(CRAFTED) for cmd in ("apply", "inspect", "validate")
                                          if cmd == "apply" or c != "30k nested tuples"])  # one costly case
def test_crafted_files_never_crash_the_process(case, command, tmp_path, monkeypatch, capsys, fake_plugins):
    monkeypatch.setenv("RUINKIT_OPEN_MEMORY_MB", "2048")  # below ~2 GiB USD cannot start its threads
    monkeypatch.setenv("RUINKIT_OPEN_TIMEOUT", "8" if case == "30k nested tuples" else "60")
    f = tmp_path / "crafted.usda"
    f.write_text(CRAFTED[case]())
    snap = snapshot(f)
    args = [command, f] + (["-o", tmp_path / "r.usda"] if command == "apply" else [])
    code, _, err = run_cli(args, capsys)
    assert_one_line_error(code, err)
    if case == "syntax error":
        assert "crafted.usda:5:1: Expected )" in err, err  # file, line and column
    elif case == "30k nested tuples":
        assert "memory" in err or "took more than" in err, err
    else:
        assert "crashed" in err and "SIGSEGV" in err, err
    assert_unchanged(snap)


def test_crafted_sublayer_is_contained_too(tmp_path, capsys, fake_plugins):
    town = write_small_town(tmp_path / "town.usda")
    (tmp_path / "bomb.usda").write_text(nested_prims(100_000))
    layer = Sdf.Layer.FindOrOpen(str(town))
    layer.subLayerPaths.append("./bomb.usda")
    layer.Save()
    code, _, err = run_cli(["apply", town, "-o", tmp_path / "r.usda"], capsys)
    assert_one_line_error(code, err, "crashed")


def test_points_count_patched_to_2_40(tmp_path, capsys, fake_plugins):
    pts, counts, idx = box()
    src = mesh_scene(tmp_path / "a.usda", pts, counts, idx)
    usdc = tmp_path / "a.usdc"
    Sdf.Layer.FindOrOpen(str(src)).Export(str(usdc))
    crafted = tmp_path / "crafted.usdc"
    assert patched_points_count(usdc, crafted)
    for command in ("apply", "validate"):
        args = [command, crafted] + (["-o", tmp_path / "r.usda"] if command == "apply" else [])
        code, _, err = run_cli(args, capsys)
        if code != 0:
            assert_one_line_error(code, err)
        else:  # USD noticed and dropped the value: then the ruin must still be whole
            assert command == "validate" or assert_ruin(tmp_path / "r.usda")


def test_truncated_usdc(tmp_path, capsys, fake_plugins):
    town = write_small_town(tmp_path / "town.usda")
    usdc = tmp_path / "t.usdc"
    Sdf.Layer.FindOrOpen(str(town)).Export(str(usdc))
    data = usdc.read_bytes()
    for cut in (16, len(data) // 2, len(data) - 8):
        (tmp_path / "cut.usdc").write_bytes(data[:cut])
        code, _, err = run_cli(["apply", tmp_path / "cut.usdc", "-o", tmp_path / "r.usda"], capsys)
        assert_one_line_error(code, err)


# -------------------------------------------------------------------------------- faults
#: The CLI with only the test processors installed (fast runs for the commit's fault tests).
FAKE_CLI = (
    "import sys, runpy\n"
    "from importlib.metadata import EntryPoint\n"
    "from ruinkit import registry\n"
    "eps = [EntryPoint('lift', 'ruin_test_processors:Lift', registry.GROUP),\n"
    "       EntryPoint('paint', 'ruin_test_processors:Paint', registry.GROUP)]\n"
    "registry.entry_points = lambda group: eps\n"
    "{patch}"
    "sys.argv = ['ruinkit'] + sys.argv[1:]\n"
    "runpy.run_module('ruinkit.cli', run_name='__main__')\n")


def _cli(args, env=None, fake=False, patch="", **kw):
    full_env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), str(REPO / "plugins"), str(TESTS)]))
    full_env.update(env or {})
    head = ["-c", FAKE_CLI.format(patch=patch)] if fake else ["-m", "ruinkit.cli"]
    return subprocess.Popen([sys.executable, *head, *map(str, args)], env=full_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _state(out: Path):
    """What a reader of ``out`` gets: (seed, layer bytes in order), or None when no ruin is there."""
    if not out.exists():
        return None
    root = Sdf.Layer.OpenAsAnonymous(str(out))
    layers = []
    for sub in root.subLayerPaths:
        f = out.parent / sub
        assert f.is_file(), f"{sub} missing: a broken ruin"
        if "_layers" in sub:
            layers.append((f.name, hashlib.sha256(f.read_bytes()).hexdigest()))
        elif not sub.endswith("s.usda"):
            raise AssertionError(f"unexpected sublayer {sub}")
    return dict(root.customLayerData["ruinkit"])["seed"], tuple(layers)


@pytest.fixture(scope="module")
def fault_scene(tmp_path_factory):
    """A small scene and a config that keeps the real processors quick, plus the states of a
    finished run with seed 1 (the old ruin) and seed 2 (the new one), with the real processors
    and with the test ones (``fake``)."""
    tmp = tmp_path_factory.mktemp("fault")
    pts, counts, idx = box()
    scene = mesh_scene(tmp / "scene" / "s.usda", pts, counts, idx)
    cfg = tmp / "cheap.toml"
    cfg.write_text("seconds = 1\nfps = 4\nyears = 5\n" + "".join(
        f"[{p}]\n" + "".join(f"{k} = {json.dumps(v) if not isinstance(v, bool) else str(v).lower()}\n"
                             for k, v in vals.items()) for p, vals in CHEAP.items()))
    states = {}
    for fake in (False, True):
        for seed in (1, 2):
            out = tmp / f"ref{seed}{fake}" / "r.usda"
            p = _cli(["apply", scene, "-o", out, "--seed", seed, "-q"] + ([] if fake else ["--config", cfg]),
                     fake=fake)
            _, err = p.communicate(timeout=300)
            assert p.returncode == 0, err
            states[(seed, fake)] = _state(out)
    return scene, cfg, states


def _start_over(dst: Path, scene, cfg, seed=1, fake=False):
    p = _cli(["apply", scene, "-o", dst, "--seed", seed, "-q"] + ([] if fake else ["--config", cfg]), fake=fake)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err


@pytest.mark.parametrize("sig,fake", [("SIGKILL", False), ("SIGINT", True), ("SIGTERM", True)])
def test_signals_at_random_moments_leave_old_or_new_ruin(sig, fake, fault_scene, tmp_path):
    """SIGKILL anywhere in a run of the real processors; Ctrl-C and SIGTERM anywhere after
    start-up in a run of the test processors (which spends its time opening and committing)."""
    scene, cfg, all_states = fault_scene
    states = {1: all_states[(1, fake)], 2: all_states[(2, fake)]}
    out = tmp_path / "r.usda"
    _start_over(out, scene, cfg, seed=1, fake=fake)
    rng = np.random.default_rng(16 + len(sig))
    cfg_args = [] if fake else ["--config", cfg]
    for delay in sorted(rng.uniform(0.0, 0.4 if fake else 4.0, 2)):
        p = _cli(["apply", scene, "-o", out, *cfg_args, "--seed", 2, "-q"], fake=fake)
        if sig != "SIGKILL":  # Ctrl-C while Python itself starts up is Python's (a traceback, no files)
            deadline = time.monotonic() + 120
            while not list(tmp_path.glob(".r_layers.new-*")) and p.poll() is None and time.monotonic() < deadline:
                time.sleep(0.01)
        time.sleep(delay)
        p.send_signal(getattr(signal, sig))
        _, err = p.communicate(timeout=300)
        state = _state(out)
        assert state in (states[1], states[2]), f"a mixed ruin after {sig} at {delay:.2f} s"
        if p.returncode not in (0, -9):
            assert p.returncode in (1, 130, -15), (p.returncode, err)
            assert "Traceback" not in err, err
        if state == states[2]:
            _start_over(out, scene, cfg, seed=1, fake=fake)
    leftovers = [d.name for d in tmp_path.glob(".r_layers.*")]
    _start_over(out, scene, cfg, seed=2, fake=fake)  # a later run tidies what killed runs left
    assert not list(tmp_path.glob(".r_layers.*")), leftovers
    assert _state(out) == states[2]


COMMIT_STEPS = 6  # renames and replaces of the commit: root, layers folder away, new folder, root, ...


@pytest.mark.parametrize("step", range(COMMIT_STEPS))
def test_kill_at_every_step_of_the_commit(step, fault_scene, tmp_path):
    """The process dies (os._exit, like SIGKILL) just before the n-th rename of the commit."""
    scene, cfg, states = fault_scene
    out = tmp_path / "r.usda"
    _start_over(out, scene, cfg, seed=1, fake=True)
    patch = (
        "import os\n"
        "import ruinkit.pipeline as P\n"
        f"left = [{step}]\n"
        "def dying(real):\n"
        "    def f(*a, **k):\n"
        "        if left[0] == 0:\n"
        "            os._exit(9)\n"
        "        left[0] -= 1\n"
        "        return real(*a, **k)\n"
        "    return f\n"
        "class _Os:\n"
        "    def __getattr__(self, name):\n"
        "        return getattr(os, name)\n"
        "P.os = _Os()\n"
        "P.os.rename = dying(os.rename)\n"
        "P.os.replace = dying(os.replace)\n")
    p = _cli(["apply", scene, "-o", out, "--seed", 2, "-q"], fake=True, patch=patch)
    _, err = p.communicate(timeout=300)
    state = _state(out)
    assert state in (states[(1, True)], states[(2, True)]), f"a mixed ruin after dying at commit step {step}"
    assert (p.returncode == 9) == (step < 4), (step, p.returncode, err)  # the commit renames 4 times
    if p.returncode == 0:
        assert state == states[(2, True)]
    if step == 3:  # died just before the last rename: the next run tidies up
        _start_over(out, scene, cfg, seed=2, fake=True)
        assert _state(out) == states[(2, True)] and not list(tmp_path.glob(".r_layers.*"))


def test_two_writers_end_with_one_complete_ruin(fault_scene, tmp_path):
    scene, cfg, states = fault_scene
    out = tmp_path / "r.usda"
    procs = [_cli(["apply", scene, "-o", out, "--config", cfg, "--seed", s, "-q"]) for s in (1, 2)]
    results = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [e for _, e in results]
    assert _state(out) in (states[(1, False)], states[(2, False)])
    assert not list(tmp_path.glob(".r_layers.*"))


@pytest.mark.skipif(os.geteuid() != 0, reason="mounting a small tmpfs needs root")
def test_disk_full_says_so(fault_scene, tmp_path):
    scene, cfg, states = fault_scene
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=32k", "tmpfs", str(mnt)]).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        p = _cli(["apply", scene, "-o", mnt / "r.usda", "--config", cfg])  # the real layers fill 32 KiB
        _, err = p.communicate(timeout=300)
        assert_one_line_error(p.returncode, err, "no space left on device")
        assert not (mnt / "r.usda").exists() and not list(mnt.glob(".r_layers.*"))
    finally:
        subprocess.run(["umount", str(mnt)])


def test_file_size_limit_says_so(fault_scene, tmp_path):
    import resource

    scene, cfg, _ = fault_scene

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (4_000, 4_000))

    p = _cli(["apply", scene, "-o", tmp_path / "r.usda", "--config", cfg], preexec_fn=limit)
    _, err = p.communicate(timeout=300)
    assert_one_line_error(p.returncode, err, "file too large")
    assert not (tmp_path / "r.usda").exists()


def test_reruns_are_byte_identical_moved_and_with_another_environment(fault_scene, tmp_path):
    scene, cfg, states = fault_scene
    proj = tmp_path / "proj"
    (proj / "scene").mkdir(parents=True)
    (proj / "scene" / "s.usda").write_bytes(scene.read_bytes())
    out = proj / "out" / "r.usda"
    p = _cli(["apply", proj / "scene" / "s.usda", "-o", out, "--config", cfg, "--seed", 1, "--jobs", 2, "-q"],
             env={"LANG": "C", "LC_ALL": "C", "TZ": "Pacific/Kiritimati", "PYTHONHASHSEED": "123",
                  "OMP_NUM_THREADS": "1"})
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    assert _state(out) == states[(1, False)]
    moved = tmp_path / "elsewhere" / "deeper"
    moved.parent.mkdir()
    proj.rename(moved)
    assert _state(moved / "out" / "r.usda") == states[(1, False)]
    stage = Usd.Stage.Open(str(moved / "out" / "r.usda"))
    assert stage.GetPrimAtPath("/World/House/Wall").IsValid()  # the base is found from the moved ruin


# ------------------------------------------------------------------ --only and dependents
def test_only_reruns_what_builds_on_the_rerun_processor(small_town, tmp_path, capsys, fake_plugins):
    out = tmp_path / "r.usda"
    code, _, err = run_cli(["apply", small_town, "-o", out, "--seconds", 1, "--seed", 1], capsys)
    assert code == 0, err
    code, _, err = run_cli(["apply", small_town, "-o", out, "--seconds", 1, "--seed", 2, "--only", "lift"], capsys)
    assert code == 0, err
    assert "re-running paint too" in err  # said, and done: paint read lift's old layer
    assert_ruin(out, seed=2)
    code, _, err = run_cli(["apply", small_town, "-o", out, "--seconds", 1, "--seed", 3, "--only", "paint"], capsys)
    assert code == 0 and "re-running" not in err, err  # nothing builds on paint: lift is kept
    folder = tmp_path / "r_layers"
    seeds = {f.stem: dict(Sdf.Layer.OpenAsAnonymous(str(f)).customLayerData["ruinkit"])["seed"]
             for f in folder.glob("*.usdc")}
    assert seeds == {"lift": 2, "paint": 3, "paint.physics": 3}
    assert (folder / "paint_textures" / "swatch.txt").is_file()


def test_only_fracture_reruns_its_dependents(tmp_path):
    scene = mesh_scene(tmp_path / "s.usda", *box())
    out = tmp_path / "o" / "r.usda"
    tl = Timeline(5, 1, 4)
    ruinkit.apply(scene, out, seed=1, timeline=tl, settings=CHEAP)
    result = ruinkit.apply(scene, out, seed=2, timeline=tl, settings=CHEAP, only=["fracture"])
    rerun = [s.processor for s in result.steps if not s.kept]
    assert rerun[0] == "fracture" and {"collapse", "ivy", "moss", "trees"} <= set(rerun)
    assert any("re-running" in n for n in result.notes)
    assert_ruin(out, seed=2)  # no layer holds overs on the fragments of the old fracture


def test_too_long_material_name_still_bakes_textures(tmp_path):
    from ruinkit_moss import MossProcessor
    from test_moss_scenes import write_wall_scene

    scene = write_wall_scene(tmp_path / "s" / "w.usda")
    long_name = "Brick" + "é" * 120 + "x" * 100  # 345 bytes: a texture named after it would not fit
    scene.write_text(scene.read_text().replace("Brick", long_name))
    out = tmp_path / "o" / "w.ruin.usda"
    ruinkit.apply(scene, out, processors={"moss": MossProcessor}, timeline=Timeline(5, 1, 4))
    baked = sorted((tmp_path / "o" / "w.ruin_layers" / "moss_textures").glob("Moss_Brick*_e*.png"))
    assert baked and all(len(p.name.encode()) < 120 for p in baked)
    assert_ruin(out)

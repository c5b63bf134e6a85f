"""The command line: commands, one-line errors, no partial output."""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import EntryPoint

import pytest
from pxr import Sdf, Usd

from ruinkit import registry
from ruinkit.cli import main


@pytest.fixture
def fake_plugins(monkeypatch):
    """Only the test processors (and one broken plugin) are 'installed'."""
    eps = [
        EntryPoint("lift", "ruin_test_processors:Lift", registry.GROUP),
        EntryPoint("paint", "ruin_test_processors:Paint", registry.GROUP),
        EntryPoint("broken", "ruin_test_processors:DoesNotExist", registry.GROUP),
    ]
    monkeypatch.setattr(registry, "entry_points", lambda group: [e for e in eps if e.group == group])


def run_cli(args, capsys):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def test_apply_inspect_validate_round_trip(small_town, tmp_path, capsys, fake_plugins, assert_base_untouched):
    snap = assert_base_untouched([small_town])
    out = tmp_path / "out" / "town.ruin.usda"
    code, stdout, err = run_cli(["apply", small_town, "-o", out, "--years", 40, "--seconds", 4, "--seed", 3,
                                 "--set", "lift.height=2"], capsys)
    assert code == 0, err
    assert "wrote" in stdout and "broken" in err  # the broken plugin is reported, the others run
    snap.check()
    stage = Usd.Stage.Open(str(out))
    assert stage.GetEndTimeCode() == 96
    code, stdout, _ = run_cli(["inspect", out], capsys)
    assert code == 0
    assert "lift 1.2 (seed 3)" in stdout and "paint 1 (seed 3)" in stdout and "base scene" in stdout
    assert "0..96 at 24 fps, 40 years" in stdout
    code, stdout, _ = run_cli(["validate", out], capsys)
    assert code == 0 and "0 error(s)" in stdout


def test_config_file_and_set_precedence(small_town, tmp_path, capsys, fake_plugins):
    cfg = tmp_path / "ruin.toml"
    cfg.write_text('seed = 9\nyears = 20\n[lift]\nheight = 3.0\nmode = "step"\n')
    out = tmp_path / "r.usda"
    code, _, err = run_cli(["apply", small_town, "-o", out, "--config", cfg, "--set", "lift.height=4"], capsys)
    assert code == 0, err
    rec = dict(Sdf.Layer.FindOrOpen(str(tmp_path / "r_layers" / "lift.usdc")).customLayerData["ruinkit"])
    assert rec["seed"] == 9
    assert dict(rec["parameters"])["height"] == 4.0 and dict(rec["parameters"])["mode"] == "step"
    assert dict(rec["timeline"])["years"] == 20


def test_dry_run_shows_discovery_and_plan(small_town, tmp_path, capsys, fake_plugins):
    code, stdout, _ = run_cli(["apply", small_town, "-o", tmp_path / "r.usda", "--dry-run"], capsys)
    assert code == 0
    assert "building /World/House_0: 4 part(s)" in stdout
    assert "ground /World/Ground" in stdout and "lift: lift /World/House_1" in stdout
    assert not (tmp_path / "r.usda").exists()


def test_processors_lists_parameters(capsys, fake_plugins):
    code, stdout, err = run_cli(["processors"], capsys)
    assert code == 0
    assert stdout.index("lift 1.2") < stdout.index("paint 1")
    assert "lift.height = 1.0  (a number in [0, 100]) [per prim: ruin:test:height]" in stdout
    assert "broken" in err


def _bad_cases(tmp_path, small_town):
    notusd = tmp_path / "notusd.usda"
    notusd.write_text("this is not usd\n")
    empty = tmp_path / "empty.usda"
    Usd.Stage.CreateNew(str(empty)).Save()
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    return {
        "missing": (["apply", tmp_path / "nope.usda", "-o", tmp_path / "o.usda"], "scene not found"),
        "not usd": (["apply", notusd, "-o", tmp_path / "o.usda"], "is not a readable USD file"),
        "no meshes": (["apply", empty, "-o", tmp_path / "o.usda"], "has no meshes"),
        "unknown processor": (["apply", small_town, "-o", tmp_path / "o.usda", "--only", "nosuch"],
                              "unknown processor 'nosuch'"),
        "bad set": (["apply", small_town, "-o", tmp_path / "o.usda", "--set", "lift.height=high"],
                    "lift.height: 'high' is not valid"),
        "bad set syntax": (["apply", small_town, "-o", tmp_path / "o.usda", "--set", "height"],
                           "expected PROCESSOR.PARAM=VALUE"),
        "unwritable": (["apply", small_town, "-o", locked / "sub" / "o.usda"], "permission denied"),
        "bad years": (["apply", small_town, "-o", tmp_path / "o.usda", "--years", "-5"], "years must be"),
    }


@pytest.mark.parametrize("case", ["missing", "not usd", "no meshes", "unknown processor", "bad set",
                                  "bad set syntax", "unwritable", "bad years"])
def test_bad_input_gives_one_clear_line_and_no_output(case, small_town, tmp_path, capsys, fake_plugins):
    import os

    if case == "unwritable" and os.geteuid() == 0:
        # root ignores permission bits; use a path below a regular file instead
        blocker = tmp_path / "blocker"
        blocker.write_text("")
        args, message = ["apply", small_town, "-o", blocker / "o.usda"], "cannot write"
    else:
        args, message = _bad_cases(tmp_path, small_town)[case]
    code, stdout, err = run_cli(args, capsys)
    assert code != 0
    lines = [ln for ln in err.splitlines() if ln.strip() and "broken" not in ln]
    assert len(lines) == 1, err
    assert lines[0].startswith("ruinkit: error:") and message in lines[0], err
    assert "Traceback" not in err
    assert not (tmp_path / "o.usda").exists() and not (tmp_path / "o_layers").exists()


def test_console_script_help_and_version():
    exe = [sys.executable, "-m", "ruinkit.cli"]
    for cmd in (["--help"], ["apply", "--help"], ["processors", "--help"], ["inspect", "--help"],
                ["validate", "--help"]):
        r = subprocess.run(exe + cmd, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and "usage:" in r.stdout, (cmd, r.stderr)
    r = subprocess.run(exe + ["--version"], capture_output=True, text=True, timeout=60)
    assert r.stdout.startswith("ruinkit ")

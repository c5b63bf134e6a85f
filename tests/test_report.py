"""The report: series read from the ruin agree with usd-core, costs come from the run record,
the page embeds plots and the contact sheet; bad input fails clearly."""

from __future__ import annotations

import base64
import html
import json
import re

import numpy as np
import pytest

from ruinkit.preview import sample_scenes


@pytest.fixture
def tiny(tmp_path):
    sample_scenes.tiny_ruin(tmp_path / "tiny.usda")
    record = {"seconds": 3.5, "steps": [
        {"processor": "fracture", "files": ["tiny_layers/fracture.usdc"], "kept": False, "seconds": 2.25, "peak_rss_mb": 310.0},
        {"processor": "collapse", "files": ["tiny_layers/collapse.usdc"], "kept": False, "seconds": 1.0, "peak_rss_mb": 280.5},
    ]}
    (tmp_path / "tiny.run.json").write_text(json.dumps(record))
    return tmp_path / "tiny.usda"


def test_series_match_the_stage(tiny):
    from pxr import UsdGeom

    from ruinkit.preview.frames import open_ruin, timeline_of
    from ruinkit.preview.report import collect

    stage = open_ruin(tiny)
    s = collect(stage, timeline_of(stage), steps=6)
    assert s.years == [0, 10, 20, 30, 40, 50]
    # fragments 1 and 3 break in years 10 and 30
    assert s.fragments_total == 4 and s.fallen_from == "breakYear"
    assert s.standing == [4, 3, 3, 2, 2, 2] and s.fallen == [0, 1, 1, 2, 2, 2]
    # they start to move at the break year and have moved by the next sample
    assert s.moved == [0, 0, 1, 1, 2, 2]
    # ivy length at year 50 (time code 48), straight from the curve's points
    pts = np.array(UsdGeom.BasisCurves(stage.GetPrimAtPath("/World/Ivy/Stems")).GetPointsAttr().Get(48.0))
    assert s.ivy_plants == 1
    assert s.ivy_length[-1] == pytest.approx(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    assert s.ivy_length[-1] > s.ivy_length[0]
    assert s.leaves == [6] * 6
    # moss: the mean of the coverage primvar at that time
    cov = np.array(UsdGeom.PrimvarsAPI(stage.GetPrimAtPath("/World/Building/MossWall")).GetPrimvar("ruin:moss").Get(48.0))
    assert s.moss_mean[-1] == pytest.approx(cov.mean()) and s.moss_mean[0] == 0
    assert s.moss_points == 8


def test_fallen_from_movement_without_break_years(tmp_path):
    from pxr import Usd

    from ruinkit import tokens
    from ruinkit.preview.frames import open_ruin, timeline_of
    from ruinkit.preview.report import collect

    sample_scenes.tiny_ruin(tmp_path / "t.usda")
    stage = Usd.Stage.Open(str(tmp_path / "t.usda"))
    for p in stage.Traverse():
        if p.HasAttribute(tokens.FRAGMENT_BREAK_YEAR):
            p.RemoveProperty(tokens.FRAGMENT_BREAK_YEAR)
    stage.GetRootLayer().Save()
    stage = open_ruin(tmp_path / "t.usda")
    s = collect(stage, timeline_of(stage), steps=6)
    assert s.fallen_from == "movement"
    # the fall starts at the break year and takes 5 years: moved more than 5 cm a bit after it
    assert s.fallen[0] == 0 and s.fallen[-1] == 2


def test_html_report_embeds_plots_sheet_and_costs(tiny, tmp_path):
    from ruinkit.errors import RuinkitError
    from ruinkit.preview.render import create_context
    from ruinkit.preview.report import report

    try:
        create_context().release()
        gl = True
    except RuinkitError:
        gl = False
    out = tmp_path / "report.html"
    report(tiny, out, steps=5)
    text = out.read_text()
    images = re.findall(r'<img alt="([^"]+)" src="data:image/png;base64,([^"]+)"', text)
    alts = [a for a, _ in images]
    assert {"fragments", "ivy", "moss", "trees", "cost"} <= set(alts)
    assert ("contact sheet" in alts) == gl
    for _, b64 in images:
        assert base64.b64decode(b64)[:8] == b"\x89PNG\r\n\x1a\n"
    assert "<td>fracture</td><td>2.25</td><td>310</td>" in text
    data = json.loads(html.unescape(re.search(r'id="ruinkit-report">(.*?)</script>', text, re.S).group(1)))
    assert data["fallen"][-1] == 2 and data["run_seconds"] == 3.5


def test_png_report(tiny, tmp_path):
    from ruinkit.preview.images import read_image, read_metadata
    from ruinkit.preview.report import report

    out = tmp_path / "plots.png"
    report(tiny, out, steps=3)
    assert read_metadata(out)["figures"] == ["fragments", "ivy", "moss", "trees", "cost"]
    assert read_image(out).shape[0] > 300


def test_report_without_run_record_says_so(tmp_path):
    from ruinkit.preview.report import report

    sample_scenes.tiny_ruin(tmp_path / "t.usda")
    out = tmp_path / "r.html"
    report(tmp_path / "t.usda", out, steps=3, sheet=False)
    text = out.read_text()
    assert "No run record" in text and "left out (--no-sheet)" in text


@pytest.mark.parametrize("argv, message", [
    (["-o", "{tmp}/r.pdf"], "unknown report type '.pdf'"),
    (["-o", "{tmp}/r.html", "--steps", "1"], "--steps must be at least 2"),
    (["-o", "{tmp}/blocker/r.html"], "cannot write"),
])
def test_report_bad_input(tiny, tmp_path, capsys, argv, message):
    from ruinkit.cli import main

    (tmp_path / "blocker").write_text("a file")
    rc = main(["report", str(tiny), *[a.replace("{tmp}", str(tmp_path)) for a in argv]])
    err = capsys.readouterr().err
    assert rc == 1 and message in err and err.count("\n") == 1
    assert not list(tmp_path.glob("r.*"))


def test_report_bad_run_record(tiny, tmp_path, capsys):
    from ruinkit.cli import main

    (tmp_path / "tiny.run.json").write_text("{not json")
    assert main(["report", str(tiny), "-o", str(tmp_path / "r.html"), "--no-sheet"]) == 1
    assert "run record" in capsys.readouterr().err

"""``ruinkit report``: the ruin over the years in numbers and plots, and what each processor cost.

Series, sampled at ``steps`` years evenly over the timeline:

- fragments standing / fallen: from ``ruin:fragment:breakYear`` (standing at year Y when the
  break year is absent, negative or later than Y); where no fragment has a break year, a
  fragment counts as fallen once its centroid moved more than 5 cm from year 0; the number
  that moved that far is shown beside it in any case (a fragment may break loose and stay);
- ivy: number of plants (BasisCurves prims), total stem length (metres of polyline between
  grown points) and leaves shown (PointInstancer instances with a non-zero scale);
- moss: mean coverage (the static mask at the material's year, see ``moss_mask``, or a
  float coverage primvar named moss) over all mesh corners or points that carry it, and the
  share of those above half coverage;
- trees: the trees discovery finds, and their mean scale relative to year 0;
- cost: seconds and peak memory per processor from the run record ``<stem>.run.json``.

The HTML page embeds the plots (matplotlib, base64 PNG) and a contact sheet rendered with
:mod:`ruinkit.preview.frames` (left out with a note where no OpenGL is available).
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ruinkit.errors import RuinkitError
from ruinkit.progress import Progress, ProgressCallback

FALLEN_DISTANCE = 0.05  # metres a fragment must move to count as fallen (without break years)


@dataclass
class Series:
    years: list[float]
    fragments_total: int = 0
    standing: list[int] = field(default_factory=list)
    fallen: list[int] = field(default_factory=list)
    fallen_from: str = "breakYear"
    moved: list[int] = field(default_factory=list)  # fragments more than 5 cm from their year-0 place
    ivy_plants: int = 0
    ivy_length: list[float] = field(default_factory=list)
    leaves: list[int] = field(default_factory=list)
    moss_mean: list[float] = field(default_factory=list)
    moss_half: list[float] = field(default_factory=list)
    moss_points: int = 0
    trees: int = 0
    tree_scale: list[float] = field(default_factory=list)
    steps: list[dict] = field(default_factory=list)  # processor costs from the run record
    run_seconds: float | None = None

    def as_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items()}


def _fragment_prims(stage):
    from ruinkit import tokens

    return [p for p in stage.Traverse() if p.HasAPI(tokens.FRAGMENT_API)]


def collect(stage, timeline, steps: int = 11, progress: ProgressCallback | None = None) -> Series:
    """Sample the series above at ``steps`` years."""
    from pxr import Usd, UsdGeom, UsdShade

    from ruinkit import tokens
    from ruinkit.preview import moss_mask
    from ruinkit.scene import discover

    if steps < 2:
        raise RuinkitError(f"--steps must be at least 2, not {steps}")
    years = [float(y) for y in np.linspace(0.0, timeline.years, steps)]
    s = Series(years)
    task = Progress(progress).task("report: reading the ruin", total=len(years))
    frags = _fragment_prims(stage)
    s.fragments_total = len(frags)
    breaks = []
    for p in frags:
        a = p.GetAttribute(tokens.FRAGMENT_BREAK_YEAR)
        breaks.append(float(a.Get()) if a and a.HasAuthoredValue() else -1.0)
    breaks = np.array(breaks)
    use_breaks = bool((breaks >= 0).any()) or not frags
    s.fallen_from = "breakYear" if use_breaks else "movement"
    curves, instancers, moss_attrs = [], [], []
    for prim in stage.Traverse():
        if prim.IsA(UsdGeom.BasisCurves):
            curves.append(UsdGeom.BasisCurves(prim))
        elif prim.IsA(UsdGeom.PointInstancer):
            instancers.append(UsdGeom.PointInstancer(prim))
        elif prim.IsA(UsdGeom.Mesh) and moss_mask.has_moss(prim):
            moss_attrs.append(prim)
    moss_mats = list(UsdShade.MaterialBindingAPI.ComputeBoundMaterials(moss_attrs)[0]) if moss_attrs else []
    s.ivy_plants = len(curves)
    leaf_instancers = [i for i in instancers if any(w in str(i.GetPath()).lower() for w in ("ivy", "leaf", "leaves"))]
    try:
        info = discover(stage)
        tree_paths = list(info.trees)
    except Exception:  # discovery is a heuristic; the report still shows the rest
        tree_paths = []
    trees = [stage.GetPrimAtPath(p) for p in tree_paths]
    s.trees = len(trees)
    cache0 = UsdGeom.XformCache(Usd.TimeCode(0))
    pos0 = np.array([np.array(cache0.GetLocalToWorldTransform(p))[3, :3] for p in frags]).reshape(-1, 3)
    scale0 = np.array([_scale(cache0.GetLocalToWorldTransform(p)) for p in trees])
    for y in years:
        tc = Usd.TimeCode(float(timeline.timecode(y)))
        cache = UsdGeom.XformCache(tc)
        pos = np.array([np.array(cache.GetLocalToWorldTransform(p))[3, :3] for p in frags]).reshape(-1, 3)
        moved = int((np.linalg.norm(pos - pos0, axis=1) > FALLEN_DISTANCE).sum()) if len(frags) else 0
        s.moved.append(moved)
        if use_breaks:
            standing = int(((breaks < 0) | (breaks > y)).sum())
        else:
            standing = s.fragments_total - moved
        s.standing.append(standing)
        s.fallen.append(s.fragments_total - standing)
        s.ivy_length.append(float(sum(_curve_length(c, tc) for c in curves)))
        s.leaves.append(int(sum(_shown_instances(i, tc) for i in leaf_instancers)))
        values = [v for prim, mat in zip(moss_attrs, moss_mats)
                  if (v := moss_mask.prim_coverage(prim, tc, mat)) is not None]
        values = np.concatenate(values) if values else np.zeros(0)
        s.moss_points = max(s.moss_points, len(values))
        s.moss_mean.append(float(values.mean()) if len(values) else 0.0)
        s.moss_half.append(float((values > 0.5).mean()) if len(values) else 0.0)
        if trees:
            cache = UsdGeom.XformCache(tc)
            sc = np.array([_scale(cache.GetLocalToWorldTransform(p)) for p in trees])
            s.tree_scale.append(float(np.mean(sc / np.where(scale0 > 0, scale0, 1))))
        else:
            s.tree_scale.append(1.0)
        task.advance()
    task.close()
    return s


def _scale(m) -> float:
    a = np.array(m)[:3, :3]
    return float(np.cbrt(abs(np.linalg.det(a))))


def _curve_length(curves, tc) -> float:
    pts = np.asarray(curves.GetPointsAttr().Get(tc) or [], float).reshape(-1, 3)
    counts = np.asarray(curves.GetCurveVertexCountsAttr().Get(tc) or [], int)
    if len(pts) < 2 or counts.sum() != len(pts):
        return 0.0
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    last = np.cumsum(counts)[:-1] - 1  # no segment from a curve's last point to the next curve
    seg[last] = 0.0
    return float(seg.sum())


def _shown_instances(inst, tc) -> int:
    idx = inst.GetProtoIndicesAttr().Get(tc)
    n = len(idx) if idx is not None else 0
    if not n:
        return 0
    mask = inst.ComputeMaskAtTime(tc)
    keep = np.asarray(mask, bool) if mask else np.ones(n, bool)
    scales = inst.GetScalesAttr().Get(tc)
    if scales is not None and len(scales) == n:
        keep &= np.abs(np.asarray(scales, float)).min(axis=1) > 1e-6
    return int(keep.sum())


def read_run_record(ruin: Path) -> dict | None:
    from ruinkit.pipeline import run_record_path

    path = run_record_path(Path(ruin))
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise RuinkitError(f"run record {path} is unreadable: {exc}") from None


# --------------------------------------------------------------------------------------------
# plots and page


def _fig_png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    return buf.getvalue()


def plots(s: Series) -> dict[str, bytes]:
    """{title: PNG bytes} of the report's plots."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = {}
    y = s.years
    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.stackplot(y, s.standing, s.fallen, labels=["standing", "broken loose"], colors=["#9a8f80", "#c0563f"])
    ax.plot(y, s.moved, color="#222222", linestyle="--", label="moved > 5 cm")
    ax.set_xlabel("year")
    ax.set_ylabel("fragments")
    ax.set_title(f"Fragments standing and fallen ({s.fragments_total} in all)")
    ax.legend(loc="upper right")
    out["fragments"] = _fig_png(fig)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.plot(y, s.ivy_length, color="#4a3b22", label="stem length (m)")
    ax.set_xlabel("year")
    ax.set_ylabel("stem length (m)")
    ax2 = ax.twinx()
    ax2.plot(y, s.leaves, color="#3d7a2a", linestyle="--", label="leaves")
    ax2.set_ylabel("leaves")
    ax.set_title(f"Ivy ({s.ivy_plants} plants)")
    fig.legend(loc="upper left", bbox_to_anchor=(0.12, 0.88))
    out["ivy"] = _fig_png(fig)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.plot(y, np.array(s.moss_mean) * 100, color="#5d7a2e", label="mean coverage")
    ax.plot(y, np.array(s.moss_half) * 100, color="#93a86a", linestyle="--", label="points over 50 %")
    ax.set_ylim(0, 100)
    ax.set_xlabel("year")
    ax.set_ylabel("%")
    ax.set_title(f"Moss ({s.moss_points} points carry coverage)")
    ax.legend(loc="upper left")
    out["moss"] = _fig_png(fig)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.plot(y, s.tree_scale, color="#2f5d3a")
    ax.set_xlabel("year")
    ax.set_ylabel("mean scale (year 0 = 1)")
    ax.set_title(f"Trees ({s.trees})")
    out["trees"] = _fig_png(fig)
    plt.close(fig)

    if s.steps:
        names = [st["processor"] for st in s.steps]
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(8, 3.2))
        a1.barh(names, [st.get("seconds", 0) for st in s.steps], color="#6a7fa0")
        a1.set_xlabel("seconds")
        a1.invert_yaxis()
        a2.barh(names, [st.get("peak_rss_mb", 0) for st in s.steps], color="#a07a6a")
        a2.set_xlabel("peak memory (MB)")
        a2.invert_yaxis()
        fig.suptitle("What each processor cost")
        out["cost"] = _fig_png(fig)
        plt.close(fig)
    return out


def _img(png: bytes, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(png).decode()}">'


def page(ruin: Path, s: Series, figures: dict[str, bytes], sheet: bytes | None, sheet_note: str) -> str:
    rows = "".join(
        f"<tr><td>{y:g}</td><td>{st}</td><td>{fa}</td><td>{mv}</td><td>{il:.1f}</td><td>{lv}</td>"
        f"<td>{mm * 100:.1f} %</td><td>{ts:.2f}</td></tr>"
        for y, st, fa, mv, il, lv, mm, ts in zip(s.years, s.standing, s.fallen, s.moved, s.ivy_length, s.leaves,
                                                 s.moss_mean, s.tree_scale))
    cost = ""
    if s.steps:
        cost_rows = "".join(
            f"<tr><td>{html.escape(st['processor'])}</td><td>{st.get('seconds', 0):.2f}</td>"
            f"<td>{st.get('peak_rss_mb', 0):.0f}</td><td>{'kept' if st.get('kept') else ''}</td></tr>"
            for st in s.steps)
        cost = (f"<h2>Cost</h2><table><tr><th>processor</th><th>seconds</th><th>peak MB</th><th></th></tr>"
                f"{cost_rows}</table><p>whole run: {s.run_seconds or 0:.1f} s</p>{_img(figures['cost'], 'cost')}")
    else:
        cost = "<h2>Cost</h2><p>No run record (<code>*.run.json</code>) beside the ruin.</p>"
    sheet_html = _img(sheet, "contact sheet") if sheet else f"<p>{html.escape(sheet_note)}</p>"
    figs = "".join(_img(figures[k], k) for k in ("fragments", "ivy", "moss", "trees"))
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>ruinkit report: {html.escape(ruin.name)}</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}}
img{{max-width:100%;margin:4px}} table{{border-collapse:collapse}} td,th{{padding:2px 10px;border-bottom:1px solid #ddd;text-align:right}}</style>
</head><body>
<h1>{html.escape(ruin.name)} over {s.years[-1]:g} years</h1>
<h2>Contact sheet</h2>{sheet_html}
<h2>Over the years</h2>{figs}
<table><tr><th>year</th><th>standing</th><th>fallen</th><th>moved</th><th>ivy (m)</th><th>leaves</th><th>moss</th><th>tree scale</th></tr>{rows}</table>
<p>Fallen counted from {html.escape(s.fallen_from)}.</p>
{cost}
<script type="application/json" id="ruinkit-report">{html.escape(json.dumps(s.as_dict()))}</script>
</body></html>
"""


def report(ruin: str | Path, output: str | Path, *, steps: int = 11, sheet: bool = True,
           progress: ProgressCallback | None = None) -> Series:
    """Write the report of ``ruin`` to ``output`` (.html page, or .png with the plots only)."""
    from ruinkit.layers import check_writable, write_text_atomic
    from ruinkit.preview.frames import open_ruin, timeline_of

    output = Path(output)
    if output.suffix.lower() not in (".html", ".htm", ".png"):
        raise RuinkitError(f"unknown report type {output.suffix or '(none)'!r} for {output.name}; use .html or .png")
    check_writable(output)
    stage = open_ruin(ruin)
    timeline = timeline_of(stage)
    s = collect(stage, timeline, steps, progress)
    record = read_run_record(Path(ruin))
    if record:
        s.steps = list(record.get("steps", []))
        s.run_seconds = record.get("seconds")
    figures = plots(s)
    if output.suffix.lower() == ".png":
        _write_png_grid(output, figures)
        return s
    sheet_png, note = None, ""
    if sheet:
        sheet_png, note = _contact_sheet(Path(ruin), timeline, progress)
    else:
        note = "Contact sheet left out (--no-sheet)."
    write_text_atomic(output, page(Path(ruin), s, figures, sheet_png, note))
    return s


def _contact_sheet(ruin: Path, timeline, progress) -> tuple[bytes | None, str]:
    import tempfile

    from ruinkit.preview.frames import render

    years = [y for y in (0.0, 10.0, 25.0, 50.0) if y <= timeline.years]
    if len(years) < 4:
        years = [float(y) for y in np.linspace(0, timeline.years, 4)]
    with tempfile.TemporaryDirectory(prefix="ruinkit-report-") as tmp:
        out = Path(tmp) / "sheet.png"
        try:
            render(ruin, out, frames=years, size=(480, 270), samples=4, progress=progress)
        except RuinkitError as exc:
            return None, f"No contact sheet: {exc}"
        return out.read_bytes(), ""


def _write_png_grid(output: Path, figures: dict[str, bytes]) -> None:
    from ruinkit.preview.images import write_image

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image as mpimg

    imgs = [(mpimg.imread(io.BytesIO(b), format="png")[..., :3] * 255).astype(np.uint8) for b in figures.values()]
    cols = 2
    rows = math.ceil(len(imgs) / cols)
    h = max(i.shape[0] for i in imgs)
    w = max(i.shape[1] for i in imgs)
    grid = np.full((rows * h, cols * w, 3), 255, np.uint8)
    for k, im in enumerate(imgs):
        r, c = divmod(k, cols)
        grid[r * h:r * h + im.shape[0], c * w:c * w + im.shape[1]] = im
    write_image(output, grid, {"figures": list(figures)})

"""Preview renders: a known scene lands where the camera looks, in the expected colours; contact
sheet labels match their time codes; ivy, leaves and moss reach the renderer; bad input fails
with one clear line."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ruinkit.preview import font, sample_scenes


@pytest.fixture(scope="module")
def gl_ok():
    from ruinkit.errors import RuinkitError
    from ruinkit.preview.render import create_context

    try:
        create_context().release()
    except RuinkitError as exc:
        pytest.skip(f"no headless OpenGL here: {exc}")


@pytest.fixture
def cube(tmp_path):
    sample_scenes.lit_cube(tmp_path / "cube.usda")
    return tmp_path / "cube.usda"


@pytest.fixture
def tiny(tmp_path):
    sample_scenes.tiny_ruin(tmp_path / "tiny.usda")
    return tmp_path / "tiny.usda"


def _project(view, aspect, point, size):
    """Pixel (x, y from the top) of a world point through a View, independent of the renderer."""
    p = view.projection(aspect) @ view.view @ np.append(point, 1.0)
    ndc = p[:3] / p[3]
    w, h = size
    return (ndc[0] + 1) / 2 * w, (1 - ndc[1]) / 2 * h


def _red(img):
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 2 * g + 20) & (r > 2 * b + 20)


def test_lit_cube_through_scene_camera(gl_ok, cube, tmp_path):
    from ruinkit.preview.frames import render
    from ruinkit.preview.images import read_image

    out = tmp_path / "cube.png"
    render(cube, out, time=0, camera="/World/Cam", size="320x180", samples=4)
    img = read_image(out)
    assert img.shape == (180, 320, 3)
    red = _red(img)
    ys, xs = np.nonzero(red)
    # the camera looks at the cube's centre: the red blob sits in the middle of the picture
    assert red.sum() > 0.03 * red.size
    assert abs(xs.mean() - 160) < 12 and abs(ys.mean() - 90) < 12
    assert red[90, 160]
    # a sky above, neutral grey ground below
    sky = img[35, 300].astype(int)
    assert sky[2] > sky[0] and not _red(img[35:36, 300:301]).any()
    ground = img[170, 40].astype(int)
    assert ground.max() - ground.min() < 30 and 100 < ground.mean() < 230
    # lit faces of the cube differ from each other (shading, not a flat silhouette)
    reds = img[red][:, 0]
    assert reds.max() - reds.min() > 25


def test_auto_framing_and_shadow(gl_ok, cube, tmp_path):
    from ruinkit.preview.frames import FrameRenderer, open_ruin

    stage = open_ruin(cube)
    fr = FrameRenderer(stage, (320, 180), samples=0, frame_years=[0.0])
    try:
        frame = fr.frame(0.0, label=False)
        view = fr.view(0.0)
        data = fr.read(0.0)
    finally:
        fr.close()
    img = frame.image
    # the 10 m plane fills most of the picture, the cube is at its middle
    sky = np.abs(img.astype(int) - np.array([int(round(c * 255)) for c in (0.74, 0.80, 0.86)])).sum(axis=2) < 6
    cols = np.nonzero((~sky).any(axis=0))[0]
    assert cols.max() - cols.min() > 0.6 * 320
    cx, cy = _project(view, 320 / 180, np.array([0, 0, 0.5]), (320, 180))
    assert _red(img)[int(cy), int(cx)]
    # the ground behind the cube along the light is darker than the ground in front of it
    light = data.light.direction
    assert np.allclose(light, [0.296, -0.5, -0.814], atol=0.01)  # the stage's DistantLight
    inside = np.array([0.0, -0.2, 0.95])  # a point in the cube: the ground behind it along the light is in shadow
    shadow_pt = inside + light * (inside[2] / -light[2])
    lit_pt = np.array([2.0, -0.5, 0.0])  # its light path misses the cube
    sx, sy = _project(view, 320 / 180, shadow_pt, (320, 180))
    lx, ly = _project(view, 320 / 180, lit_pt, (320, 180))
    assert img[int(sy), int(sx)].mean() < img[int(ly), int(lx)].mean() - 25


def test_contact_sheet_labels_match_time_codes(gl_ok, tiny, tmp_path):
    from ruinkit.preview.frames import GAP, label_scale, render, year_label
    from ruinkit.preview.images import read_image, read_metadata

    out = tmp_path / "sheet.png"
    result = render(tiny, out, frames="0,10,25,50", size="200x112", samples=0)
    assert result.years == [0, 10, 25, 50]
    img = read_image(out)
    meta = read_metadata(out)
    end = sample_scenes.SECONDS * sample_scenes.FPS
    assert meta["timeCodes"] == pytest.approx([y * end / sample_scenes.YEARS for y in (0, 10, 25, 50)])
    assert [t["label"] for t in meta["tiles"]] == ["year 0", "year 10", "year 25", "year 50"]
    tiles = []
    for t in meta["tiles"]:
        scale = label_scale(t["height"])
        mask = font.label_mask(year_label(t["year"]), scale)
        gx, gy = t["x"] + GAP + 2 * scale, t["y"] + GAP + 2 * scale
        region = img[gy:gy + mask.shape[0], gx:gx + mask.shape[1]]
        assert np.array_equal(region.min(axis=2) > 128, mask), t["label"]
        tiles.append(img[t["y"]:t["y"] + t["height"], t["x"]:t["x"] + t["width"]].astype(int))
    # the ruin changes: year 50 differs from year 0 in many pixels (fallen fragments, moss)
    changed = (np.abs(tiles[0] - tiles[3]).sum(axis=2) > 30).sum()
    assert changed > 100


def test_frames_count_spreads_over_timeline(tiny):
    from ruinkit.preview.frames import open_ruin, parse_frames, timeline_of

    tl = timeline_of(open_ruin(tiny))
    assert parse_frames("3", tl) == [0.0, 25.0, 50.0]
    assert parse_frames("0,12.5", tl) == [0.0, 12.5]


def test_label_mask_distinguishes_years():
    assert font.label_mask("year 25", 2).shape == (14, 7 * 12 - 2)
    assert not np.array_equal(font.label_mask("year 25", 1), font.label_mask("year 26", 1))
    assert font.supported("year 12.5")


def test_scene_data_reads_ivy_leaves_moss_and_textures(tiny):
    from pxr import Usd, UsdGeom

    from ruinkit.preview.frames import open_ruin
    from ruinkit.preview.scene_data import SceneReader

    stage = open_ruin(tiny)
    reader = SceneReader(stage)
    tc = 48.0
    data = reader.read(tc)
    # ivy: the stem's points and widths as authored at that time
    (stem,) = data.curves
    curves = UsdGeom.BasisCurves(stage.GetPrimAtPath("/World/Ivy/Stems"))
    assert np.allclose(stem.points, np.array(curves.GetPointsAttr().Get(tc)), atol=1e-6)
    assert np.allclose(stem.widths, np.array(curves.GetWidthsAttr().Get(tc)), atol=1e-7)
    # leaves: one quad per instance, centred on the instancer's positions of that time
    leaves = [m for m in data.all_meshes() if m.instanced]
    assert len(leaves) == 1 and len(leaves[0].triangles) == 6 * 2
    centres = leaves[0].points.reshape(6, 4, 3).mean(axis=1)
    positions = np.array(UsdGeom.PointInstancer(stage.GetPrimAtPath("/World/Ivy/Leaves")).GetPositionsAttr().Get(tc))
    assert np.allclose(centres, positions, atol=1e-5)
    # prototypes are drawn only through the instancer
    assert not any(m.path == "/World/Ivy/Leaves/Prototypes/Leaf" for m in data.meshes)
    # moss: the mossy wall gets greener over the years (time-sampled displayColor / ruin:moss)
    def wall_color(t):
        (wall,) = [m for m in reader.read(t).meshes if m.path == "/World/Building/MossWall"]
        return wall.corner_colors.reshape(-1, 3).mean(axis=0)

    c0, c50 = wall_color(0.0), wall_color(48.0)
    assert c50[1] - c50[0] > c0[1] - c0[0] + 0.05
    # texture: the checker wall has its resolved texture and per-corner st
    (tex,) = [m for m in data.meshes if m.path == "/World/Building/TexturedWall"]
    assert tex.texture and tex.texture.endswith("checker.png") and tex.corner_uvs.shape == (12, 3, 2)
    # fragments: the falling one moved with its collapse ops, the source wall is inactive
    (f1,) = [m for m in data.meshes if m.path.endswith("frag_0001")]
    world = np.array(UsdGeom.Xformable(stage.GetPrimAtPath(f1.path)).ComputeLocalToWorldTransform(Usd.TimeCode(tc)))
    local = np.array(UsdGeom.Mesh(stage.GetPrimAtPath(f1.path)).GetPointsAttr().Get())
    assert np.allclose(f1.points, local @ world[:3, :3] + world[3, :3], atol=1e-6)
    assert not any(m.path == "/World/Building/Wall" for m in data.meshes)


def test_textured_wall_shows_its_texture(gl_ok, tiny, tmp_path):
    from ruinkit.preview.frames import FrameRenderer, open_ruin

    fr = FrameRenderer(open_ruin(tiny), (320, 180), samples=0)
    try:
        img = fr.frame(0.0, label=False).image.astype(int)
    finally:
        fr.close()
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    blue = (b > r + 40) & (b > g + 20)
    yellow = (r > b + 60) & (g > b + 40)
    assert blue.sum() > 20 and yellow.sum() > 20


def test_video_gif(gl_ok, tiny, tmp_path):
    import imageio.v2 as imageio

    from ruinkit.preview.frames import render

    out = tmp_path / "ruin.gif"
    result = render(tiny, None, video=out, frames="3", size="96x64", samples=0)
    assert result.frames == 3
    frames = imageio.mimread(out)
    assert len(frames) == 3 and frames[0].shape[:2] == (64, 96)


@pytest.mark.parametrize("argv, message", [
    (["--time", "80"], "outside the ruin's timeline"),
    (["--time", "-1"], "outside the ruin's timeline"),
    (["--frames", "0,99"], "outside the ruin's timeline"),
    (["--frames", "zero"], "--frames takes"),
    (["--camera", "/World/Nope"], "camera '/World/Nope' not found"),
    (["--camera", "/World/Ground"], "not a UsdGeom.Camera"),
    (["--size", "big"], "--size takes"),
])
def test_render_bad_options(tiny, tmp_path, capsys, argv, message):
    from ruinkit.cli import main

    rc = main(["render", str(tiny), "-o", str(tmp_path / "x.png"), *argv])
    err = capsys.readouterr().err
    assert rc == 1 and message in err and err.count("\n") == 1
    assert not (tmp_path / "x.png").exists()


def test_render_bad_paths(tmp_path, tiny, capsys):
    from ruinkit.cli import main

    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    cases = [
        (["render", str(tiny), "-o", str(blocker / "x.png")], "cannot write"),
        (["render", str(tiny), "-o", str(tmp_path / "x.bmpx")], "unknown output type"),
        (["render", str(tiny), "--video", str(tmp_path / "x.avi")], "unknown output type"),
        (["render", str(tmp_path / "missing.usda"), "-o", str(tmp_path / "x.png")], "scene not found"),
        (["render", str(tiny)], "nothing to write"),
    ]
    empty = tmp_path / "empty.usda"
    empty.write_text("#usda 1.0\n")
    cases.append((["render", str(empty), "-o", str(tmp_path / "e.png")], "nothing to render"))
    for argv, message in cases:
        rc = main(argv)
        err = capsys.readouterr().err
        assert rc == 1 and message in err, (argv, err)
    assert not list(tmp_path.glob("*.png"))


def test_cli_render_writes_png(gl_ok, tiny, tmp_path, capsys):
    from ruinkit.cli import main
    from ruinkit.preview.images import read_metadata

    out = tmp_path / "one.png"
    assert main(["render", str(tiny), "--time", "25", "--size", "160x90", "-o", str(out)]) == 0
    assert read_metadata(out)["years"] == [25.0]
    assert "wrote" in capsys.readouterr().out
    assert math.isclose(read_metadata(out)["timeCodes"][0], 24.0)


def test_thinning_keeps_covered_area_of_subpixel_instances():
    from ruinkit.preview.render import thin_instances

    n = 30000  # (sets from 256 instances are thinned)
    mats = np.tile(np.eye(4), (n, 1, 1))
    mats[:, 3, :3] = np.random.default_rng(0).uniform(-1, 1, (n, 3)) + [0, 0, 100]
    eye = np.zeros(3)
    # 1 cm leaves 100 m away at 1000 px per unit of distance: 0.2 px each
    kept = thin_instances(mats, 0.01, eye, 1000.0)
    scales = np.cbrt(np.abs(np.linalg.det(kept[:, :3, :3])))
    assert len(kept) == n // 16 + (n % 16 > 0)
    assert np.sum(scales ** 2) == pytest.approx(n, rel=1e-3)  # same area
    assert np.allclose(kept[:, 3, :3], mats[::16, 3, :3])  # at instance places
    # big enough on screen, or few: drawn in full
    assert len(thin_instances(mats, 1.0, eye, 1000.0)) == n
    assert len(thin_instances(mats[:100], 0.01, eye, 1000.0)) == 100

"""Property-based meshes through every installed processor (hypothesis).

Each example is a scene with one building whose wall is a generated mesh: triangle soups,
polygons, slivers, duplicate and unused points, degenerate and inverted faces, tiny and large
scales, open and closed shells, and broken topology (bad counts, out-of-range indices). Every
example must end in a ruin whose layers are all finite, or a one-line RuinkitError that names
the problem -- never another exception, a processor's caught bug, or a changed input.

The default run draws a small set; ``pytest -m slow tests/test_hostile_meshes.py`` draws 1,000.
"""

from __future__ import annotations

import hashlib
import os
import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ruinkit
from ruinkit.errors import RuinkitError
from ruinkit.timeline import Timeline

from hostile_scenes import CHEAP, assert_finite_layer, box, mesh_scene

KINDS = ("soup", "bigsoup", "polygons", "box", "sliver", "plane", "duplicate", "broken")


@st.composite
def meshes(draw):
    kind = draw(st.sampled_from(KINDS))
    seed = draw(st.integers(0, 2**32 - 1))
    scale = draw(st.sampled_from((1e-3, 0.05, 1.0, 3.0, 40.0, 400.0)))
    rng = np.random.default_rng(seed)
    if kind == "box":
        pts, counts, idx = box((0, 0, 0), tuple(rng.uniform(0.01, 1.0, 3) * scale))
        pts = np.asarray(pts, float)
        if rng.random() < 0.5:  # inverted winding
            idx = [i for q in np.reshape(idx, (-1, 4)) for i in q[::-1]]
        if rng.random() < 0.5:  # open: drop some faces
            keep = rng.random(6) < 0.6
            counts = [4] * int(keep.sum()) or [4]
            idx = [i for q, k in zip(np.reshape(idx, (-1, 4)), keep) if k for i in q] or idx[:4]
        return kind, pts, counts, list(idx)
    n = int(draw(st.integers(100, 400) if kind == "bigsoup" else st.integers(3, 60)))
    pts = rng.normal(size=(n, 3)) * scale
    if kind == "plane":
        pts[:, 1] = 0.0
    if kind == "sliver":
        pts[:, 1:] *= rng.choice([0.0, 1e-9, 1e-5])
    if kind == "duplicate":
        pts[rng.integers(0, n, n // 2)] = pts[0]
    pts[:, 2] += abs(pts[:, 2].min()) if rng.random() < 0.7 else 0.0
    faces = int(draw(st.integers(100, 600) if kind == "bigsoup" else st.integers(1, 80)))
    if kind in ("soup", "bigsoup", "sliver", "plane", "duplicate"):
        counts = [3] * faces
    else:
        counts = list(rng.integers(3, 9, faces))
    idx = list(rng.integers(0, n, int(np.sum(counts))))
    if kind == "broken":
        what = rng.integers(0, 5)
        if what == 0:
            idx[rng.integers(0, len(idx))] = n + int(rng.integers(0, 1000))  # out of range
        elif what == 1:
            idx[rng.integers(0, len(idx))] = -1
        elif what == 2:
            counts[rng.integers(0, len(counts))] = int(rng.integers(0, 3))  # 0, 1 or 2 corners
        elif what == 3:
            idx = idx[: max(0, len(idx) - int(rng.integers(1, 4)))]  # counts sum != indices
        else:
            counts = [int(c) for c in counts] + [-3]
    return kind, pts, counts, idx


def _finite_layers(out):
    from pxr import Sdf

    folder = out.parent / f"{out.stem}_layers"
    for f in sorted(folder.glob("*.usd*")):
        layer = Sdf.Layer.OpenAsAnonymous(str(f))
        assert_finite_layer(layer, f.name)


def check_mesh(tmp_path, mesh, seed):
    kind, pts, counts, idx = mesh
    scene = mesh_scene(tmp_path / "scene.usda", pts, counts, idx)
    digest = hashlib.sha256(scene.read_bytes()).hexdigest()
    out = tmp_path / "out" / "r.usda"
    try:
        ruinkit.apply(scene, out, seed=seed, timeline=Timeline(5, 1, 4), settings=CHEAP)
    except RuinkitError as exc:
        msg = str(exc)
        assert "\n" not in msg and msg.strip(), msg
        assert not re.search(r"failed: \w+(Error|Exception)", msg), f"{kind}: a caught bug, not a message: {msg}"
        assert not out.exists()
        outcome = "refused"
    else:
        from pxr import Usd

        stage = Usd.Stage.Open(str(out))
        assert stage.GetEndTimeCode() == 4
        _finite_layers(out)
        outcome = "ruin"
    assert hashlib.sha256(scene.read_bytes()).hexdigest() == digest, "the base scene changed"
    return outcome


_COMMON = dict(deadline=None, database=None, derandomize=True,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                      HealthCheck.data_too_large])


@settings(max_examples=24, **_COMMON)
@given(mesh=meshes(), seed=st.integers(0, 2**63 - 1))
def test_random_meshes_through_every_processor(tmp_path_factory, mesh, seed):
    check_mesh(tmp_path_factory.mktemp("mesh"), mesh, seed)


@pytest.mark.slow
def test_random_meshes_through_every_processor_thorough(tmp_path_factory, request):
    if "slow" not in (request.config.getoption("-m") or ""):
        pytest.skip("1,000 examples (about 10 minutes on 2 cores): run with -m slow")
    outcomes = {"ruin": 0, "refused": 0}

    @settings(max_examples=int(os.environ.get("RUINKIT_MESH_EXAMPLES", 1000)), **_COMMON)
    @given(mesh=meshes(), seed=st.integers(0, 2**63 - 1))
    def examples(mesh, seed):
        outcomes[check_mesh(tmp_path_factory.mktemp("mesh"), mesh, seed)] += 1

    examples()
    print(f"\nrandom meshes: {outcomes['ruin']} ruins, {outcomes['refused']} clear refusals")


def test_overlapping_soup_that_overflowed_mujocos_arena(tmp_path):
    """Found by the thorough run: 116 fragments of a 229-triangle soup, all overlapping, made
    more contacts than collapse's MuJoCo arena estimate ("mj_stackAlloc: out of memory")."""
    data = np.load(os.path.join(os.path.dirname(__file__), "hostile_collapse_arena_overflow.npz"))
    mesh = ("bigsoup", data["points"], list(data["counts"]), list(data["indices"]))
    assert check_mesh(tmp_path, mesh, 0) == "ruin"

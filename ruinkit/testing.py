"""pytest fixtures for ruinkit and its plugin authors (loaded through the ``pytest11`` entry point).

Fixtures:

``ruin_stage``
    A fresh in-memory stage, Z up, metres, with a ``/World`` default prim.
``assert_valid_usd``
    ``assert_valid_usd(stage_or_path)`` fails on any pxr.UsdValidation error.
``assert_base_untouched``
    ``snapshot = assert_base_untouched(paths)`` ... ``snapshot.check()``: the files' bytes are
    unchanged.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest


@pytest.fixture
def ruin_stage():
    import ruinkit  # noqa: F401  (registers the schema before the first stage)
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    world = UsdGeom.Xform.Define(stage, "/World").GetPrim()
    stage.SetDefaultPrim(world)
    return stage


@pytest.fixture
def assert_valid_usd():
    def check(stage_or_path, allow=()):
        import ruinkit  # noqa: F401
        from pxr import Usd

        from ruinkit.validation import validate_stage

        stage = stage_or_path if isinstance(stage_or_path, Usd.Stage) else Usd.Stage.Open(str(stage_or_path))
        errors = [f for f in validate_stage(stage) if f.severity == "error" and f.validator not in allow]
        assert not errors, "USD validation errors:\n" + "\n".join(map(str, errors))

    return check


class _Snapshot:
    def __init__(self, paths):
        self.digests = {Path(p): hashlib.sha256(Path(p).read_bytes()).hexdigest() for p in paths}

    def check(self):
        for path, digest in self.digests.items():
            assert hashlib.sha256(path.read_bytes()).hexdigest() == digest, f"{path} was modified"


@pytest.fixture
def assert_base_untouched():
    return _Snapshot

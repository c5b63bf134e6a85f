"""Optional nicer stills through Blender (``--engine workbench|eevee|cycles``).

Blender 5.0 as a Python module (``bpy``) is GPL-3 and lives in a venv of its own (``make
interop`` creates ``.venv-blender``; or point ``RUINKIT_BLENDER_PYTHON`` at a Python with
bpy 5.0): ruinkit only runs :mod:`ruinkit.preview.blender_script` in it as a subprocess and
never imports bpy. The camera and sun are the ones the default renderer would use, so both
engines frame the ruin the same way.
"""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from ruinkit.errors import RuinkitError

ENGINES = ("workbench", "eevee", "cycles")
SCRIPT = Path(__file__).resolve().parent / "blender_script.py"


def blender_python() -> Path:
    env = os.environ.get("RUINKIT_BLENDER_PYTHON")
    candidates = [Path(env)] if env else [Path(__file__).resolve().parents[2] / ".venv-blender" / "bin" / "python"]
    for c in candidates:
        if c.exists():
            return c
    raise RuinkitError("the Blender engines need Blender 5.0's bpy in its own venv: run `make interop` "
                       "or set RUINKIT_BLENDER_PYTHON")


def render_blender(ruin: Path, timecodes, views, size, engine: str, samples: int, sun) -> list[np.ndarray]:
    """Render ``ruin`` at each time code through Blender; (h, w, 3) uint8 images."""
    from ruinkit.preview.images import read_image

    if engine not in ENGINES:
        raise RuinkitError(f"unknown engine {engine!r}; use gl or one of {', '.join(ENGINES)}")
    python = blender_python()
    with tempfile.TemporaryDirectory(prefix="ruinkit-blender-") as tmp:
        images = []
        # one Blender process per distinct camera (a scene camera may move); usually one
        groups: dict[bytes, list[int]] = {}
        for k, v in enumerate(views):
            groups.setdefault(np.asarray(v.view).tobytes(), []).append(k)
        outputs = [str(Path(tmp) / f"frame_{k:04d}.png") for k in range(len(timecodes))]
        for ks in groups.values():
            view = views[ks[0]]
            job = {"ruin": str(Path(ruin).resolve()), "frames": [float(timecodes[k]) for k in ks],
                   "outputs": [outputs[k] for k in ks], "width": int(size[0]), "height": int(size[1]),
                   "engine": engine, "samples": int(samples),
                   "camera_to_world": np.linalg.inv(view.view).tolist(), "fovy": float(view.fovy),
                   "near": float(view.near), "far": float(view.far),
                   "sun": None if sun is None else [float(x) for x in sun]}
            job_path = Path(tmp) / "job.json"
            job_path.write_text(json.dumps(job))
            proc = subprocess.run([str(python), str(SCRIPT), str(job_path)], capture_output=True, text=True)
            if proc.returncode != 0:
                tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
                raise RuinkitError(f"Blender failed: {tail[0]}")
        for out in outputs:
            if not Path(out).exists():
                raise RuinkitError(f"Blender wrote no picture for {Path(out).name}")
            images.append(read_image(out))
        return images

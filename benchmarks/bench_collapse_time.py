"""Where the collapse's time goes on the sample town: its processor split into the client side
(reading the stage, authoring the bake, rubble heaps, the physics layer) and each physics
world's simulation, wall and CPU seconds, falls per pool size; optionally side by side with
another checkout's collapse plugin (``--against``).

    .venv/bin/python benchmarks/bench_collapse_time.py [--ruin RUIN.usda] [--against /work/main] [--include PAT]
    .venv/bin/python benchmarks/bench_collapse_time.py --step-floor

``--ruin``: a ruin of the town whose layers folder has a fracture layer (else the town is
fractured first, not counted). Runs in one process (``jobs=1``), so the worlds' seconds add
up; with ``--jobs 2`` the processor's wall is the client side plus about the largest world
(or half their sum). ``--step-floor``: what one MuJoCo step costs in the town's largest world
with one body awake, with the first pool (32 slots) and with the full pool (1,024 singles and
the compounds): the cost every parked slot adds (simulate.TieredWorld). Figures depend on the
machine and on what else runs on it: compare only runs made side by side.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TOWN = REPO / "samples" / "town" / "town.usda"


def _fractured(ruin: Path | None, tmp: Path) -> Path:
    """A copy of a fractured town ruin (only its fracture layer) to re-run the collapse over."""
    import ruinkit
    from ruinkit.pipeline import layers_dir

    out = tmp / "town.ruin.usda"
    if ruin is None:
        t0 = time.perf_counter()
        ruinkit.apply(TOWN, out, only=["fracture"], jobs=1)
        print(f"town fracture (not counted): {time.perf_counter() - t0:.1f} s", flush=True)
        return out
    src = layers_dir(Path(ruin))
    (tmp / layers_dir(out).name).mkdir()
    shutil.copy(src / "fracture.usdc", layers_dir(out) / "fracture.usdc")
    shutil.copy(ruin, out)
    return out


def measure(ruin: Path | None, include=()) -> dict:
    """The town's collapse in this process: the processor's seconds and each world's."""
    import ruinkit
    import ruinkit_collapse
    from ruinkit_collapse import core

    worlds = []

    def timed(tasks):
        c0, t0 = time.process_time(), time.perf_counter()
        out = core.collapse_block(tasks)
        worlds.append({"world": tasks[0].path.rsplit("/", 1)[-1], "buildings": len(tasks),
                       "fragments": int(sum(len(t.centres) for t in tasks)),
                       "fell": int(sum((r.break_year >= 0).sum() for r in out)),
                       "falls": int(sum(len(r.events) for r in out)),
                       "seconds": time.perf_counter() - t0, "cpu": time.process_time() - c0})
        return out

    with tempfile.TemporaryDirectory() as tmp:
        out = _fractured(ruin, Path(tmp))
        ruinkit_collapse.collapse_block = timed
        c0, t0 = time.process_time(), time.perf_counter()
        res = ruinkit.apply(TOWN, out, only=["collapse"], jobs=1, include=include)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        step = [s for s in res.steps if s.processor == "collapse"][0]
        import hashlib

        from ruinkit.pipeline import layers_dir

        digest = {p.name: hashlib.sha256(p.read_bytes()).hexdigest()[:12]
                  for p in sorted(layers_dir(out).glob("collapse*.usdc"))}
    sim_s = sum(w["seconds"] for w in worlds)
    sim_c = sum(w["cpu"] for w in worlds)
    return {"apply": wall, "applyCpu": cpu, "processor": step.seconds, "processorCpu": step.cpu_seconds,
            "clientSide": step.seconds - sim_s, "clientSideCpu": step.cpu_seconds - sim_c,
            "worlds": worlds, "sha256": digest, "load": os.getloadavg()[0]}


def step_floor(ruin: Path | None) -> None:
    """Per-step cost of the town's largest world with one body awake, small and full pool."""
    import numpy as np

    import ruinkit
    import ruinkit_collapse
    from ruinkit_collapse import simulate
    from ruinkit_collapse.core import merge

    got = []

    def keep(tasks):
        got.append(tasks)
        raise RuntimeError("benchmark: tasks kept, nothing simulated")

    with tempfile.TemporaryDirectory() as tmp:
        out = _fractured(ruin, Path(tmp))
        ruinkit_collapse.collapse_block = keep
        ruinkit.apply(TOWN, out, only=["collapse"], jobs=1, retries=0)
    t = merge(max(got, key=lambda ts: sum(len(x.centres) for x in ts)))
    n = len(t.centres)
    w = simulate.BlockWorld(t.shapes, t.centres, t.up, t.ground_h, t.sim, t.terrain)
    pose_rot = np.repeat(np.eye(3)[None], n, 0)
    top = int(np.argmax(t.centres @ t.up))
    w.s.rest_time, w.s.rest_speed = 1e9, -1.0  # one body falls for the full maxFallSeconds
    for label in ("first pool", "full pool"):
        if label == "full pool":
            w._grow(simulate.POOL_SINGLES, {4: simulate.POOL_COMPOUNDS, 16: simulate.POOL_COMPOUNDS,
                                            64: simulate.POOL_COMPOUNDS})
        c0 = time.process_time()
        f = w.fall(t.centres, pose_rot, [simulate.Body(np.array([top]), np.array([1.0, 0.0, 0.5]))], np.ones(n, bool))
        dt = time.process_time() - c0
        print(f"  largest world ({n} fragments), {label} ({len(w.caps)} slots): one body, {f.steps} steps, "
              f"{dt / f.steps * 1e3:.3f} ms CPU per step")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ruin", type=Path, help="a town ruin with a fracture layer (default: fracture first)")
    ap.add_argument("--against", type=Path, help="another checkout: its collapse plugin, measured right after")
    ap.add_argument("--include", action="append", default=[], metavar="PATTERN",
                    help="only these buildings (fnmatch on the prim path, as ruinkit apply --include)")
    ap.add_argument("--step-floor", action="store_true")
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # one measurement as JSON
    args = ap.parse_args(argv)
    if args.step_floor:
        step_floor(args.ruin)
        return 0
    if args.json:
        print(json.dumps(measure(args.ruin, args.include)))
        return 0
    runs = {"this checkout": REPO}
    if args.against:
        runs[f"{args.against}"] = args.against.resolve()
    got = {}
    for label, root in runs.items():
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(root / "plugins"), str(REPO), str(REPO / "plugins")]))
        cmd = [sys.executable, str(Path(__file__).resolve()), "--json"]
        cmd += ["--ruin", str(args.ruin)] if args.ruin else []
        cmd += [x for pat in args.include for x in ("--include", pat)]
        res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        got[label] = json.loads(res.stdout.strip().splitlines()[-1])
    for label, m in got.items():
        print(f"{label}: town collapse in one process, load {m['load']:.1f} after it")
        print(f"  processor {m['processor']:.1f} s wall / {m['processorCpu']:.1f} s CPU; client side "
              f"(read, author, heaps, physics layer) {m['clientSide']:.1f} s / {m['clientSideCpu']:.1f} s; "
              f"layers {m['sha256']}")
        for w in m["worlds"]:
            print(f"  world {w['world']:12s} {w['buildings']} buildings {w['fragments']:6d} fragments "
                  f"{w['fell']:6d} fell: {w['seconds']:6.1f} s wall, {w['cpu']:6.1f} s CPU")
        share = max(max(w["cpu"] for w in m["worlds"]), sum(w["cpu"] for w in m["worlds"]) / 2)
        print(f"  with --jobs 2 on a quiet 2-core box about {m['clientSideCpu'] + share:.0f} s: client side + "
              f"max(largest world, half the worlds), CPU seconds")
    if len(got) == 2:
        (a, ma), (b, mb) = got.items()
        print(f"ratio {b} / {a}: processor CPU {mb['processorCpu'] / ma['processorCpu']:.2f}x, client side "
              f"{mb['clientSideCpu'] / max(ma['clientSideCpu'], 1e-9):.2f}x, worlds "
              f"{sum(w['cpu'] for w in mb['worlds']) / sum(w['cpu'] for w in ma['worlds']):.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Speed of the nature processors (ivy, moss, trees) on a finished ruin, per processor, in wall
and CPU seconds, optionally side by side with another checkout of ruinkit.

    .venv/bin/python benchmarks/bench_nature.py RUIN.usda [--baseline DIR] [--rounds N]
                                                [--only ivy,moss,trees] [--scene BASE.usda]

RUIN is a ruin made by ``ruinkit apply`` (fracture and collapse done: its layers folder beside
it). Each round copies it to a temporary folder and re-runs ``--only ivy,moss,trees`` there
(fracture and collapse kept, never re-run) in a child process, once with this checkout and,
with ``--baseline DIR`` (another checkout, e.g. ``git archive <commit> | tar -x -C DIR``), once
with that one, alternately, so both see the same load. Printed per run: each processor's wall
seconds (the run record's step ``seconds``) and CPU seconds (``cpu_seconds``, where the checkout
writes it), of those wall seconds the core's shared read of the standing geometry that the
first of them pays for all three (``shared_seconds``; "own" is the rest), the child's user +
system CPU seconds, and the load average before and after. On a shared machine wall clock
follows the load; CPU time much less.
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
sys.path.insert(0, str(REPO))

from ruinkit.pipeline import layers_dir, run_record_path  # noqa: E402


def _base_scene(ruin: Path, given: str | None) -> str:
    if given:
        return given
    record = run_record_path(ruin)
    if record.exists():
        scene = json.loads(record.read_text()).get("scene")
        if scene and Path(scene).exists():
            return scene
    raise SystemExit("the base scene of the ruin is unknown: give --scene")


def run_once(code: Path, ruin: Path, scene: str, only: str, tmp: Path) -> dict:
    """One ``--only`` re-run of ``ruin`` with the checkout ``code``, in a copy under ``tmp``."""
    work = tmp / "ruin"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    out = work / ruin.name
    shutil.copy(ruin, out)
    record = run_record_path(ruin)
    if record.exists():
        shutil.copy(record, work / record.name)
    shutil.copytree(layers_dir(ruin), layers_dir(out), symlinks=False)
    env = dict(os.environ, PYTHONPATH=f"{code}{os.pathsep}{code / 'plugins'}")
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "ruinkit.cli", "apply", scene, "-o", str(out), "--only", only,
                             "-q"], env=env, cwd=str(work))
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"the run with {code} failed (exit {os.waitstatus_to_exitcode(status)})")
    steps = json.loads(run_record_path(out).read_text())["steps"]
    return {"wall": wall, "cpu": usage.ru_utime + usage.ru_stime, "load": (load0[0], os.getloadavg()[0]),
            "steps": {s["processor"]: (s["seconds"], s.get("cpu_seconds"), s.get("shared_seconds"))
                      for s in steps if not s["kept"]}}


def line(label: str, r: dict, names: list[str]) -> str:
    parts = []
    for n in names:
        wall, cpu, shared = r["steps"].get(n, (None, None, None))
        if wall is None:
            parts.append(f"{n} -")
        else:
            parts.append(f"{n} {wall:5.1f} s" + (f" ({cpu:5.1f} s CPU)" if cpu is not None else " (CPU n/a)")
                         + (f" [own {wall - shared:5.1f} s + shared read {shared:4.1f} s]" if shared else ""))
    return (f"  {label:9s} " + ", ".join(parts) + f" | whole command {r['wall']:5.1f} s wall, {r['cpu']:5.1f} s CPU"
            f" (user+sys) | load {r['load'][0]:.1f} -> {r['load'][1]:.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("ruin", type=Path)
    ap.add_argument("--baseline", type=Path, help="another checkout of ruinkit to run side by side")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--only", default="ivy,moss,trees")
    ap.add_argument("--scene", help="the ruin's base scene (default: the one its run record names)")
    args = ap.parse_args()
    ruin = args.ruin.resolve()
    scene = _base_scene(ruin, args.scene)
    names = args.only.split(",")
    print(f"nature processors on {ruin} (base {scene}), --only {args.only}; cores: {os.cpu_count()}")
    codes = [("this", REPO)] + ([("baseline", args.baseline.resolve())] if args.baseline else [])
    results: dict[str, list[dict]] = {k: [] for k, _ in codes}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.rounds):
            for label, code in (codes if k % 2 == 0 else codes[::-1]):
                r = run_once(code, ruin, scene, args.only, Path(tmp))
                results[label].append(r)
                print(line(f"{label} #{k + 1}", r, names), flush=True)
    if args.baseline:
        print("  best of each (lowest wall clock), this / baseline:")
        for n in names:
            def best(label, i):
                vals = [r["steps"][n][i] for r in results[label] if n in r["steps"] and r["steps"][n][i] is not None]
                return min(vals) if vals else None
            a, b = best("this", 0), best("baseline", 0)
            if a is not None and b is not None:
                print(f"    {n}: {a:.1f} s / {b:.1f} s wall = {a / b:.2f}")
    if results["this"]:
        own = [min(r["steps"][n][0] - (r["steps"][n][2] or 0.0) for r in results["this"] if n in r["steps"])
               for n in names]
        print("  this checkout, best own seconds (without the shared read): "
              + ", ".join(f"{n} {o:.1f} s" for n, o in zip(names, own)))


if __name__ == "__main__":
    main()

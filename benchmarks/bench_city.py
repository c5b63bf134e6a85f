"""City benchmark: cities of N buildings ruined on a Dask LocalCluster of W workers.

    .venv/bin/python benchmarks/bench_city.py --buildings 50,200,1000 --workers 1,2 \\
        [--only fracture,collapse] [--set fracture.fragmentSize=3 ...] [--kit-share 0.1]

For each N a city is made by samples/city/make_city.py (seed 1, kept under --cache between
runs), and for each W ``ruinkit apply --executor dask --local-cluster W`` runs it in a fresh
process of its own, which is the client: its peak memory (VmHWM) is the client's alone, the
workers are separate processes. Printed per run: seconds (the apply call, cluster start
included), buildings per second, the client's peak memory, the blocks (units of work) and the
bytes of the processor layers (the client's: payloads and what stays local), per shard file and
(layers and shards) per building, and the wall time of the block jobs; then the ratios the city goal is
judged by: seconds per building against the smallest city (linear cost gives 1.0), the
client's peak memory against the smallest city (flat gives 1.0), and the speed-up of each W
over the first.

The default processors and settings are fracture + collapse with few fragments (3 m, at most 8
per part) so a 200-building city fits a short run; pass --set to change them. Figures depend
on the machine and on what else runs on it; on a shared machine compare runs made together.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SETS = ["fracture.fragmentSize=3", "fracture.maxFragments=8", "collapse.maxFallSeconds=1"]


def _ints(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


def make_city(n: int, cache: Path, kit_share: float) -> Path:
    out = cache / f"city_{n}_k{kit_share:g}"
    scene = out / "city.usda"
    if not scene.exists():
        t0 = time.perf_counter()
        subprocess.run([sys.executable, str(REPO / "samples" / "city" / "make_city.py"), "--buildings", str(n),
                        "--seed", "1", "--kit-share", str(kit_share), "-o", str(out), "-q"], check=True)
        print(f"  made the {n}-building city in {time.perf_counter() - t0:.1f} s ({out})", flush=True)
    return scene


def one_run(scene: str, out: str, workers: int, only: str, sets: list[str]) -> dict:
    """Run inside the child process: one apply, its figures as a JSON line."""
    import ruinkit
    from ruinkit import params as P
    from ruinkit.pipeline import _peak_rss_mb

    t0 = time.perf_counter()
    result = ruinkit.apply(scene, out, only=only.split(","), settings=P.parse_set(sets), seed=1,
                           executor="dask", local_cluster=workers)
    seconds = time.perf_counter() - t0
    files = [Path(f) for f in result.layer_files]
    shards = [Path(out).parent / f for s in result.steps for f in s.shards]
    return {"seconds": seconds, "client_peak_mb": _peak_rss_mb(), "blocks": len(result.blocks),
            "buildings": len(result.scene.buildings), "layer_bytes": sum(f.stat().st_size for f in files),
            "shards": len(shards), "shard_bytes": sum(f.stat().st_size for f in shards),
            "block_runs": round(result.block_runs.get("seconds", 0.0), 2),
            "failed": len(result.failed),
            # per step: total, of it waiting on the workers (map), and the workers' own unit seconds
            "steps": {s.processor: [round(s.seconds, 2), round(s.map_seconds, 2),
                                    round(sum(u.seconds for u in s.units), 2)] for s in result.steps}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--buildings", default="50,200", help="city sizes, comma-separated (default 50,200)")
    ap.add_argument("--workers", default="1,2", help="LocalCluster sizes, comma-separated (default 1,2)")
    ap.add_argument("--only", default="fracture,collapse", help="processors to run (default fracture,collapse)")
    ap.add_argument("--set", dest="sets", action="append", default=None, metavar="PROC.PARAM=VALUE",
                    help=f"processor settings (default {' '.join(DEFAULT_SETS)})")
    ap.add_argument("--kit-share", type=float, default=0.1, help="Kenney kit share of the city (default 0.1)")
    ap.add_argument("--cache", default="/tmp/ruinkit-bench-city", help="where the cities and ruins are kept")
    ap.add_argument("--one", nargs=3, metavar=("SCENE", "OUT", "WORKERS"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    sets = args.sets if args.sets is not None else DEFAULT_SETS
    if args.one:
        print(json.dumps(one_run(args.one[0], args.one[1], int(args.one[2]), args.only, sets)))
        return 0
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    rows = []
    print(f"processors {args.only}; settings {' '.join(sets)}")
    print(f"{'buildings':>9} {'workers':>7} {'blocks':>6} {'seconds':>8} {'bldg/s':>7} {'client MB':>9} "
          f"{'layers KB':>9} {'KB/shard':>8} {'KB/bldg':>8} {'in blocks':>9}  "
          "steps: [seconds, of them in map, unit seconds on workers]")
    for n in _ints(args.buildings):
        scene = make_city(n, cache, args.kit_share)
        for w in _ints(args.workers):
            out = cache / f"ruin_{n}_w{w}" / "r.usda"
            shutil.rmtree(out.parent, ignore_errors=True)  # an earlier ruin there would make --only keep its layers
            cmd = [sys.executable, __file__, "--only", args.only, "--one", str(scene), str(out), str(w)]
            for s in sets:
                cmd += ["--set", s]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                print(proc.stderr[-2000:], file=sys.stderr)
                return 1
            r = json.loads(proc.stdout.strip().splitlines()[-1])
            r.update(n=n, w=w)
            rows.append(r)
            print(f"{n:>9} {w:>7} {r['blocks']:>6} {r['seconds']:>8.1f} {n / r['seconds']:>7.2f} "
                  f"{r['client_peak_mb']:>9.0f} {r['layer_bytes'] / 1024:>9.0f} "
                  f"{r['shard_bytes'] / max(r['shards'], 1) / 1024:>8.1f} "
                  f"{(r['layer_bytes'] + r['shard_bytes']) / n / 1024:>8.1f} {r['block_runs']:>9.1f}  {r['steps']}" + (f"  FAILED {r['failed']}" if r["failed"] else ""),
                  flush=True)
    print("\nratios")
    ws = _ints(args.workers)
    ns = _ints(args.buildings)
    for w in ws:
        base = next(r for r in rows if r["w"] == w and r["n"] == ns[0])
        for r in rows:
            if r["w"] == w and r["n"] != ns[0]:
                per = (r["seconds"] / r["n"]) / (base["seconds"] / base["n"])
                mem = r["client_peak_mb"] / base["client_peak_mb"]
                print(f"  {w} worker(s): {r['n']} vs {ns[0]} buildings: seconds per building x{per:.2f} "
                      f"(1.0 = linear), client peak memory x{mem:.2f} (1.0 = flat)")
    for n in ns:
        base = next(r for r in rows if r["n"] == n and r["w"] == ws[0])
        for r in rows:
            if r["n"] == n and r["w"] != ws[0]:
                print(f"  {n} buildings: {r['w']} workers vs {ws[0]}: speed-up x{base['seconds'] / r['seconds']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Preview costs: one 1280x720 frame of a ruin (cold, then warm), split into USD read, vertex
arrays, GL draw (shadow map + lit pass), readback and PNG write.

    .venv/bin/python benchmarks/bench_preview.py [RUIN.usda] [--size 1280x720] [--years 0,25,50]

Default ruin: out/town.ruin.usda (``make demo``), else the unruined sample town. Prints
figures only; numbers depend on the machine and its load (say so when you quote them).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("ruin", nargs="?")
    ap.add_argument("--size", default="1280x720")
    ap.add_argument("--years", default="0,25,50")
    args = ap.parse_args()
    ruin = Path(args.ruin) if args.ruin else REPO / "out" / "town.ruin.usda"
    if not ruin.exists():
        ruin = REPO / "samples" / "town" / "town.usda"
    t0 = time.perf_counter()
    import ruinkit  # noqa: F401
    from ruinkit.preview.frames import FrameRenderer, open_ruin, parse_size
    from ruinkit.preview.images import write_image

    t_import = time.perf_counter() - t0
    t0 = time.perf_counter()
    stage = open_ruin(ruin)
    t_open = time.perf_counter() - t0
    years = [float(y) for y in args.years.split(",")]
    size = parse_size(args.size)
    t0 = time.perf_counter()
    fr = FrameRenderer(stage, size, samples=4, frame_years=years)
    t_setup = time.perf_counter() - t0
    print(f"ruin: {ruin}")
    print(f"python imports {t_import:.2f} s, stage open {t_open:.2f} s, framing reads + GL context {t_setup:.2f} s "
          f"(USD read inside: {fr.read_s:.2f} s)")
    with tempfile.TemporaryDirectory() as tmp:
        for k, y in enumerate(years + years[:1]):
            fr._cache.clear() if k == len(years) else None  # last: a cached-geometry re-read
            t0, c0 = time.perf_counter(), time.process_time()
            f = fr.frame(y)
            t_frame, c_frame = time.perf_counter() - t0, time.process_time() - c0
            t0 = time.perf_counter()
            write_image(Path(tmp) / f"f{k}.png", f.image)
            t_write = time.perf_counter() - t0
            s = f.stats
            print(f"year {y:5g}: {s.triangles:7d} triangles  read {s.read_s:.3f} s  arrays {s.build_s:.3f} s  "
                  f"draw {s.draw_s:.3f} s  readback {s.readback_s:.3f} s  png {t_write:.3f} s  "
                  f"frame total {t_frame + t_write:.3f} s (CPU time of this process {c_frame:.2f} s; "
                  f"llvmpipe threads included)")
    fr.close()


if __name__ == "__main__":
    main()

"""``ruinkit render RUIN -o IMAGE``: headless preview pictures, contact sheets and videos."""

from __future__ import annotations

import argparse


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "render",
        help="render the ruin headless: one year, a contact sheet of years, or a video",
        description="Render the composed ruin with OpenGL on the CPU (EGL + Mesa llvmpipe): lit, "
                    "shaded meshes with their material colours and textures, moss tint, ivy stems "
                    "and leaves, shadows from the scene's DistantLight (or a default sun).",
    )
    p.add_argument("ruin", help="the ruin (or any USD scene)")
    p.add_argument("-o", "--output", help="picture to write (.png, .jpg, .tif, .exr)")
    p.add_argument("--time", type=float, metavar="YEAR", help="the year to show (default 0)")
    p.add_argument("--frames", metavar="N|Y1,Y2,...",
                   help="a contact sheet: N years evenly over the timeline, or a list of years")
    p.add_argument("--video", metavar="FILE", help="also write an animation (.mp4 or .gif)")
    p.add_argument("--fps", type=float, help="video frame rate (default: play the timeline's seconds)")
    p.add_argument("--camera", metavar="PRIM", help="a UsdGeom.Camera prim path (default: automatic 3/4 view)")
    p.add_argument("--size", metavar="WxH", help="picture or tile size (default 1280x720, 640x360 per tile)")
    p.add_argument("--samples", type=int, default=4, help="multisampling (0 = off; default 4; Cycles: samples)")
    p.add_argument("--engine", default="gl", choices=("gl", "workbench", "eevee", "cycles"),
                   help="gl (default: OpenGL on the CPU) or a Blender engine for nicer stills "
                        "(needs the Blender venv of `make interop`)")
    p.set_defaults(func=run)
    return p


def run(args, term) -> int:
    from ruinkit.preview.frames import render

    result = render(args.ruin, args.output, time=args.time, frames=args.frames, video=args.video,
                    camera=args.camera, size=args.size, samples=args.samples, fps=args.fps, engine=args.engine,
                    progress=term.progress)
    s = result.stats
    term.info(f"{result.frames} frame(s), {s.triangles} triangles: USD read {s.read_s:.2f} s, "
              f"vertex arrays {s.build_s:.2f} s, GL draw {s.draw_s:.2f} s, readback {s.readback_s:.2f} s, "
              f"write {result.write_s:.2f} s")
    for out in result.outputs:
        term.print(f"wrote {out}")
    return 0

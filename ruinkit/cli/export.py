"""``ruinkit export RUIN --time YEAR -o FILE``: the ruin at one moment as one file."""

from __future__ import annotations

import argparse


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "export",
        help="the ruin at a year flattened into one file (.usd/.usda/.usdc/.usdz, .glb/.gltf, .obj)",
        description="Flatten the composed ruin at YEAR into one file. USD outputs are static at that "
                    "year (or keep every sample with --animated); glTF and OBJ get the world "
                    "transforms of that year baked in, with materials and textures.",
    )
    p.add_argument("ruin", help="the ruin (or any USD scene)")
    p.add_argument("-o", "--output", required=True, help="file to write; its suffix picks the format")
    p.add_argument("--time", type=float, metavar="YEAR", help="the year to export (default 0)")
    p.add_argument("--animated", action="store_true", help="USD outputs: keep the whole time range")
    p.add_argument("--keep-axes", action="store_true",
                   help="glTF/OBJ: keep the stage's up axis and units (default: Y up, metres)")
    p.set_defaults(func=run)
    return p


def run(args, term) -> int:
    from ruinkit.preview.export import export

    r = export(args.ruin, args.output, year=args.time, animated=args.animated, keep_axes=args.keep_axes,
               progress=term.progress)
    when = "all years" if r.animated else f"year {r.year:g} (time code {r.timecode:g})"
    if r.nodes:
        term.info(f"{r.nodes} nodes, {r.vertices} vertices, {r.triangles} triangles")
    if r.textures:
        term.info(f"textures: {len(r.textures)}")
    term.print(f"wrote {r.output} ({when})")
    return 0

"""``ruinkit package RUIN -o DIR|FILE.usdz``: a self-contained, relocatable ruin."""

from __future__ import annotations


def add_parser(sub):
    p = sub.add_parser(
        "package",
        help="copy a ruin with its base scene and textures into one relocatable folder or .usdz",
        description="Write RUIN and everything it uses (processor layers, the base scene and the "
                    "layers it references, textures) to a new folder, or a .usdz file, with "
                    "relative asset paths only, so it opens from any folder. --flatten writes one "
                    "composed layer (all time samples kept) instead of the layer stack.",
    )
    p.add_argument("ruin", help="the ruin's root layer (or any USD scene)")
    p.add_argument("-o", "--output", required=True, help="a new (or empty) folder, or FILE.usdz")
    p.add_argument("--flatten", action="store_true",
                   help="one flattened layer instead of a copy of the layer stack")
    p.set_defaults(func=run)
    return p


def run(args, term) -> int:
    from ruinkit.package import package

    r = package(args.ruin, args.output, mode="flatten" if args.flatten else "copy")
    for u in r.unresolved:
        term.print(f"warning: unresolved asset left as authored: {u}")
    term.info(f"{len(r.layers)} layer(s), {len(r.assets)} other file(s)")
    term.print(f"wrote {r.output} (open {r.layers[0]})")
    return 0

"""``ruinkit inspect RUIN.usda``: layers, who wrote them, what each added, time range."""

from __future__ import annotations


def add_parser(sub):
    p = sub.add_parser("inspect", help="summarise a ruin's layers, time range and contents",
                       description="Show each layer of a ruin (or any USD file): the processor, "
                                   "version and seed that wrote it, prims and time samples added.")
    p.add_argument("file", help="a ruin written by `ruinkit apply` (or any USD file)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(func=run)
    return p


def run(args, term) -> int:
    import json
    from dataclasses import asdict

    from ruinkit.inspection import inspect_ruin

    summary = inspect_ruin(args.file, contain=True)
    if args.json:
        term.print(json.dumps(asdict(summary), indent=2, default=str))
    else:
        for line in summary.lines():
            term.print(line)
    return 0

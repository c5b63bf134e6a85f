"""``ruinkit processors``: the installed processors and their parameters."""

from __future__ import annotations


def add_parser(sub):
    p = sub.add_parser("processors", help="list the installed processors with their parameters",
                       description="List every processor found through the 'ruinkit.processors' "
                                   "entry points, in run order, with its parameters.")
    p.add_argument("name", nargs="*", help="show only these processors")
    p.set_defaults(func=run)
    return p


def run(args, term) -> int:
    from ruinkit import registry
    from ruinkit.errors import RuinkitError

    found, broken = registry.discover()
    for b in broken:
        term.warn(str(b))
    names = registry.order(found, args.name or list(found))
    if not names:
        raise RuinkitError("no processors are installed")
    for name in names:
        cls = found[name]
        deps = ", ".join(cls.requires) or "nothing"
        term.print(f"{name} {cls.version}: {cls.one_line()}")
        term.print(f"  requires {deps}" + (f"; runs after {', '.join(cls.after)}" if cls.after else ""))
        for p in cls.params:
            attr = f" [per prim: {p.schema_attr}]" if p.schema_attr else ""
            term.print(f"  {name}.{p.name} = {p.default!r}  ({p.accepts()}){attr}")
            term.print(f"      {p.doc}")
    return 0

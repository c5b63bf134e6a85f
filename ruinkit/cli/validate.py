"""``ruinkit validate FILE``: run pxr.UsdValidation's validators (physics included) and
ruinkit's geometry checks (winding vs normals, closed solids wound outward, extents, UVs,
degenerate faces: the mesh rules of NVIDIA's asset validator)."""

from __future__ import annotations


def add_parser(sub):
    p = sub.add_parser("validate", help="check a USD file with pxr.UsdValidation and geometry checks",
                       description="Run every registered USD validator and ruinkit's geometry checks "
                                   "(winding vs normals, inside-out solids, extents, UVs, degenerate "
                                   "faces) on the composed stage. "
                                   "Exits 1 when errors are found (or warnings, with --strict).")
    p.add_argument("file")
    p.add_argument("--strict", action="store_true", help="treat warnings as errors")
    p.set_defaults(func=run)
    return p


def run(args, term) -> int:
    from pxr import Usd

    from ruinkit.errors import RuinkitError
    from ruinkit.pipeline import open_base
    from ruinkit.validation import validate_stage

    layer = open_base(args.file)
    try:
        stage = Usd.Stage.Open(layer)
    except Exception as exc:
        raise RuinkitError(f"cannot open {args.file}: {exc}") from None
    findings = validate_stage(stage)
    for f in findings:
        term.print(str(f))
    errors = sum(f.severity == "error" for f in findings)
    warnings = sum(f.severity == "warning" for f in findings)
    term.print(f"{args.file}: {errors} error(s), {warnings} warning(s)")
    return 1 if errors or (args.strict and warnings) else 0

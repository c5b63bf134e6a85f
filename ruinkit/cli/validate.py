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
    from pathlib import Path

    from ruinkit.contain import probe
    from ruinkit.errors import RuinkitError
    from ruinkit.validation import Finding

    path = Path(args.file)
    if not path.exists():
        raise RuinkitError(f"file not found: {path}")
    if path.is_dir():
        raise RuinkitError(f"{path} is a folder, not a USD file")
    # opened and validated in a child process: a crafted file may crash USD's parser
    findings = [Finding(**f) for f in probe(path, validate=True).findings or []]
    for f in findings:
        term.print(str(f))
    errors = sum(f.severity == "error" for f in findings)
    warnings = sum(f.severity == "warning" for f in findings)
    term.print(f"{args.file}: {errors} error(s), {warnings} warning(s)")
    return 1 if errors or (args.strict and warnings) else 0

"""``ruinkit report RUIN -o report.html``: the ruin over the years, with plots and costs."""

from __future__ import annotations

import argparse


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "report",
        help="an HTML page (or PNG plots) of the ruin over the years and what each processor cost",
        description="Fragments standing and fallen, ivy length and leaves, moss coverage and trees over "
                    "the years, the processors' time and peak memory from the run record, with plots "
                    "and a contact sheet.",
    )
    p.add_argument("ruin", help="the ruin written by `ruinkit apply`")
    p.add_argument("-o", "--output", required=True, help="report.html (a page) or report.png (the plots)")
    p.add_argument("--steps", type=int, default=11, help="years sampled over the timeline (default 11)")
    p.add_argument("--no-sheet", action="store_true", help="leave out the contact sheet (no rendering)")
    p.set_defaults(func=run)
    return p


def run(args, term) -> int:
    from ruinkit.preview.report import report

    s = report(args.ruin, args.output, steps=args.steps, sheet=not args.no_sheet, progress=term.progress)
    term.info(f"{s.fragments_total} fragments ({s.fallen[-1]} fallen by year {s.years[-1]:g}), "
              f"{s.ivy_plants} ivy plants ({s.ivy_length[-1]:.1f} m), moss {s.moss_mean[-1] * 100:.1f} %, "
              f"{s.trees} trees")
    term.print(f"wrote {args.output}")
    return 0

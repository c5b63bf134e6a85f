"""``ruinkit apply SCENE -o OUT.usda``: run the processors and write the ruin."""

from __future__ import annotations

import argparse
from pathlib import Path

#: Exit status of a run that wrote the ruin but gave up some units of work (listed in the
#: run record's "failed"): the rest of the scene is done, those buildings are left intact.
EXIT_INCOMPLETE = 3


def _csv(values: list[str] | None) -> list[str]:
    out: list[str] = []
    for v in values or []:
        out.extend(x.strip() for x in v.split(",") if x.strip())
    return out


def add_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "apply",
        help="ruin a scene: one time-sampled layer per processor over the untouched base",
        description="Run the processors over SCENE and write OUT (a root layer whose sublayers are "
                    "the processor layers, strongest first, then the base scene). The base scene "
                    "is never modified.",
    )
    p.add_argument("scene", help="the base scene (.usd, .usda, .usdc, .usdz)")
    p.add_argument("-o", "--output", help="root layer to write (default: SCENE_STEM.ruin.usda here)")
    p.add_argument("--years", type=float, help="years of abandonment shown (default 50)")
    p.add_argument("--seconds", type=float, help="seconds of playback for those years (default 10)")
    p.add_argument("--fps", type=float, help="time codes per second (default 24)")
    p.add_argument("--seed", type=int, help="global random seed (default 0)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="PROC.PARAM=VALUE",
                   help="set a processor parameter (repeatable); see `ruinkit processors`")
    p.add_argument("--config", metavar="TOML", help="a TOML file with [processor] tables and run settings")
    p.add_argument("--include", action="append", metavar="PATTERN",
                   help="only buildings whose prim path matches (fnmatch, repeatable)")
    p.add_argument("--exclude", action="append", metavar="PATTERN", help="leave these buildings whole")
    p.add_argument("--only", action="append", metavar="NAME[,NAME]",
                   help="re-run only these processors, keeping the other layers of an earlier run")
    p.add_argument("--skip", action="append", metavar="NAME", help="leave these processors out")
    p.add_argument("-j", "--jobs", type=int, help="parallel worker processes for per-building work (default 1)")
    p.add_argument("--executor", choices=("local", "dask"),
                   help="where per-block work runs: local (default; --jobs processes) or dask")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="the Dask scheduler of a running cluster")
    p.add_argument("--local-cluster", type=int, metavar="N",
                   help="start a dask.distributed LocalCluster of N workers for this run")
    p.add_argument("--retries", type=int,
                   help="times a failed unit of work is retried before it is given up (default 2)")
    p.add_argument("--block-distance", type=float, metavar="M",
                   help="buildings closer than this (metres) form one block, one unit of work and one physics world (default 8)")
    p.add_argument("--shards", choices=("auto", "block", "none"),
                   help="each building's content in per-block files composed by payloads, so a viewer can open "
                        "the ruin unloaded: block, none, or auto (default: block above 24 buildings)")
    p.add_argument("--workers-write", action="store_true", default=None,
                   help="with shards, workers write their blocks' shards into the output's folder themselves "
                        "(it must be a folder they see at the same path) instead of sending them back")
    p.add_argument("--layer-format", choices=("usdc", "usda"), default="usdc",
                   help="file format of the processor layers (default usdc)")
    p.add_argument("-n", "--dry-run", action="store_true",
                   help="show what would be done to which prims, write nothing")
    p.set_defaults(func=run)
    return p


def run(args, term) -> int:
    from ruinkit import params as P
    from ruinkit import registry
    from ruinkit.errors import RuinkitError
    from ruinkit.blocks import DEFAULT_DISTANCE_M
    from ruinkit.pipeline import apply, run_record_path
    from ruinkit.timeline import Timeline

    run_cfg, proc_cfg = ({}, {})
    if args.config:
        if len(args.config) > 4096 or "\0" in args.config:
            raise RuinkitError("the --config path is not a valid file name")
        run_cfg, proc_cfg = P.load_config(args.config)
    settings = P.merge(proc_cfg, P.parse_set(args.sets))

    def pick(name, default):
        value = getattr(args, name)
        return value if value is not None else run_cfg.get(name, default)

    try:
        timeline = Timeline(float(pick("years", 50.0)), float(pick("seconds", 10.0)), float(pick("fps", 24.0)))
    except ValueError as exc:
        raise RuinkitError(str(exc)) from None
    output = args.output or f"{Path(args.scene).name.split('.')[0]}.ruin.usda"
    processors, broken = registry.discover()
    for b in broken:
        term.warn(str(b))
    result = apply(
        args.scene,
        None if args.dry_run else output,
        only=_csv(args.only) or list(run_cfg.get("only", [])),
        skip=_csv(args.skip) or list(run_cfg.get("skip", [])),
        settings=settings,
        seed=pick("seed", 0),
        timeline=timeline,
        include=args.include or run_cfg.get("include", ()),
        exclude=args.exclude or run_cfg.get("exclude", ()),
        jobs=pick("jobs", 1),
        executor=pick("executor", "local"),
        scheduler=pick("scheduler", None),
        local_cluster=pick("local_cluster", None),
        retries=int(pick("retries", 2)),
        block_distance=float(pick("block_distance", DEFAULT_DISTANCE_M)),
        shards=pick("shards", "auto"),
        workers_write=bool(pick("workers_write", False)),
        dry_run=args.dry_run,
        layer_format=args.layer_format,
        progress=term.progress,
        processors=processors,
        contain=True,  # scenes come from others: their parsing must not take ruinkit down
    )
    for note in result.notes:
        term.warn(note)
    for text in result.scene.warnings:
        term.warn(text)
    for text in (n for n in result.scene.notes if n not in result.notes):  # said once
        term.info(text)
    if args.dry_run:
        term.print("scene (each finding <- why):")
        for line in result.scene.summary_lines(why=True):
            term.print(f"  {line}")
        term.print("would run:")
        for line in result.plan:
            term.print(f"  {line}")
        return 0
    for step in result.steps:
        what = "kept" if step.kept else f"{step.seconds:.2f} s, peak {step.peak_rss_mb:.0f} MB"
        if step.shared_seconds >= 0.005:
            what += f"; {step.shared_seconds:.2f} s of it the shared read of the standing geometry"
        term.info(f"{step.processor}: {', '.join(step.files)} ({what})")
    term.print(f"wrote {result.out} ({result.seconds:.1f} s; run record {run_record_path(result.out).name})")
    if result.failed:
        for u in result.failed:
            term.error(f"{u.processor}: {u.unit} ({', '.join(u.keys)}) failed after its retries, left intact: "
                       f"{u.error}")
        return EXIT_INCOMPLETE
    return 0

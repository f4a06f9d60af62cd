"""``lmms sweep``: a parameter sweep from a sweep file, locally or on a Dask cluster."""

from __future__ import annotations

import sys
from pathlib import Path

from lmms.studies import sweep as sw

NAME = "sweep"


def add_parser(sub) -> None:
    """Register ``sweep`` on ``sub``."""
    sp = sub.add_parser(
        "sweep", help="a parameter sweep (grid x zip x seeds) from a sweep file, resumable",
        description="Run every point of a sweep file (a base scenario, a [grid] of scenario "
        "fields, a [zip] axis, runs and seeds) and write DIR/points/<point>/ result "
        "directories, sweep.csv (one row per point and phase), sweep.json and sweep.png. "
        "Points that differ only in history lengths share one batched world. A rerun skips "
        "the points already finished with the same scenario. --executor dask sends the "
        "batches to a Dask cluster (--scheduler ADDRESS, or a LocalCluster of --workers "
        f"processes); it needs {sw.DASK_HINT}.")
    sp.add_argument("sweep", type=Path, metavar="SWEEP.toml", help="the sweep file")
    sp.add_argument("--executor", choices=sw.EXECUTORS, default="local",
                    help="local (default): this machine's cores; dask: a Dask cluster")
    sp.add_argument("--scheduler", metavar="ADDRESS",
                    help="Dask scheduler address, e.g. tcp://10.0.0.5:8786 (default with "
                         "--executor dask: a LocalCluster here)")
    sp.add_argument("--workers", type=int,
                    help="local: CPU cores per batch (default: all); dask without "
                         "--scheduler: LocalCluster worker processes (default: all cores)")
    sp.add_argument("--out", type=Path,
                    help="output directory (default: lmms-results/sweep-<file name>; "
                         "reuse it to resume)")
    sp.add_argument("--quiet", action="store_true", help="no progress bars or messages")


def command(args) -> int:
    """``lmms sweep``: validate everything, then run the unfinished points."""
    sweep = sw.load_sweep(args.sweep)  # every point is validated before anything runs
    sw.check_executor(args.executor, args.scheduler, args.workers)
    out = args.out or Path("lmms-results") / f"sweep-{args.sweep.stem}"

    def say(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr)

    n = len(sweep.points)
    say(f"{n} points ({', '.join(sweep.fields)} x {len(sweep.seeds)} seed(s)), "
        f"{sweep.runs} run(s) each, executor {args.executor} ...")
    count = {"i": 0}

    def on_point(name: str, status: str, meta) -> None:
        count["i"] += 1
        extra = "" if meta is None else f" ({meta['wall_seconds']:.1f} s)"
        say(f"[{count['i']}/{n}] {status} {name}{extra}")

    try:
        rep = sw.run_sweep(sweep, out, args.executor, scheduler=args.scheduler,
                           workers=args.workers, progress=None if not args.quiet else False,
                           on_point=on_point)
    except sw.SweepFailed as err:
        print(f"lmms: error: {err}", file=sys.stderr)
        return 1
    say(f"{len(rep.ran)} ran, {len(rep.skipped)} skipped, {rep.info['wall_seconds']:.1f} s "
        "in all")
    print(f"wrote {out}")
    return 0

"""``lmms tradeoff``: the ODE's history-length trade-off; tradeoff.json, tradeoff.png."""

from __future__ import annotations

import math
import sys
from pathlib import Path

from lmms.cli.common import (
    add_executor,
    check_executor_flags,
    check_out_dir,
    default_out,
    executor_note,
    say_on_stderr,
)
from lmms.scenario import ScenarioError, load_scenario
from lmms.studies import tradeoff as tr_
from lmms.studies.sweep import SweepFailed

NAME = "tradeoff"


def add_parser(sub) -> None:
    """Register ``tradeoff`` on ``sub``."""
    t = sub.add_parser(
        "tradeoff", help="the history-length trade-off from the ODE: convergence time, "
        "overshoot and switching rate; tradeoff.json, tradeoff.png",
        description="Sweep the history length (puck = robot history) with the macroscopic "
        "model and draw convergence time, overshoot and switching rate against it; map the "
        "overshoot over (history length x ratio of pucks to robots seen per observation); "
        "check two map points against the DES; overlay embodied points from a saved lmms "
        "reproduce output (--reproduce DIR). The observation model is the scenario's [model] "
        "table where set, else the geometry. A range with more than --points lengths is "
        "subsampled, log-spaced (the ODE's cost grows with H). --executor dask runs every "
        "ODE point and DES check as a task on a Dask cluster, with the same numbers.")
    t.add_argument("scenario", nargs="?", type=Path,
                   help="scenario TOML file (default: the --reproduce results' scenario, "
                        "else the paper preset)")
    t.add_argument("--histories", default="1:200", metavar="A:B|H,H,...",
                   help="history lengths: a range A:B (or A:B:STEP) or a comma list "
                        "(default: 1:200)")
    t.add_argument("--points", type=int, default=tr_.DEFAULT_POINTS,
                   help="at most this many history lengths in the ODE sweep (default: "
                        f"{tr_.DEFAULT_POINTS})")
    t.add_argument("--ratios", default=",".join(f"{r:g}" for r in tr_.DEFAULT_RATIOS),
                   metavar="R,R,...",
                   help="pucks/robots seen per observation on the overshoot map (default: "
                        f"{','.join(f'{r:g}' for r in tr_.DEFAULT_RATIOS)}; the scenario's "
                        "own ratio is added)")
    t.add_argument("--des-runs", type=int, default=tr_.DEFAULT_DES_RUNS,
                   help=f"DES runs per check point (default: {tr_.DEFAULT_DES_RUNS})")
    t.add_argument("--reproduce", type=Path, metavar="DIR",
                   help="a saved lmms reproduce output (DIR/H*/ result directories) to overlay")
    t.add_argument("--workers", type=int,
                   help="processes for the ODE sweep (default: the CPU count); with "
                        "--executor dask and no --scheduler: the LocalCluster's "
                        "single-threaded worker processes (default: all cores)")
    t.add_argument("--seed", type=int, help="DES seed (default: the scenario's)")
    t.add_argument("--out", type=Path, help="output directory")
    t.add_argument("--quiet", action="store_true", help="no progress messages")
    add_executor(t, workers=False)


def parse_ratios(text: str) -> list[float]:
    """``--ratios``: a comma list of positive numbers (ScenarioError otherwise)."""
    try:
        vals = [float(x) for x in str(text).split(",")]
    except ValueError:
        raise ScenarioError(f"--ratios must be a comma list of positive numbers, got "
                            f"{text!r}") from None
    if not vals or any(not (math.isfinite(v) and v > 0) for v in vals):
        raise ScenarioError(f"--ratios must be a comma list of positive numbers, got {text!r}")
    return vals


def command(args) -> int:
    """``lmms tradeoff``: the ODE's history-length trade-off; tradeoff.json, tradeoff.png."""
    hs = tr_.parse_history_spec(args.histories)
    ratios = parse_ratios(args.ratios)
    if args.points < 2:
        raise ScenarioError(f"--points must be >= 2, got {args.points}")
    if args.des_runs < 1:
        raise ScenarioError(f"--des-runs must be >= 1, got {args.des_runs}")
    if args.workers is not None and args.workers < 1:
        raise ScenarioError(f"--workers must be >= 1, got {args.workers}")
    if args.seed is not None and not 0 <= args.seed < 2**32:
        raise ScenarioError(f"--seed must be in [0, 2**32), got {args.seed}")
    check_executor_flags(args)
    sc = load_scenario(args.scenario) if args.scenario else None
    if args.reproduce is not None and not args.reproduce.is_dir():
        raise ScenarioError(f"--reproduce {args.reproduce}: no such directory")
    say = say_on_stderr(args.quiet)
    out = check_out_dir(args.out or default_out("tradeoff"))
    if say and args.executor == "dask":
        say(f"trade-off{executor_note(args)} ...")
    try:
        rep = tr_.tradeoff(sc, hs, out=out, points=args.points, ratios=ratios,
                           reproduce=args.reproduce, des_runs=args.des_runs, seed=args.seed,
                           workers=args.workers, say=say, executor=args.executor,
                           scheduler=args.scheduler)
    except SweepFailed as err:  # a Dask piece failed after its retries
        print(f"lmms: error: {err}", file=sys.stderr)
        return 1
    if say:
        for n in rep.data["notes"]:
            say(f"note: {n}")
        say(f"{rep.data['wall_seconds']:.1f} s in all")
    print(f"wrote {out}")
    return 0

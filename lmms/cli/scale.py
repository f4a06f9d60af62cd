"""``lmms scale``: one simulation per swarm size; scale.csv, scale.png, scale.json."""

from __future__ import annotations

import sys

from lmms.checkpoint import STUDY
from lmms.cli.common import (
    add_common,
    add_executor,
    add_reliability,
    check_executor_flags,
    check_out,
    default_out,
    executor_note,
    resume_manifest,
)
from lmms.scenario import ScenarioError
from lmms.studies import scale as sc_
from lmms.studies.sweep import SweepFailed

NAME = "scale"


def add_parser(sub) -> None:
    """Register ``scale`` on ``sub``."""
    sp = sub.add_parser(
        "scale", help="scaling study: speed and division of labour from 20 robots to millions",
        description="Simulate the paper's experiment once per swarm size N and write DIR/"
        "scale.csv (one row per N: throughput, memory, convergence, accuracy, fluctuation, "
        "switching and foraging rates), scale.png, scale.json and N<n>/ result directories. "
        "constant-density grows the arena and the pucks with N (20 robots and 50 pucks per "
        "315 m^2); fixed-arena crowds the paper's arena (sizes that do not fit are rejected). "
        "The proportion changes are at duration/3 and 2*duration/3 below 30000 s (as in lmms "
        f"reproduce). From {sc_.LARGE_N} robots up each N runs once. --executor dask runs "
        "each N as a task on a Dask cluster, with the same results.")
    sp.add_argument("--robots", default=",".join(map(str, sc_.DEFAULT_ROBOTS)),
                    metavar="N,N,...",
                    help="comma-separated swarm sizes (default: "
                         f"{','.join(map(str, sc_.DEFAULT_ROBOTS))})")
    sp.add_argument("--mode", choices=sc_.MODES, default=sc_.MODES[0],
                    help="how the swarm grows (default: constant-density)")
    sp.add_argument("--history", type=int, default=sc_.DEFAULT_HISTORY,
                    help=f"puck and robot history length (default: {sc_.DEFAULT_HISTORY})")
    sp.add_argument("--duration", type=float, default=sc_.DEFAULT_DURATION,
                    help=f"simulated seconds per run (default: {sc_.DEFAULT_DURATION:g})")
    sp.add_argument("--runs", type=int, default=sc_.DEFAULT_RUNS,
                    help=f"runs per N below {sc_.LARGE_N} robots (default: "
                         f"{sc_.DEFAULT_RUNS}; larger N: 1)")
    sp.add_argument("--backend", choices=("cpu", "gpu"), default="cpu",
                    help="Taichi backend (gpu: CUDA; an error if there is none)")
    sp.add_argument("--driver", choices=("auto", "env", "robot"), default="auto",
                    help="kernel driver (default auto: robot-parallel from 1500 robots)")
    add_common(sp)
    add_reliability(sp, every_default=CHECKPOINT_EVERY)
    add_executor(sp)
    # None: not given (the default above applies), so that --executor dask can refuse a given one
    sp.set_defaults(checkpoint_every=None)


#: ``--checkpoint-every`` default of ``lmms scale`` (simulated seconds).
CHECKPOINT_EVERY = 1000.0
#: Defaults of the settings a ``--resume`` must not be given (see resume_manifest).
_DEFAULTS = {"robots": ",".join(map(str, sc_.DEFAULT_ROBOTS)), "mode": sc_.MODES[0],
             "history": sc_.DEFAULT_HISTORY, "duration": sc_.DEFAULT_DURATION,
             "runs": sc_.DEFAULT_RUNS, "backend": "cpu", "driver": "auto",
             "checkpoint_every": CHECKPOINT_EVERY}


def command(args) -> int:
    """``lmms scale``: one simulation per swarm size; scale.csv, scale.png, scale.json."""
    check_executor_flags(args, sc_.CHECKPOINTS_ARE_LOCAL)
    if args.resume is not None:
        st = resume_manifest(args.resume, NAME, args, _DEFAULTS, STUDY)
        args.robots = ",".join(map(str, st["robots"]))
        for key in ("mode", "history", "duration", "runs", "seed", "backend", "driver",
                    "checkpoint_every"):
            setattr(args, key, st[key])
    robots = sc_.parse_robots(args.robots)
    kw = dict(mode=args.mode, history=args.history, duration=args.duration, runs=args.runs,
              seed=0 if args.seed is None else args.seed,
              threads=0 if args.threads is None else args.threads, backend=args.backend,
              driver=args.driver)
    scs = sc_.plan_study(robots, **kw)  # everything is checked before the first simulation
    every = CHECKPOINT_EVERY if args.checkpoint_every is None else args.checkpoint_every
    every = None if args.executor == "dask" else every or None  # 0: off
    if every is not None and not every > 0:
        raise ScenarioError(f"--checkpoint-every must be > 0 seconds (0: off), got {every!r}")
    out = args.resume if args.resume is not None else check_out(
        args.out or default_out("scale"), args.force)
    say = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    say(f"{len(scs)} swarm sizes ({','.join(map(str, robots))}), {args.mode}, H={args.history},"
        f" {args.duration:g} s{executor_note(args)} ...")

    def on_start(sc, i, count):
        say(f"[{i + 1}/{count}] N={sc.robots.count}: {sc.run.runs} run(s), arena "
            f"{sc.arena.area:g} m^2, {sc.pucks.count} pucks ...")

    def on_done(row, i, count):
        say(f"[{i + 1}/{count}] N={row['robots']}: {row['wall_seconds'] or 0:.1f} s, "
            f"{row['robot_ticks_per_second'] or 0:,.0f} robot-ticks/s ({row['driver']} "
            f"driver), {row['bytes_per_robot'] or 0:.0f} B/robot")

    try:
        rep = sc_.run_scale(robots, out=out, progress=None if not args.quiet else False,
                            on_start=on_start, on_done=on_done, checkpoint_every=every,
                            resume=args.resume is not None, executor=args.executor,
                            scheduler=args.scheduler, workers=args.workers, **kw)
    except SweepFailed as err:  # a Dask piece failed after its retries; finished ones kept
        print(f"lmms: error: {err}; --resume {out} runs the rest", file=sys.stderr)
        return 1
    say(f"{rep.info['wall_seconds']:.1f} s in all")
    print(f"wrote {out}")
    return 0

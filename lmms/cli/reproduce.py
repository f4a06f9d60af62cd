"""``lmms reproduce``: the paper's study, its figures, summary and claims report."""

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
from lmms.studies import reproduce as ex
from lmms.studies.common import PAPER_DURATION, PAPER_HISTORIES, PAPER_RUNS
from lmms.studies.sweep import SweepFailed

NAME = "reproduce"


def add_parser(sub) -> None:
    """Register ``reproduce`` on ``sub``."""
    rp = sub.add_parser(
        "reproduce", help="the paper's history-length study: Fig. 1, Fig. 2, claims report",
        description="Run Jones & Mataric's study (default: history lengths 10,30,50,100 x 30 "
        "runs x 30000 s, 20 robots, 50 pucks, red pucks 30% -> 80% at 10000 s -> 50% at "
        "20000 s) as one batched simulation, and write DIR/H<h>/ result directories, "
        "fig1.png, fig2.png, summary.csv and report.md (the paper's three claims, PASS/FAIL). "
        "A --duration below 30000 s keeps three phases: the changes move to duration/3 and "
        "2*duration/3 (rounded to a multiple of 50 s); a longer one keeps them at 10000 and "
        "20000 s. The exit status is 0 whatever the verdicts. --executor dask runs the "
        "history lengths as tasks on a Dask cluster, with the same results.")
    rp.add_argument("--runs", type=int, default=PAPER_RUNS,
                    help=f"runs per history length (default: {PAPER_RUNS}, the paper's)")
    rp.add_argument("--histories", default=",".join(map(str, PAPER_HISTORIES)),
                    metavar="H,H,...",
                    help="comma-separated history lengths, puck = robot (default: "
                         f"{','.join(map(str, PAPER_HISTORIES))})")
    rp.add_argument("--duration", type=float, default=PAPER_DURATION,
                    help="simulated seconds per run (default: 30000); shorter: the two "
                         "proportion changes are scaled to duration/3 and 2*duration/3")
    add_common(rp)
    add_reliability(rp, every_default=CHECKPOINT_EVERY)
    add_executor(rp)
    # None: not given (the default above applies), so that --executor dask can refuse a given one
    rp.set_defaults(checkpoint_every=None)


#: ``--checkpoint-every`` default of ``lmms reproduce``: ten checkpoints in the paper's run.
CHECKPOINT_EVERY = 3000.0
#: Defaults of the settings a ``--resume`` must not be given (see resume_manifest).
_DEFAULTS = {"runs": PAPER_RUNS, "histories": ",".join(map(str, PAPER_HISTORIES)),
             "duration": PAPER_DURATION, "checkpoint_every": CHECKPOINT_EVERY}


def command(args) -> int:
    """``lmms reproduce``: the paper's study, its figures, summary and claims report."""
    check_executor_flags(args, ex.CHECKPOINTS_ARE_LOCAL)
    if args.resume is not None:
        st = resume_manifest(args.resume, NAME, args, _DEFAULTS, STUDY)
        out = args.resume
        args.histories = ",".join(map(str, st["histories"]))
        args.runs, args.duration, args.seed = st["runs"], st["duration"], st["seed"]
        args.checkpoint_every = st["checkpoint_every"]
    histories = ex.parse_histories(args.histories)
    # Validate everything, memory included, before the (long) simulation starts.
    ex.plan_study(histories, args.runs, args.duration, 0 if args.seed is None else args.seed,
                  0 if args.threads is None else args.threads)
    every = CHECKPOINT_EVERY if args.checkpoint_every is None else args.checkpoint_every
    every = None if args.executor == "dask" else every or None  # 0: off
    if every is not None and not every > 0:
        raise ScenarioError(f"--checkpoint-every must be > 0 seconds (0: off), got {every!r}")
    if args.resume is None:
        out = check_out(args.out or default_out("reproduce"), args.force)
    say = None if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    if say:
        say(f"{len(histories)} history lengths ({','.join(map(str, histories))}) x "
            f"{args.runs} runs x {args.duration:g} s{executor_note(args)} ...")
    try:
        rep = ex.reproduce(histories, runs=args.runs, duration=args.duration,
                           seed=0 if args.seed is None else args.seed,
                           threads=0 if args.threads is None else args.threads, out=out,
                           progress=None if not args.quiet else False, checkpoint_every=every,
                           resume=args.resume is not None, executor=args.executor,
                           scheduler=args.scheduler, workers=args.workers, say=say)
    except SweepFailed as err:  # a Dask piece failed after its retries; finished ones kept
        print(f"lmms: error: {err}; --resume {out} runs the rest", file=sys.stderr)
        return 1
    if say:
        info = rep.run_info
        summed = " (summed over the pieces)" if args.executor == "dask" else ""
        say(f"simulated in {info['simulation_seconds']:.1f} s{summed} "
            f"({info['env_ticks_per_second']:,.0f} env-ticks/s), "
            f"{info['wall_seconds']:.1f} s in all")
        for c in rep.claims:
            say(f"claim {c.number}: {c.verdict}: {c.numbers}")
    print(f"wrote {out}")
    return 0

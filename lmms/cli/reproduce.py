"""``lmms reproduce``: the paper's study, its figures, summary and claims report."""

from __future__ import annotations

import sys

from lmms.checkpoint import STUDY
from lmms.cli.common import add_common, add_reliability, check_out, default_out, resume_manifest
from lmms.scenario import ScenarioError
from lmms.studies import reproduce as ex
from lmms.studies.common import PAPER_DURATION, PAPER_HISTORIES, PAPER_RUNS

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
        "20000 s. The exit status is 0 whatever the verdicts.")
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


#: ``--checkpoint-every`` default of ``lmms reproduce``: ten checkpoints in the paper's run.
CHECKPOINT_EVERY = 3000.0
#: Defaults of the settings a ``--resume`` must not be given (see resume_manifest).
_DEFAULTS = {"runs": PAPER_RUNS, "histories": ",".join(map(str, PAPER_HISTORIES)),
             "duration": PAPER_DURATION, "checkpoint_every": CHECKPOINT_EVERY}


def command(args) -> int:
    """``lmms reproduce``: the paper's study, its figures, summary and claims report."""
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
    every = args.checkpoint_every or None  # 0: off
    if every is not None and not every > 0:
        raise ScenarioError(f"--checkpoint-every must be > 0 seconds (0: off), got {every!r}")
    if args.resume is None:
        out = check_out(args.out or default_out("reproduce"), args.force)
    if not args.quiet:
        print(f"{len(histories)} history lengths ({','.join(map(str, histories))}) x "
              f"{args.runs} runs x {args.duration:g} s ...", file=sys.stderr)
    rep = ex.reproduce(histories, runs=args.runs, duration=args.duration,
                       seed=0 if args.seed is None else args.seed,
                       threads=0 if args.threads is None else args.threads, out=out,
                       progress=None if not args.quiet else False, checkpoint_every=every,
                       resume=args.resume is not None)
    if not args.quiet:
        info = rep.run_info
        print(f"simulated in {info['simulation_seconds']:.1f} s "
              f"({info['env_ticks_per_second']:,.0f} env-ticks/s), "
              f"{info['wall_seconds']:.1f} s in all", file=sys.stderr)
        for c in rep.claims:
            print(f"claim {c.number}: {c.verdict}: {c.numbers}", file=sys.stderr)
    print(f"wrote {out}")
    return 0

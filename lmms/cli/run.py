"""``lmms run``: simulate a scenario and save a result directory."""

from __future__ import annotations

import sys
from pathlib import Path

from lmms.checkpoint import CHECKPOINT_DIR
from lmms.cli.common import (
    add_common,
    add_overrides,
    add_reliability,
    check_out,
    default_out,
    drop_late_events,
    flag_overrides,
    resume_manifest,
)
from lmms.scenario import (
    Scenario,
    ScenarioError,
    apply_overrides,
    load_scenario,
    loads_toml,
    validate,
)

NAME = "run"


def add_parser(sub) -> None:
    """Register ``run`` on ``sub`` (the object ``ArgumentParser.add_subparsers`` returns)."""
    r = sub.add_parser("run", help="simulate a scenario (default: the paper's experiment)")
    r.add_argument("scenario", nargs="?", type=Path, help="scenario TOML file")
    r.add_argument("--history", type=int,
                   help="puck and robot history length (paper: 10, 30, 50, 100)")
    r.add_argument("--runs", type=int, help="independent runs (paper: 30)")
    r.add_argument("--duration", type=float,
                   help="simulated seconds; schedule events at or after it are dropped")
    add_overrides(r)
    add_common(r)
    add_reliability(r, every_default=None)


def scenario_from_args(args) -> tuple[Scenario, list[str]]:
    """Scenario from file/preset + flags + --set overrides, validated. Returns notes."""
    notes = []
    sc = load_scenario(args.scenario) if args.scenario else Scenario.paper()
    items = flag_overrides(args)
    if args.duration is not None:
        d = float(args.duration)
        sc = sc.copy()
        notes += drop_late_events(sc, d)
        items.append(f"run.duration={d!r}")
    sc = apply_overrides(sc, items) if items else validate(sc)
    return sc, notes


def command(args) -> int:
    """``lmms run``: simulate and save a result directory (``--checkpoint-every``: with
    checkpoints; ``--resume DIR``: continue a killed one)."""
    from lmms import checkpoint
    from lmms.resources import check_fits
    from lmms.runner import choose_driver, simulate

    notes: list[str] = []
    if args.resume is not None:
        out = Path(args.resume)
        man = resume_manifest(out, NAME, args)
        sc = loads_toml(man["scenario"], str(out / CHECKPOINT_DIR / checkpoint.MANIFEST))
        if args.threads is not None:
            sc = validate(sc.with_run(threads=args.threads))
        every = float(man["every"])
    else:
        sc, notes = scenario_from_args(args)
        out = check_out(args.out or default_out("run"), args.force)
        every = args.checkpoint_every
        if every is not None and not every > 0:
            raise ScenarioError(f"--checkpoint-every must be > 0 seconds, got {every!r}")
    check_fits(sc, driver=choose_driver(sc, sc.run.runs))  # memory, before any note
    if not args.quiet:
        for n in notes:
            print(f"note: {n}", file=sys.stderr)
        if args.resume is not None:
            print(f"resuming {out}", file=sys.stderr)
    ck = None if every is None else checkpoint.Checkpointing(out / CHECKPOINT_DIR, every,
                                                             extra={"command": NAME})
    res = simulate(sc, progress=None if not args.quiet else False, checkpoint=ck)
    res.save(out)
    if ck is not None:
        checkpoint.remove(ck.directory)
    if not args.quiet:
        m = res.meta
        print(f"{sc.run.runs} runs x {sc.run.duration:g} s of {sc.robots.count} robots in "
              f"{m['wall_seconds']:.1f} s wall ({m['env_ticks_per_second']:,.0f} env-ticks/s)",
              file=sys.stderr)
    print(f"wrote {out}")
    return 0

"""Command line: ``lmms run``, ``lmms reproduce``, ``lmms plot``, ``lmms scale``. Bad input exits
with status 2 and one line."""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from lmms.scenario import Scenario, ScenarioError, apply_overrides, load_scenario, validate


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, status 2, no usage dump
        self.exit(2, f"{self.prog}: error: {message}\n")


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, help="master seed (default: the scenario's, 0)")
    p.add_argument("--threads", type=int,
                   help="CPU cores to use (default: all): many small runs are split over "
                        "that many worker processes, one large swarm uses Taichi threads; "
                        "results do not depend on it")
    p.add_argument("--out", type=Path, help="output directory")
    p.add_argument("--quiet", action="store_true", help="no progress bar or messages")


def build_parser() -> argparse.ArgumentParser:
    """The ``lmms`` argument parser."""
    ap = _Parser(prog="lmms", description="Simulate large-scale minimalist multi-robot systems "
                 "(Jones & Mataric 2003 division of labour).")
    from lmms import __version__

    ap.add_argument("--version", action="version", version=f"lmms {__version__}")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)
    r = sub.add_parser("run", help="simulate a scenario (default: the paper's experiment)")
    r.add_argument("scenario", nargs="?", type=Path, help="scenario TOML file")
    r.add_argument("--history", type=int,
                   help="puck and robot history length (paper: 10, 30, 50, 100)")
    r.add_argument("--runs", type=int, help="independent runs (paper: 30)")
    r.add_argument("--duration", type=float,
                   help="simulated seconds; schedule events at or after it are dropped")
    r.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="SECTION.KEY=VALUE", help="override a scenario field (repeatable)")
    _add_common(r)

    from lmms import experiments as ex

    rp = sub.add_parser(
        "reproduce", help="the paper's history-length study: Fig. 1, Fig. 2, claims report",
        description="Run Jones & Mataric's study (default: history lengths 10,30,50,100 x 30 "
        "runs x 30000 s, 20 robots, 50 pucks, red pucks 30% -> 80% at 10000 s -> 50% at "
        "20000 s) as one batched simulation, and write DIR/H<h>/ result directories, "
        "fig1.png, fig2.png, summary.csv and report.md (the paper's three claims, PASS/FAIL). "
        "A --duration below 30000 s keeps three phases: the changes move to duration/3 and "
        "2*duration/3 (rounded to a multiple of 50 s); a longer one keeps them at 10000 and "
        "20000 s. The exit status is 0 whatever the verdicts.")
    rp.add_argument("--runs", type=int, default=ex.PAPER_RUNS,
                    help=f"runs per history length (default: {ex.PAPER_RUNS}, the paper's)")
    rp.add_argument("--histories", default=",".join(map(str, ex.PAPER_HISTORIES)),
                    metavar="H,H,...",
                    help="comma-separated history lengths, puck = robot (default: "
                         f"{','.join(map(str, ex.PAPER_HISTORIES))})")
    rp.add_argument("--duration", type=float, default=ex.PAPER_DURATION,
                    help="simulated seconds per run (default: 30000); shorter: the two "
                         "proportion changes are scaled to duration/3 and 2*duration/3")
    _add_common(rp)

    from lmms import scale as sc_

    sp = sub.add_parser(
        "scale", help="scaling study: speed and division of labour from 20 robots to millions",
        description="Simulate the paper's experiment once per swarm size N and write DIR/"
        "scale.csv (one row per N: throughput, memory, convergence, accuracy, fluctuation, "
        "switching and foraging rates), scale.png, scale.json and N<n>/ result directories. "
        "constant-density grows the arena and the pucks with N (20 robots and 50 pucks per "
        "315 m^2); fixed-arena crowds the paper's arena (sizes that do not fit are rejected). "
        "The proportion changes are at duration/3 and 2*duration/3 below 30000 s (as in lmms "
        f"reproduce). From {sc_.LARGE_N} robots up each N runs once.")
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
    _add_common(sp)

    pl = sub.add_parser(
        "plot", help="redraw fig1.png and fig2.png from saved results (no simulation)",
        description="Redraw the paper's Fig. 1 and Fig. 2 from result directories (lmms run "
        "or lmms reproduce H<h>/ outputs) or from reproduce output directories, without "
        "simulating.")
    pl.add_argument("results", nargs="+", type=Path, metavar="RESULT_DIR",
                    help="a result directory, or a reproduce output holding H<h>/ ones")
    pl.add_argument("--out", type=Path,
                    help="where to write fig1.png and fig2.png (default: the common parent "
                         "of the result directories, i.e. the reproduce directory)")
    from lmms import cli_models

    cli_models.add_commands(sub)  # calibrate, compare, tradeoff (the models' level)
    return ap


def _scenario_from_args(args) -> tuple[Scenario, list[str]]:
    """Scenario from file/preset + flags + --set overrides, validated. Returns notes."""
    notes = []
    sc = load_scenario(args.scenario) if args.scenario else Scenario.paper()
    items = []
    if args.history is not None:
        items += [f"controller.puck_history={args.history}",
                  f"controller.robot_history={args.history}"]
    if args.runs is not None:
        items.append(f"run.runs={args.runs}")
    if args.seed is not None:
        items.append(f"run.seed={args.seed}")
    if args.threads is not None:
        items.append(f"run.threads={args.threads}")
    items += list(args.overrides)
    if args.duration is not None:
        d = float(args.duration)
        dropped = [e for e in sc.schedule.events if e.time >= d]
        if dropped and d > 0:
            sc = sc.copy()
            sc.schedule.events = [e for e in sc.schedule.events if e.time < d]
            notes.append("schedule events at " + ", ".join(f"{e.time:g} s" for e in dropped)
                         + f" fall at or after --duration {d:g} s and are dropped")
        items.append(f"run.duration={d!r}")
    sc = apply_overrides(sc, items) if items else validate(sc)
    return sc, notes


def _default_out(prefix: str) -> Path:
    return Path("lmms-results") / f"{prefix}-{time.strftime('%Y%m%d-%H%M%S')}"


def cmd_run(args) -> int:
    """``lmms run``: simulate and save a result directory."""
    from lmms.runner import simulate

    sc, notes = _scenario_from_args(args)
    if not args.quiet:
        for n in notes:
            print(f"note: {n}", file=sys.stderr)
    out = args.out or _default_out("run")
    res = simulate(sc, progress=None if not args.quiet else False)
    res.save(out)
    if not args.quiet:
        m = res.meta
        print(f"{sc.run.runs} runs x {sc.run.duration:g} s of {sc.robots.count} robots in "
              f"{m['wall_seconds']:.1f} s wall ({m['env_ticks_per_second']:,.0f} env-ticks/s)",
              file=sys.stderr)
    print(f"wrote {out}")
    return 0


def cmd_reproduce(args) -> int:
    """``lmms reproduce``: the paper's study, its figures, summary and claims report."""
    from lmms import experiments as ex

    histories = ex.parse_histories(args.histories)
    # Validate everything before the (long) simulation starts.
    ex.study_scenario(histories, args.runs, args.duration,
                      0 if args.seed is None else args.seed,
                      0 if args.threads is None else args.threads)
    out = args.out or _default_out("reproduce")
    if not args.quiet:
        print(f"{len(histories)} history lengths ({','.join(map(str, histories))}) x "
              f"{args.runs} runs x {args.duration:g} s ...", file=sys.stderr)
    rep = ex.reproduce(histories, runs=args.runs, duration=args.duration,
                       seed=0 if args.seed is None else args.seed,
                       threads=0 if args.threads is None else args.threads, out=out,
                       progress=None if not args.quiet else False)
    if not args.quiet:
        info = rep.run_info
        print(f"simulated in {info['simulation_seconds']:.1f} s "
              f"({info['env_ticks_per_second']:,.0f} env-ticks/s), "
              f"{info['wall_seconds']:.1f} s in all", file=sys.stderr)
        for c in rep.claims:
            print(f"claim {c.number}: {c.verdict}: {c.numbers}", file=sys.stderr)
    print(f"wrote {out}")
    return 0


def cmd_scale(args) -> int:
    """``lmms scale``: one simulation per swarm size; scale.csv, scale.png, scale.json."""
    from lmms import scale as sc_

    robots = sc_.parse_robots(args.robots)
    kw = dict(mode=args.mode, history=args.history, duration=args.duration, runs=args.runs,
              seed=0 if args.seed is None else args.seed,
              threads=0 if args.threads is None else args.threads, backend=args.backend,
              driver=args.driver)
    scs = sc_.plan_study(robots, **kw)  # everything is checked before the first simulation
    out = args.out or _default_out("scale")
    say = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    say(f"{len(scs)} swarm sizes ({','.join(map(str, robots))}), {args.mode}, H={args.history},"
        f" {args.duration:g} s ...")

    def on_start(sc, i, count):
        say(f"[{i + 1}/{count}] N={sc.robots.count}: {sc.run.runs} run(s), arena "
            f"{sc.arena.area:g} m^2, {sc.pucks.count} pucks ...")

    def on_done(row, i, count):
        say(f"[{i + 1}/{count}] N={row['robots']}: {row['wall_seconds'] or 0:.1f} s, "
            f"{row['robot_ticks_per_second'] or 0:,.0f} robot-ticks/s ({row['driver']} "
            f"driver), {row['bytes_per_robot'] or 0:.0f} B/robot")

    rep = sc_.run_scale(robots, out=out, progress=None if not args.quiet else False,
                        on_start=on_start, on_done=on_done, **kw)
    say(f"{rep.info['wall_seconds']:.1f} s in all")
    print(f"wrote {out}")
    return 0


def cmd_plot(args) -> int:
    """``lmms plot``: redraw Fig. 1 and Fig. 2 from saved result directories."""
    from lmms import experiments as ex

    for path in ex.redraw(args.results, args.out):
        print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``lmms`` console script."""
    os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")  # no network call at init
    os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")  # stdout is for results
    args = build_parser().parse_args(argv)
    from lmms import cli_models

    rc = cli_models.run_command(args)
    if rc is not None:
        return rc
    handlers = {"run": cmd_run, "reproduce": cmd_reproduce, "plot": cmd_plot,
                "scale": cmd_scale}
    fn = handlers.get(args.command)
    return 2 if fn is None else run_guarded(fn, args)


def run_guarded(fn, args) -> int:
    """Run one subcommand and return its exit status: bad input (a scenario error, a missing
    or unreadable file) prints one line on stderr and gives 2, Ctrl-C gives 130."""
    try:
        return fn(args)
    except ScenarioError as err:
        print(f"lmms: error: {err}", file=sys.stderr)
        return 2
    except (FileNotFoundError, IsADirectoryError, PermissionError) as err:
        print(f"lmms: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("lmms: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

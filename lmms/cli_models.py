"""Command line for the three levels of model: ``lmms calibrate``, ``lmms compare``,
``lmms tradeoff``.

:func:`add_commands` registers the three subcommands on the ``lmms`` parser's subparsers
object; :func:`run_command` runs one of them (``None`` when the parsed command is not one of
these). Bad input exits with status 2 and one line, before any simulation. ``python -m
lmms.cli_models ...`` runs them on their own (:func:`main`).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from lmms.cli import _default_out, _Parser, run_guarded
from lmms.scenario import Scenario, ScenarioError, load_scenario, save_scenario, validate

COMMANDS: tuple[str, ...] = ("calibrate", "compare", "tradeoff")



def add_commands(sub) -> None:
    """Register ``calibrate``, ``compare`` and ``tradeoff`` on ``sub`` (the object returned by
    ``ArgumentParser.add_subparsers``)."""
    from lmms import calibrate as cal_
    from lmms import compare as cmp_

    c = sub.add_parser(
        "calibrate", help="measure the observation model of the DES and ODE levels in a short "
        "embodied simulation; write the scenario with a [model] table",
        description="Run a short embodied simulation of the scenario (default: the paper "
        f"preset; {cal_.DEFAULT_RUNS} runs x {cal_.DEFAULT_DURATION:g} s) and measure the mean "
        "time between two observations of a robot and the mean numbers of pucks and robots "
        "seen per observation; write the scenario to FILE with these in its [model] table "
        "(interval_cv is not measured: it keeps its default). Schedule events at or after "
        "--duration are dropped for the calibration runs only.")
    c.add_argument("scenario", nargs="?", type=Path, help="scenario TOML file")
    c.add_argument("--out", type=Path, required=True, metavar="FILE",
                   help="calibrated scenario TOML to write")
    c.add_argument("--runs", type=int, default=cal_.DEFAULT_RUNS,
                   help=f"embodied runs (default: {cal_.DEFAULT_RUNS})")
    c.add_argument("--duration", type=float, default=cal_.DEFAULT_DURATION,
                   help=f"simulated seconds per run (default: {cal_.DEFAULT_DURATION:g})")
    _common(c)

    p = sub.add_parser(
        "compare", help="run one scenario at the three levels (embodied, DES, ODE) and "
        "compare them: compare.json, compare.png",
        description="Run the scenario (default: the paper preset) with the embodied model, "
        "the stochastic well-mixed model (DES) and the macroscopic mean-field model (ODE), "
        "calibrating the latter two first unless the scenario has a [model] table, and write "
        "DIR/compare.json (per level: wall seconds, switches per robot-hour, steady state and "
        "convergence time per phase; RMS differences of the mean red share), compare.png, "
        "scenario.toml and embodied/, des/, ode/ result directories. Without SCENARIO, "
        "--duration below 30000 s moves the paper's two changes to duration/3 and "
        "2*duration/3 (as lmms reproduce); with one, events at or after --duration are "
        "dropped (as lmms run). --robots changes robots.count only (arena and pucks stay) "
        "and discards a [model] table measured for another count.")
    p.add_argument("scenario", nargs="?", type=Path, help="scenario TOML file")
    p.add_argument("--history", type=int, help="puck and robot history length")
    p.add_argument("--runs", type=int, help="embodied and DES runs (default: the scenario's)")
    p.add_argument("--robots", type=int, help="number of robots (robots.count)")
    p.add_argument("--duration", type=float,
                   help="simulated seconds per run (default: the scenario's; paper 30000)")
    p.add_argument("--calibration-runs", type=int, default=cal_.DEFAULT_RUNS,
                   help=f"embodied runs of the calibration (default: {cal_.DEFAULT_RUNS})")
    p.add_argument("--calibration-duration", type=float, default=cal_.DEFAULT_DURATION,
                   help="seconds per calibration run (default: "
                        f"{cal_.DEFAULT_DURATION:g})")
    _common(p, out_help="output directory")

    t = sub.add_parser(
        "tradeoff", help="the history-length trade-off from the ODE: convergence time, "
        "overshoot and switching rate; tradeoff.json, tradeoff.png",
        description="Sweep the history length (puck = robot history) with the macroscopic "
        "model and draw convergence time, overshoot and switching rate against it; map the "
        "overshoot over (history length x ratio of pucks to robots seen per observation); "
        "check two map points against the DES; overlay embodied points from a saved lmms "
        "reproduce output (--reproduce DIR). The observation model is the scenario's [model] "
        "table where set, else the geometry. A range with more than --points lengths is "
        "subsampled, log-spaced (the ODE's cost grows with H).")
    t.add_argument("scenario", nargs="?", type=Path,
                   help="scenario TOML file (default: the --reproduce results' scenario, "
                        "else the paper preset)")
    t.add_argument("--histories", default="1:200", metavar="A:B|H,H,...",
                   help="history lengths: a range A:B (or A:B:STEP) or a comma list "
                        "(default: 1:200)")
    t.add_argument("--points", type=int, default=cmp_.DEFAULT_POINTS,
                   help="at most this many history lengths in the ODE sweep (default: "
                        f"{cmp_.DEFAULT_POINTS})")
    t.add_argument("--ratios", default=",".join(f"{r:g}" for r in cmp_.DEFAULT_RATIOS),
                   metavar="R,R,...",
                   help="pucks/robots seen per observation on the overshoot map (default: "
                        f"{','.join(f'{r:g}' for r in cmp_.DEFAULT_RATIOS)}; the scenario's "
                        "own ratio is added)")
    t.add_argument("--des-runs", type=int, default=cmp_.DEFAULT_DES_RUNS,
                   help=f"DES runs per check point (default: {cmp_.DEFAULT_DES_RUNS})")
    t.add_argument("--reproduce", type=Path, metavar="DIR",
                   help="a saved lmms reproduce output (DIR/H*/ result directories) to overlay")
    t.add_argument("--workers", type=int,
                   help="processes for the ODE sweep (default: the CPU count)")
    t.add_argument("--seed", type=int, help="DES seed (default: the scenario's)")
    t.add_argument("--out", type=Path, help="output directory")
    t.add_argument("--quiet", action="store_true", help="no progress messages")


def _common(p: argparse.ArgumentParser, out_help: str | None = None) -> None:
    p.add_argument("--seed", type=int, help="master seed (default: the scenario's, 0)")
    p.add_argument("--threads", type=int,
                   help="CPU threads for Taichi (default: all cores); results do not depend "
                        "on it")
    if out_help is not None:
        p.add_argument("--out", type=Path, help=out_help)
    p.add_argument("--quiet", action="store_true", help="no progress bar or messages")


def _finite_arg(name: str, value: float | None) -> None:
    if value is not None and not math.isfinite(value):
        raise ScenarioError(f"{name} must be a finite number of seconds, got {value!r}")


def compare_scenario(path: Path | None, *, history: int | None = None,
                     runs: int | None = None, robots: int | None = None,
                     duration: float | None = None, seed: int | None = None,
                     threads: int | None = None) -> tuple[Scenario, list[str]]:
    """The validated scenario ``lmms compare`` runs, and notes for the user (see its
    description: --duration moves the paper preset's changes, drops a file's late events)."""
    from lmms.experiments import study_events

    notes: list[str] = []
    sc = load_scenario(path) if path is not None else Scenario.paper()
    sc = sc.copy()
    if history is not None:
        sc.controller.puck_history = history
        sc.controller.robot_history = history
    if robots is not None and robots != sc.robots.count:
        if not sc.model.is_empty():
            notes.append(f"the [model] table was measured for {sc.robots.count} robots; "
                         f"--robots {robots} discards it (the run recalibrates)")
            sc.model = type(sc.model)()
        sc.robots.count = robots
    if runs is not None:
        sc.run.runs = runs
    if seed is not None:
        sc.run.seed = seed
    if threads is not None:
        sc.run.threads = threads
    if duration is not None:
        _finite_arg("--duration", duration)
        d = float(duration)
        if path is None:
            sc.schedule.events = study_events(d, sc.run.switch_window)
        else:
            dropped = [e for e in sc.schedule.events if e.time >= d]
            if dropped and d > 0:
                sc.schedule.events = [e for e in sc.schedule.events if e.time < d]
                notes.append("schedule events at " + ", ".join(f"{e.time:g} s" for e in dropped)
                             + f" fall at or after --duration {d:g} s and are dropped")
        sc.run.duration = d
    return validate(sc), notes


def _parse_ratios(text: str) -> list[float]:
    try:
        vals = [float(x) for x in str(text).split(",")]
    except ValueError:
        raise ScenarioError(f"--ratios must be a comma list of positive numbers, got "
                            f"{text!r}") from None
    if not vals or any(not (math.isfinite(v) and v > 0) for v in vals):
        raise ScenarioError(f"--ratios must be a comma list of positive numbers, got {text!r}")
    return vals


def cmd_calibrate(args) -> int:
    """``lmms calibrate``: measure the observation model; write the calibrated scenario."""
    from lmms import calibrate as cal_

    sc = load_scenario(args.scenario) if args.scenario else Scenario.paper()
    if args.threads is not None:
        sc = sc.copy()
        sc.run.threads = args.threads
        validate(sc)
    _finite_arg("--duration", args.duration)
    cal_.calibration_scenario(sc, args.runs, args.duration, args.seed)  # checks first
    if args.out.is_dir():
        raise ScenarioError(f"--out {args.out}: is a directory; give a file name "
                            "(e.g. calibrated.toml)")
    quiet = args.quiet
    if not quiet:
        print(f"calibrating: {args.runs} embodied runs x {args.duration:g} s of "
              f"{sc.robots.count} robots ...", file=sys.stderr)
    cal = cal_.run_calibration(sc, args.runs, args.duration, args.seed,
                               progress=None if not quiet else False)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_scenario(cal.scenario, args.out)
    if not quiet:
        m = cal.model
        print(f"{cal.wall_seconds:.1f} s: interval_mean {m.interval_mean:.3f} s, pucks_mean "
              f"{m.pucks_mean:.3f}, robots_mean {m.robots_mean:.3f} per observation "
              f"({int(cal.result.observations.sum())} observations; interval_cv not measured)",
              file=sys.stderr)
    print(f"wrote {args.out}")
    return 0


def cmd_compare(args) -> int:
    """``lmms compare``: the three levels on one scenario; compare.json, compare.png."""
    from lmms import calibrate as cal_
    from lmms import compare as cmp_

    sc, notes = compare_scenario(args.scenario, history=args.history, runs=args.runs,
                                 robots=args.robots, duration=args.duration, seed=args.seed,
                                 threads=args.threads)
    _finite_arg("--calibration-duration", args.calibration_duration)
    if sc.model.is_empty():  # check the calibration's settings before anything runs
        cal_.calibration_scenario(sc, args.calibration_runs, args.calibration_duration,
                                  (sc.run.seed + 1) % 2**32)
    cmp_._check_models(sc)
    say = None if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    for n in notes:
        if say:
            say(f"note: {n}")
    out = args.out or _default_out("compare")
    rep = cmp_.compare(sc, out=out, calibration_runs=args.calibration_runs,
                       calibration_duration=args.calibration_duration,
                       progress=None if not args.quiet else False, say=say)
    if say:
        d = rep.data
        say("RMS of the mean red share: " + ", ".join(
            f"{k} {v:.4f}" for k, v in d["rms"].items() if v is not None))
        say("switches per robot-hour: " + ", ".join(
            f"{k} {v['switches_per_robot_hour']:.2f}" for k, v in d["levels"].items()
            if v["switches_per_robot_hour"] is not None))
    print(f"wrote {out}")
    return 0


def cmd_tradeoff(args) -> int:
    """``lmms tradeoff``: the ODE's history-length trade-off; tradeoff.json, tradeoff.png."""
    from lmms import compare as cmp_

    hs = cmp_.parse_history_spec(args.histories)
    ratios = _parse_ratios(args.ratios)
    if args.points < 2:
        raise ScenarioError(f"--points must be >= 2, got {args.points}")
    if args.des_runs < 1:
        raise ScenarioError(f"--des-runs must be >= 1, got {args.des_runs}")
    if args.workers is not None and args.workers < 1:
        raise ScenarioError(f"--workers must be >= 1, got {args.workers}")
    if args.seed is not None and not 0 <= args.seed < 2**32:
        raise ScenarioError(f"--seed must be in [0, 2**32), got {args.seed}")
    sc = load_scenario(args.scenario) if args.scenario else None
    if args.reproduce is not None and not args.reproduce.is_dir():
        raise ScenarioError(f"--reproduce {args.reproduce}: no such directory")
    say = None if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    out = args.out or _default_out("tradeoff")
    rep = cmp_.tradeoff(sc, hs, out=out, points=args.points, ratios=ratios,
                        reproduce=args.reproduce, des_runs=args.des_runs, seed=args.seed,
                        workers=args.workers, say=say)
    if say:
        for n in rep.data["notes"]:
            say(f"note: {n}")
        say(f"{rep.data['wall_seconds']:.1f} s in all")
    print(f"wrote {out}")
    return 0


def run_command(args) -> int | None:
    """Run ``args.command`` if it is one of :data:`COMMANDS` and return its exit status
    (2 with one line on stderr for bad input); ``None`` for any other command."""
    handlers = {"calibrate": cmd_calibrate, "compare": cmd_compare, "tradeoff": cmd_tradeoff}
    fn = handlers.get(getattr(args, "command", None))
    if fn is None:
        return None
    return run_guarded(fn, args)


def build_parser() -> argparse.ArgumentParser:
    """A stand-alone parser with only these three subcommands (``python -m
    lmms.cli_models``; the ``lmms`` script registers them on its own parser)."""
    ap = _Parser(prog="lmms", description="Three levels of model: calibrate, compare, tradeoff.")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)
    add_commands(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m lmms.cli_models``."""
    os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
    os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")
    args = build_parser().parse_args(argv)
    rc = run_command(args)
    return 2 if rc is None else rc


if __name__ == "__main__":
    sys.exit(main())

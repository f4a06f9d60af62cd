"""``lmms calibrate``: measure the observation model of the DES and ODE levels in a short
embodied simulation; write the scenario with a ``[model]`` table."""

from __future__ import annotations

import sys
from pathlib import Path

from lmms.cli.common import TAICHI_THREADS_HELP, add_common, finite_arg
from lmms.scenario import Scenario, ScenarioError, load_scenario, save_scenario, validate
from lmms.studies import calibrate as cal_

NAME = "calibrate"


def add_parser(sub) -> None:
    """Register ``calibrate`` on ``sub``."""
    c = sub.add_parser(
        "calibrate", help="measure the observation model of the DES and ODE levels in a short "
        "embodied simulation; write the scenario with a [model] table",
        description="Run a short embodied simulation of the scenario (default: the paper "
        f"preset; {cal_.DEFAULT_RUNS} runs x {cal_.DEFAULT_DURATION:g} s) and measure the mean "
        "time between two observations of a robot and the mean numbers of pucks and robots "
        "seen per observation; write the scenario to FILE with these in its [model] table "
        "and, by the observer's task, the task-conditional sighting model (pucks_other_rate, "
        "pucks_own_extra, robots_own_bias, pucks_repeat, robots_repeat and their decays). "
        "Schedule events at "
        "or after "
        "--duration are dropped for the calibration runs only.")
    c.add_argument("scenario", nargs="?", type=Path, help="scenario TOML file")
    c.add_argument("--out", type=Path, required=True, metavar="FILE",
                   help="calibrated scenario TOML to write")
    c.add_argument("--runs", type=int, default=cal_.DEFAULT_RUNS,
                   help=f"embodied runs (default: {cal_.DEFAULT_RUNS})")
    c.add_argument("--duration", type=float, default=cal_.DEFAULT_DURATION,
                   help=f"simulated seconds per run (default: {cal_.DEFAULT_DURATION:g})")
    add_common(c, threads_help=TAICHI_THREADS_HELP, out=False)


def command(args) -> int:
    """``lmms calibrate``: measure the observation model; write the calibrated scenario."""
    sc = load_scenario(args.scenario) if args.scenario else Scenario.paper()
    if args.threads is not None:
        sc = sc.copy()
        sc.run.threads = args.threads
        validate(sc)
    finite_arg("--duration", args.duration)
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
        print(f"{cal.wall_seconds:.1f} s: interval_mean {m.interval_mean:.3f} s, interval_cv "
              f"{m.interval_cv}, pucks_mean {m.pucks_mean:.3f}, robots_mean "
              f"{m.robots_mean:.3f} per observation "
              f"({int(cal.result.observations.sum())} observations)", file=sys.stderr)
        if m.pucks_other_rate is not None:
            print(f"task-conditional: pucks_other_rate {m.pucks_other_rate:.3f}, "
                  f"pucks_own_extra {m.pucks_own_extra:.3f}, robots_own_bias "
                  f"{m.robots_own_bias:.3f}, pucks_repeat {m.pucks_repeat:.3f} (decay "
                  f"{m.pucks_repeat_decay:.3f}), robots_repeat {m.robots_repeat:.3f} (decay "
                  f"{m.robots_repeat_decay:.3f})", file=sys.stderr)
            for row in cal_.sightings_table(cal.result):
                print(f"  robots on {row['task']}: {row['own_pucks_per_obs']:.3f} own-type and "
                      f"{row['other_pucks_per_obs']:.3f} other pucks, "
                      f"{row['own_robots_per_obs']:.3f} own-task and "
                      f"{row['other_robots_per_obs']:.3f} other robots per observation "
                      f"(own puck share {row['own_puck_share']:.3f})", file=sys.stderr)
    print(f"wrote {args.out}")
    return 0

"""``lmms compare``: one scenario at the three levels (embodied, DES, ODE); compare.json,
compare.png."""

from __future__ import annotations

from pathlib import Path

from lmms.checkpoint import CHECKPOINT_DIR, STUDY
from lmms.cli.common import (
    TAICHI_THREADS_HELP,
    add_common,
    add_reliability,
    check_out,
    default_out,
    drop_late_events,
    finite_arg,
    resume_manifest,
    say_on_stderr,
)
from lmms.resources import check_fits
from lmms.runner import choose_driver
from lmms.scenario import Scenario, ScenarioError, load_scenario, loads_toml, validate
from lmms.studies import calibrate as cal_
from lmms.studies.common import check_well_mixed, study_events
from lmms.studies.compare import compare

NAME = "compare"


def add_parser(sub) -> None:
    """Register ``compare`` on ``sub``."""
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
    p.add_argument("--model", type=Path, metavar="FILE",
                   help="take the [model] table of scenario FILE (e.g. written by lmms "
                   "calibrate at another history length or swarm size at the same density) "
                   "instead of the scenario's; kept whatever --history or --robots say")
    p.add_argument("--plain", action="store_true",
                   help="the plain well-mixed observation model: drop the task-conditional "
                   "fields of the [model] table (the numbers before they existed)")
    p.add_argument("--duration", type=float,
                   help="simulated seconds per run (default: the scenario's; paper 30000)")
    p.add_argument("--calibration-runs", type=int, default=cal_.DEFAULT_RUNS,
                   help=f"embodied runs of the calibration (default: {cal_.DEFAULT_RUNS})")
    p.add_argument("--calibration-duration", type=float, default=cal_.DEFAULT_DURATION,
                   help="seconds per calibration run (default: "
                        f"{cal_.DEFAULT_DURATION:g})")
    add_common(p, threads_help=TAICHI_THREADS_HELP)
    add_reliability(p, every_default=CHECKPOINT_EVERY)


def _fmt(x, spec: str) -> str:
    """``x`` formatted with ``spec``, or "-" for ``None``."""
    return "-" if x is None else format(x, spec)


#: ``--checkpoint-every`` default of ``lmms compare`` (simulated seconds).
CHECKPOINT_EVERY = 3000.0


def compare_scenario(path: Path | None, *, history: int | None = None,
                     runs: int | None = None, robots: int | None = None,
                     duration: float | None = None, seed: int | None = None,
                     threads: int | None = None, model: Path | None = None,
                     plain: bool = False) -> tuple[Scenario, list[str]]:
    """The validated scenario ``lmms compare`` runs (its embodied world checked against this
    machine's memory), and notes for the user (see its description: --duration moves the
    paper preset's changes, drops a file's late events)."""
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
    if model is not None:
        sc.model = load_scenario(model).model
        if sc.model.is_empty():
            raise ScenarioError(f"--model {model}: has no [model] table (lmms calibrate "
                                "writes one)")
    if plain:
        for name in ("pucks_other_rate", "pucks_own_extra", "robots_own_bias", "pucks_repeat",
                     "robots_repeat", "pucks_repeat_decay", "robots_repeat_decay"):
            setattr(sc.model, name, None)
    sc = sc.with_run(runs, seed, threads)
    if duration is not None:
        finite_arg("--duration", duration)
        d = float(duration)
        if path is None:
            sc.schedule.events = study_events(d, sc.run.switch_window)
        else:
            notes += drop_late_events(sc, d)
        sc.run.duration = d
    validate(sc)
    check_fits(sc, driver=choose_driver(sc, sc.run.runs))  # memory, before any note
    return sc, notes


def command(args) -> int:
    """``lmms compare``: the three levels on one scenario; compare.json, compare.png."""
    if args.resume is not None:
        defaults = {"calibration_runs": cal_.DEFAULT_RUNS,
                    "calibration_duration": cal_.DEFAULT_DURATION,
                    "checkpoint_every": CHECKPOINT_EVERY}
        st = resume_manifest(args.resume, NAME, args, defaults, STUDY)
        sc = loads_toml(st["scenario"], str(args.resume / CHECKPOINT_DIR / STUDY))
        compare(sc, out=args.resume, calibration_runs=st["calibration_runs"],
                calibration_duration=st["calibration_duration"], threads=args.threads,
                progress=None if not args.quiet else False, say=say_on_stderr(args.quiet),
                checkpoint_every=st["checkpoint_every"], resume=True)
        print(f"wrote {args.resume}")
        return 0
    sc, notes = compare_scenario(args.scenario, history=args.history, runs=args.runs,
                                 robots=args.robots, duration=args.duration, seed=args.seed,
                                 threads=args.threads, model=args.model, plain=args.plain)
    every = args.checkpoint_every or None  # 0: off
    if every is not None and not every > 0:
        raise ScenarioError(f"--checkpoint-every must be > 0 seconds (0: off), got {every!r}")
    finite_arg("--calibration-duration", args.calibration_duration)
    if sc.model.is_empty():  # check the calibration's settings before anything runs
        cal_.calibration_scenario(sc, args.calibration_runs, args.calibration_duration,
                                  (sc.run.seed + 1) % 2**32)
    check_well_mixed(sc, will_calibrate=sc.model.is_empty())
    out = check_out(args.out or default_out("compare"), args.force)
    say = say_on_stderr(args.quiet)
    for n in notes:
        if say:
            say(f"note: {n}")
    rep = compare(sc, out=out, calibration_runs=args.calibration_runs,
                  calibration_duration=args.calibration_duration,
                  progress=None if not args.quiet else False, say=say,
                  checkpoint_every=every)
    if say:
        d = rep.data
        say("RMS of the mean red share: " + ", ".join(
            f"{k} {v:.4f}" for k, v in d["rms"].items() if v is not None))
        say("switches per robot-hour: " + ", ".join(
            f"{k} {v['switches_per_robot_hour']:.2f}" for k, v in d["levels"].items()
            if v["switches_per_robot_hour"] is not None))
        for pair, e in d["errors"].items():
            say(f"{pair}: RMS {_fmt(e['rms'], '.4f')}, steady state "
                + " / ".join(_fmt(x, '+.3f') for x in e["steady_state_diff"])
                + f", switch-rate ratio {_fmt(e['switch_rate_ratio'], '.2f')}, convergence "
                + " / ".join(_fmt(x, '+.0f') for x in e["convergence_time_diff"]) + " s")
    print(f"wrote {out}")
    return 0

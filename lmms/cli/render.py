"""``lmms render``: simulate one run and draw the arena at chosen times (PNG/SVG/PDF) or over
a span (animated GIF)."""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path

from lmms.cli.common import (
    TAICHI_THREADS_HELP,
    add_common,
    add_overrides,
    finite_arg,
    flag_overrides,
)
from lmms.recorder import Recorder, time_to_tick
from lmms.render import (
    ANIMATION_SUFFIXES,
    DENSITY_ABOVE,
    SNAPSHOT_SUFFIXES,
    VIEWS,
    GifRenderer,
    build_snapshot,
    choose_view,
    save_figure,
)
from lmms.scenario import Scenario, ScenarioError, apply_overrides, load_scenario, validate

NAME = "render"
#: Points per trail: trail frames are recorded every max(dt, trails / TRAIL_POINTS) seconds.
TRAIL_POINTS = 60


def add_parser(sub) -> None:
    """Register ``render`` on ``sub``."""
    p = sub.add_parser(
        "render", help="draw the arena of one run: snapshots (PNG) or an animation (GIF)",
        description="Simulate run R of the scenario (default: the paper preset) up to the "
        "last requested time and draw the arena: the wall, pucks by colour, robots as discs "
        "coloured by task with their heading, failed robots grey, optionally camera cones "
        "and trails; the title gives the time and the shares. --at T,T,... writes a snapshot "
        "(one panel per time; .png, .svg or .pdf), --gif START:END:STEP an animated GIF "
        f"(frames START, START+STEP, ..., END). Above {DENSITY_ABOVE} robots (or with --view "
        "density) it draws density maps of robots per task and pucks per type instead. A "
        "frame at T shows the world at tick ceil(T/dt), before a schedule event at T acts, "
        "as the result's samples do. Run R is the same as run R of lmms run with the same "
        "seed (runs 0..R are simulated, R is drawn).")
    p.add_argument("scenario", nargs="?", type=Path, help="scenario TOML file")
    p.add_argument("--history", type=int, help="puck and robot history length")
    p.add_argument("--run", type=int, default=0, metavar="R",
                   help="run index to draw, 0..run.runs-1 (default: 0)")
    when = p.add_mutually_exclusive_group(required=True)
    when.add_argument("--at", metavar="T[,T...]", help="snapshot times, seconds")
    when.add_argument("--gif", metavar="START:END:STEP",
                      help="animation span and frame step, seconds")
    p.add_argument("--cones", action="store_true", help="draw each robot's camera cone")
    p.add_argument("--trails", type=float, default=0.0, metavar="SECONDS",
                   help="draw each robot's path over the last SECONDS (default: 0, none)")
    p.add_argument("--view", choices=VIEWS, default="auto",
                   help=f"discs, density maps, or auto (density above {DENSITY_ABOVE} robots)")
    p.add_argument("--fps", type=float, default=10.0, help="GIF frames per second (default 10)")
    add_overrides(p)
    add_common(p, threads_help=TAICHI_THREADS_HELP, out=False)
    p.add_argument("--out", type=Path, required=True, metavar="FILE",
                   help="output file: .png/.svg/.pdf with --at, .gif with --gif")


def parse_times(text: str) -> list[float]:
    """``--at``: comma-separated finite seconds (ScenarioError otherwise)."""
    try:
        vals = [float(x) for x in str(text).split(",")]
    except ValueError:
        raise ScenarioError(f"--at must be comma-separated seconds, e.g. 0,500,5000; got "
                            f"{text!r}") from None
    for v in vals:
        finite_arg("--at", v)
    return vals


def parse_span(text: str) -> tuple[float, float, float]:
    """``--gif START:END:STEP`` (seconds): END > START, STEP > 0 (ScenarioError otherwise)."""
    parts = str(text).split(":")
    try:
        start, end, step = (float(x) for x in parts)
    except ValueError:
        raise ScenarioError(f"--gif must be START:END:STEP in seconds, e.g. 0:600:10; got "
                            f"{text!r}") from None
    for v in (start, end, step):
        finite_arg("--gif", v)
    if end <= start:
        raise ScenarioError(f"--gif {text}: the span is {'empty' if end == start else 'inverted'}"
                            " (END must be after START)")
    if step <= 0:
        raise ScenarioError(f"--gif {text}: STEP must be > 0 seconds")
    return start, end, step


def span_times(start: float, end: float, step: float) -> list[float]:
    """START, START+STEP, ... up to END (included when on the grid, to 1e-9 of a step)."""
    n = math.floor((end - start) / step + 1e-9)
    return [start + i * step for i in range(n + 1)]


def check_out(path: Path, allowed: tuple[str, ...], flag: str) -> None:
    """Fail (ScenarioError) unless ``path`` has one of the ``allowed`` suffixes, is not a
    directory, and its folder (or the nearest existing one above it) is writable."""
    if path.is_dir():
        raise ScenarioError(f"--out {path}: is a directory; give a file name")
    suffix = path.suffix.lower()
    if suffix not in allowed:
        raise ScenarioError(f"--out {path}: {flag} writes {', '.join(allowed)} files, not "
                            f"{suffix or 'a file without a suffix'}")
    folder = path.parent.resolve()
    while not folder.exists():
        folder = folder.parent
    if not folder.is_dir() or not os.access(folder, os.W_OK | os.X_OK):
        raise ScenarioError(f"--out {path}: cannot write in {folder}")


def render_scenario(args) -> Scenario:
    """The scenario from file/preset + --history/--seed/--threads + --set, validated."""
    sc = load_scenario(args.scenario) if args.scenario else Scenario.paper()
    items = flag_overrides(args)
    return apply_overrides(sc, items) if items else validate(sc)


def truncated(sc: Scenario, last: float) -> tuple[Scenario, list[str]]:
    """A copy of ``sc`` that runs only up to ``last`` seconds (rounded up to the sample
    interval, which must divide the duration), its later schedule events dropped, and the
    notes saying so. Run r's first ``last`` seconds are the same as in the full run."""
    si = sc.run.sample_interval
    dur = max(si, math.ceil(last / si - 1e-9) * si)
    if dur >= sc.run.duration:
        return sc, []
    out = sc.copy()
    late = [e.time for e in out.schedule.events if e.time >= dur]
    out.schedule.events = [e for e in out.schedule.events if e.time < dur]
    out.run.duration = dur
    notes = [f"simulating up to {dur:g} s only: the schedule events at "
             + ", ".join(f"{t:g} s" for t in late) + " do not happen in it"] if late else []
    return validate(out), notes


def recording_times(shown: list[float], trails: float, dt: float) -> list[float]:
    """The shown times and, for trails of ``trails`` seconds, the points before each."""
    times = set(shown)
    if trails > 0:
        step = max(dt, trails / TRAIL_POINTS)
        for t in shown:
            k = 1
            while t - k * step >= -1e-9 and k * step <= trails + 1e-9:
                times.add(max(0.0, t - k * step))
                k += 1
    return sorted(times)


def command(args) -> int:
    """``lmms render``: simulate run R and draw it; checks everything before simulating."""
    from lmms.runner import simulate

    say = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    sc = render_scenario(args)
    if args.gif is not None:
        check_out(args.out, ANIMATION_SUFFIXES, "--gif")
        shown = span_times(*parse_span(args.gif))
    else:
        check_out(args.out, SNAPSHOT_SUFFIXES, "--at")
        shown = parse_times(args.at)
    finite_arg("--trails", args.trails)
    if args.trails < 0:
        raise ScenarioError(f"--trails must be >= 0 seconds, got {args.trails:g}")
    if not (math.isfinite(args.fps) and args.fps > 0):
        raise ScenarioError(f"--fps must be > 0, got {args.fps:g}")
    Recorder(shown, args.run).check(sc)  # times inside the run, a known run index
    view = choose_view(sc, args.view)
    notes = []
    if view == "density" and (args.cones or args.trails > 0):
        notes.append("the density view draws no cones or trails")
    trails = args.trails if view == "discs" else 0.0
    times = recording_times(shown, trails, sc.run.dt)
    run_sc, more = truncated(sc, max(times))
    for n in notes + more:
        say(f"note: {n}")

    dt = sc.run.dt
    gif = None
    if args.gif is not None:
        gif = GifRenderer(sc, args.out, [time_to_tick(t, dt) for t in shown], cones=args.cones,
                          trails=trails, view=view, fps=args.fps)
    rec = Recorder(times, args.run, on_frame=None if gif is None else gif.add)
    say(f"rendering run {args.run} of {sc.robots.count} robots up to "
        f"{run_sc.run.duration:g} s ({len(shown)} frame(s), {view} view) ...")
    t0 = time.perf_counter()
    simulate(run_sc, runs=args.run + 1, processes=[rec], progress=None if not args.quiet
             else False)
    t1 = time.perf_counter()
    if gif is not None:
        gif.finish()
        drawn = f"{gif.n_frames} GIF frames"
    else:
        ticks = {time_to_tick(t, dt) for t in shown}
        frames = [f for f in rec.frames if f.tick in ticks]
        fig = build_snapshot(frames, sc, cones=args.cones, trails=trails,
                             history=rec.frames, view=view)
        save_figure(fig, args.out)
        drawn = f"{len(frames)} panel(s)"
    say(f"simulated in {t1 - t0:.1f} s, drew {drawn} in {time.perf_counter() - t1:.1f} s")
    print(f"wrote {args.out}")
    return 0

"""Record the embodied world at chosen times: a SimPy process on the runner's timeline.

A :class:`Recorder` is a user process for :func:`lmms.runner.simulate`: it wakes at the
requested times only, copies one run's robots and pucks out of the Taichi fields
(:meth:`World.state`) and keeps them as :class:`Frame` objects of NumPy arrays. Between
frames it costs nothing, and a simulation without a recorder runs no extra process at all::

    from lmms import Scenario, simulate
    from lmms.recorder import Recorder

    sc = Scenario.paper(history=30)
    sc.run.duration = 600.0
    sc.schedule.events = []                       # the paper's changes come after 600 s
    rec = Recorder([0.0, 300.0, 600.0], run=0)
    res = simulate(sc, runs=1, processes=[rec])   # the Result is the same as without rec
    f = rec.frames[-1]                            # Frame at 600 s
    f.x, f.y, f.heading, f.task, f.status, f.behaviour, f.puck_x, f.puck_y, f.puck_type

Timing rule: a time ``T`` (seconds) is recorded at tick ``ceil(T / dt)`` (the rule the runner
uses for schedule events), and the frame shows the world *before* anything else scheduled at
that tick acts (a proportion change at ``T``, another process), as the Result's samples do.
The recorder gets this without touching the runner: it wakes half a tick early, by which time
the physics process has already advanced the kernels to that tick (it never steps past the
next pending event, and this wake-up is one).

The run to record is chosen by run index (``world.run_ids``): recording run ``r`` needs a
simulation of at least ``r + 1`` runs; run ``r`` is the same whatever the number of runs,
since every random draw is keyed by (seed, run, ...).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from lmms.kernels.status import ACTIVE
from lmms.scenario import Scenario, ScenarioError


@dataclass(frozen=True)
class Frame:
    """One run's robots and pucks at one tick, by robot id and puck slot.

    Robot arrays have one entry per robot slot (N, including slots for robots that
    perturbations may add): ``x``, ``y`` (m, arena centre at 0), ``heading`` (rad, from the
    x axis, counter-clockwise), ``task`` (index into ``scenario.tasks.names``), ``status``
    (:mod:`lmms.kernels.status`: 0 GONE = empty slot, 1 ACTIVE, 2 STOPPED = failed in place)
    and ``behaviour`` (:data:`lmms.kernels.behaviours.BEHAVIOURS` index: wandering,
    avoiding, visual servoing, grasping). Puck arrays have one entry per puck slot (P):
    ``puck_x``, ``puck_y`` (m) and ``puck_type`` (task index; -1: empty slot).
    ``time`` = ``tick`` x dt (s); ``run`` is the run index.
    """

    time: float
    tick: int
    run: int
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    task: np.ndarray
    status: np.ndarray
    behaviour: np.ndarray
    puck_x: np.ndarray
    puck_y: np.ndarray
    puck_type: np.ndarray

    def task_shares(self, n_tasks: int) -> tuple[np.ndarray, np.ndarray]:
        """(share of ACTIVE robots on each task, share of pucks of each type), each
        ``(n_tasks,)``; zeros where there are none. The same shares as the Result's
        ``robot_fraction`` and ``puck_fraction`` at this tick."""
        active = self.status == ACTIVE
        robots = np.bincount(self.task[active], minlength=n_tasks)[:n_tasks].astype(float)
        pt = self.puck_type[self.puck_type >= 0]
        pucks = np.bincount(pt, minlength=n_tasks)[:n_tasks].astype(float)
        return (robots / max(robots.sum(), 1.0), pucks / max(pucks.sum(), 1.0))


def time_to_tick(t: float, dt: float) -> int:
    """The tick at which a time ``t`` (s) is recorded: ``ceil(t / dt)``, with the runner's
    tolerance of 1e-9 ticks so that a time on the tick grid maps to its own tick."""
    return max(0, math.ceil(t / dt - 1e-9))


class Recorder:
    """A SimPy process (pass it in ``simulate(..., processes=[rec])``) that copies run
    ``run``'s state at each of ``times`` (seconds, any order; repeated ticks are recorded
    once).

    ``on_frame``: called with each :class:`Frame` as it is taken, instead of keeping it in
    :attr:`frames` (for long animations of large swarms, whose frames would not all fit in
    memory). Otherwise :attr:`frames` holds them in time order after the simulation.
    Check the times and the run against a scenario before simulating with :meth:`check`.
    """

    def __init__(self, times: Iterable[float], run: int = 0, *,
                 on_frame: Callable[[Frame], None] | None = None):
        self.times = [float(t) for t in times]
        self.run = int(run)
        self.on_frame = on_frame
        self.frames: list[Frame] = []

    def ticks(self, dt: float) -> list[int]:
        """The distinct ticks recorded for time step ``dt`` (s), ascending."""
        return sorted({time_to_tick(t, dt) for t in self.times})

    def check(self, sc: Scenario) -> None:
        """Fail (ScenarioError, one line) unless every time is finite and within
        [0, ``run.duration``] and ``run`` is one of the scenario's runs 0..runs-1."""
        bad = [t for t in self.times if not (math.isfinite(t) and 0.0 <= t <= sc.run.duration)]
        if bad:
            raise ScenarioError(f"recording times must be within the run, 0..run.duration="
                                f"{sc.run.duration:g} s; got {', '.join(f'{t:g}' for t in bad)}")
        if not self.times:
            raise ScenarioError("a Recorder needs at least one time")
        if not 0 <= self.run < sc.run.runs:
            raise ScenarioError(f"run index {self.run} is not a run of the scenario "
                                f"(run.runs={sc.run.runs}: 0..{sc.run.runs - 1})")

    def __call__(self, tl) -> Iterable:
        """The process body for a :class:`lmms.runner.Timeline` ``tl``."""
        world, dt, env = tl.world, tl.scenario.run.dt, tl.env
        envs = np.flatnonzero(np.asarray(world.run_ids) == self.run)
        if envs.size == 0:
            raise ScenarioError(f"run index {self.run} is not simulated (runs "
                                f"{sorted(set(int(r) for r in world.run_ids))})")
        e = int(envs[0])
        total = int(world.n_ticks_total)
        for tick in self.ticks(dt):
            if tick > total:
                raise ScenarioError(f"recording time {tick * dt:g} s is after the run's end "
                                    f"({total * dt:g} s)")
            # Wake half a tick before the tick's time: the physics process has by then
            # advanced the kernels to `tick` (it stops at the next pending event, which is
            # this wake-up), and nothing scheduled at the tick's time has acted yet.
            wake = (tick - 0.5) * dt
            if wake > env.now:
                yield env.timeout(wake - env.now)
            if tl.tick != tick:  # the timeline no longer keeps the promise above
                raise RuntimeError(f"recorder woke at tick {tl.tick}, expected {tick}")
            frame = self._frame(world.state(), e, tick, dt)
            if self.on_frame is None:
                self.frames.append(frame)
            else:
                self.on_frame(frame)

    def _frame(self, st: dict, e: int, tick: int, dt: float) -> Frame:
        # copies: a row view would keep every environment's arrays alive
        def row(key: str) -> np.ndarray:
            return st[key][e].copy()

        return Frame(time=tick * dt, tick=tick, run=self.run, x=row("rx"), y=row("ry"),
                     heading=row("heading"), task=row("task"), status=row("alive"),
                     behaviour=row("beh"), puck_x=row("px"), puck_y=row("py"),
                     puck_type=row("ptype"))

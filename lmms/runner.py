"""Run the embodied model: a SimPy timeline driving the Taichi world in chunks.

The clock is a ``simpy.Environment``. A physics process advances the kernels in chunks up to
the next scheduled event (or a chunk limit, for progress reports); the schedule process applies
puck-proportion changes; user processes (plain SimPy generator functions taking a
:class:`Timeline`) can read or change the world between chunks::

    def census(tl):
        while True:
            yield tl.env.timeout(1000.0)
            st = tl.world.state()        # NumPy copies, (E, N) per robot field
            print(tl.env.now, st["task"].mean())

    simulate(Scenario.paper(), runs=2, processes=[census])
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import simpy

from lmms import __version__
from lmms.result import Result
from lmms.scenario import Scenario, ScenarioError, validate
from lmms.schedule import recolour_plan

#: Env-ticks per physics chunk: about a quarter to half a second of work on a small CPU.
CHUNK_ENV_TICKS = 150_000


@dataclass
class Timeline:
    """What a SimPy process sees: the clock, the world and the scenario.

    ``world`` is a :class:`lmms.kernels.world.World` holding every run as one environment;
    ``tick`` is the number of ticks simulated so far (the same in every environment).
    """

    env: simpy.Environment
    world: object
    scenario: Scenario
    tick: int = 0


def simulate(scenario: Scenario, runs: int | None = None, seed: int | None = None, *,
             threads: int | None = None, progress: bool | None = None,
             processes: Sequence[Callable[[Timeline], Iterable]] = ()) -> Result:
    """Simulate ``runs`` independent runs of ``scenario`` with the embodied (Taichi) model.

    ``runs``, ``seed`` and ``threads`` default to the scenario's ``run`` section. Results are
    identical for any thread count. ``progress``: show a progress bar (default: only when
    stderr is a terminal). ``processes``: extra SimPy processes, each a generator function
    of one :class:`Timeline` argument. Returns a :class:`~lmms.result.Result` whose runs are
    numbered 0..runs-1.
    """
    sc = scenario.copy()
    if runs is not None:
        sc.run.runs = int(runs)
    if seed is not None:
        sc.run.seed = int(seed)
    if threads is not None:
        sc.run.threads = int(threads)
    validate(sc)
    res = simulate_batch(sc, [(sc.controller.puck_history, sc.controller.robot_history)],
                         progress=progress, processes=processes)
    return res[0]


def simulate_batch(sc: Scenario, histories: Sequence[tuple[int, int]], *,
                   progress: bool | None = None,
                   processes: Sequence[Callable[[Timeline], Iterable]] = (),
                   label: str = "simulating") -> list[Result]:
    """Simulate ``sc.run.runs`` runs for each (puck history, robot history) pair in ONE
    batched world (environment axis = pairs x runs), so a whole history-length study is one
    set of kernel launches. Returns one Result per pair, in order; run r of every pair uses
    the same random streams (common random numbers)."""
    validate(sc)
    from lmms.kernels.runtime import BackendUnavailable, ensure_init
    from lmms.kernels.world import World

    t_start = time.perf_counter()
    try:
        ensure_init(sc.run.backend, sc.run.threads)
    except BackendUnavailable as err:
        raise ScenarioError(str(err)) from None
    R = sc.run.runs
    hp = np.repeat([h[0] for h in histories], R)
    hr = np.repeat([h[1] for h in histories], R)
    run_ids = np.tile(np.arange(R), len(histories))
    driver = choose_driver(sc, len(hp))
    world = World(sc, len(hp), seed=sc.run.seed, run_ids=run_ids, puck_histories=hp,
                  robot_histories=hr, driver=driver)
    try:
        world.reset()
        world.compile()  # now, so that the stepping time below is pure stepping
        t_step = time.perf_counter()
        tl = _run_timeline(world, sc, processes, progress, label)
        step_s = time.perf_counter() - t_step
        m = world.metrics()
    finally:
        world.close()
    wall = time.perf_counter() - t_start
    env_ticks = world.E * tl.tick
    meta_common = {
        "version": __version__,
        "level": "embodied",
        "seed": sc.run.seed,
        "backend": sc.run.backend,
        "driver": driver,
        "threads": sc.run.threads or (os.cpu_count() or 1),
        "environments": world.E,
        "wall_seconds": wall,
        "step_seconds": step_s,
        "env_ticks_per_second": env_ticks / step_s if step_s > 0 else math.nan,
        "robot_ticks_per_second": env_ticks * world.N / step_s if step_s > 0 else math.nan,
    }
    results = []
    for h, (hpk, hrk) in enumerate(histories):
        sel = slice(h * R, (h + 1) * R)
        sch = sc.copy()
        sch.controller.puck_history = int(hpk)
        sch.controller.robot_history = int(hrk)
        meta = dict(meta_common, respawn_failures=int(m["respawn_fail"][sel].sum()),
                    **_interval_stats(m["interval_ticks"][sel], sc.run.dt))
        results.append(_to_result(sch, world, m, sel, meta))
    return results


def choose_driver(sc: Scenario, n_envs: int) -> str:
    """``run.driver``, with "auto" resolved: env-parallel for small swarms (its neighbour
    search is brute force, O(N^2) per environment, but it runs many ticks per launch),
    robot-parallel from ``AUTO_ROBOT_DRIVER_N`` robots up."""
    if sc.run.driver != "auto":
        return sc.run.driver
    return "robot" if sc.robots.count >= AUTO_ROBOT_DRIVER_N else "env"


#: From this many robots per environment, driver="auto" picks the robot-parallel driver.
AUTO_ROBOT_DRIVER_N = 400


def _run_timeline(world, sc: Scenario, processes, progress, label) -> Timeline:
    env = simpy.Environment()
    tl = Timeline(env=env, world=world, scenario=sc)
    total = world.n_ticks_total
    dt = sc.run.dt
    chunk = max(1, CHUNK_ENV_TICKS // world.E)
    bar = _progress_bar(total, progress, label)

    def physics():
        while tl.tick < total:
            # Let every process due now act before the world moves on.
            yield env.timeout(0)
            nxt = env.peek()
            target = min(total, tl.tick + chunk)
            if nxt < math.inf:
                target = min(target, max(tl.tick, math.ceil(nxt / dt - 1e-9)))
            n = target - tl.tick
            if n > 0:
                world.advance(n)
                tl.tick = target
                if bar is not None:
                    bar.update(n)
                yield env.timeout(max(0.0, tl.tick * dt - env.now))

    env.process(_schedule_process(tl))
    for proc in processes:
        env.process(proc(tl))
    done = env.process(physics())
    env.run(until=done)
    if bar is not None:
        bar.close()
    return tl


def _schedule_process(tl: Timeline):
    """Apply the scenario's puck-proportion changes at their times."""
    sc = tl.scenario
    for k, ev in enumerate(sc.schedule.events):
        yield tl.env.timeout(max(0.0, ev.time - tl.env.now))
        recolour(tl.world, ev.puck_fractions, event_index=k)


def recolour(world, fractions, event_index: int = 0) -> None:
    """Set every environment's puck-type shares to ``fractions`` by recolouring the fewest
    pucks, chosen at random (seeded by seed, run id and ``event_index``)."""
    st = world.state()
    types = st["ptype"]
    for e in range(world.E):
        g = np.random.default_rng([world.seed, int(world.run_ids[e]), 0x5245434F, event_index])
        types[e] = recolour_plan(types[e], fractions, g)
    world.load_state({"ptype": types})


def _to_result(sc: Scenario, world, m: dict, sel: slice, meta: dict) -> Result:
    robots = m["robots"][sel].astype(np.float64)
    pucks = m["pucks"][sel].astype(np.float64)
    alive = m["alive"][sel].astype(np.int64)
    with np.errstate(invalid="ignore", divide="ignore"):
        rf = np.where(alive[..., None] > 0, robots / np.maximum(alive[..., None], 1), 0.0)
        ptot = pucks.sum(-1, keepdims=True)
        pf = np.where(ptot > 0, pucks / np.maximum(ptot, 1), 0.0)
    return Result(
        scenario=sc,
        times=np.arange(world.S, dtype=np.float64) * sc.run.sample_interval,
        robot_fraction=rf,
        puck_fraction=pf,
        alive=alive,
        collected=m["collected"][sel].astype(np.int64),
        window_starts=np.arange(world.W, dtype=np.float64) * sc.run.switch_window,
        switches=m["switches"][sel].astype(np.int64),
        observations=m["obs"][sel].astype(np.int64),
        pucks_seen=m["pseen"][sel].astype(np.int64),
        robots_seen=m["rseen"][sel].astype(np.int64),
        meta=meta,
    )


def _interval_stats(ivl: np.ndarray, dt: float) -> dict:
    """Mean (s) and coefficient of variation of the time between a robot's consecutive
    observations, pooled over the runs of ``ivl`` (rows: count, sum, sum of squares, ticks)."""
    n, s1, s2 = (float(v) for v in np.asarray(ivl, dtype=np.float64).sum(axis=0))
    if n < 2:
        return {"observation_interval_mean_s": None, "observation_interval_cv": None}
    mean = s1 / n
    var = max(0.0, (s2 - n * mean * mean) / (n - 1))
    return {"observation_interval_mean_s": mean * dt,
            "observation_interval_cv": math.sqrt(var) / mean if mean > 0 else None}


def _progress_bar(total: int, progress: bool | None, label: str):
    if progress is None:
        progress = sys.stderr.isatty()
    if not progress:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=label, unit="tick", unit_scale=True, leave=False)

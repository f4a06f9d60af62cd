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

import contextlib
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import simpy

from lmms.kernels.status import ACTIVE
from lmms.resources import check_fits
from lmms.result import Result
from lmms.scenario import (
    RANDOM_TASK,
    AddRobots,
    Event,
    FailRobots,
    ProportionChange,
    Scenario,
    ScenarioError,
    SetPuckCount,
    puck_capacity,
    robot_capacity,
    validate,
)
from lmms.schedule import RECOLOUR_TAG, event_rng, recolour_plan, shares_in_force
from lmms.version import __version__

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
    def as_int(x):
        return None if x is None else int(x)

    sc = scenario.with_run(as_int(runs), as_int(seed), as_int(threads))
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
    the same random streams (common random numbers).

    Parallelism: Taichi's CPU thread pool keeps the launching thread spinning while its
    workers run, which on a two-core machine leaves one core for the work. So with the
    env-parallel driver, ``run.threads`` > 1 (0: all cores), at least two environments, no
    user ``processes`` and enough work (``SPLIT_MIN_ENV_TICKS``), the environments are split
    over that many worker processes (spawned, each single-threaded); the results are
    identical to one process, because every random draw is keyed by (seed, run, ...).
    """
    validate(sc)
    check_fits(sc, histories, choose_driver(sc, len(histories) * sc.run.runs))
    R = sc.run.runs
    hp = np.repeat([h[0] for h in histories], R).astype(np.int32)
    hr = np.repeat([h[1] for h in histories], R).astype(np.int32)
    run_ids = np.tile(np.arange(R), len(histories)).astype(np.int32)
    driver = choose_driver(sc, len(hp))
    n_cpu = os.cpu_count() or 1
    threads = sc.run.threads or n_cpu
    workers = split_workers(sc, len(hp), driver, threads, processes)
    t_start = time.perf_counter()
    bar = _progress_bar(round(sc.run.duration / sc.run.dt), progress, label)
    try:
        if workers > 1:
            out = _run_split(sc, run_ids, hp, hr, workers, bar)
        else:
            out = _run_envs(sc, run_ids, hp, hr, driver, threads, processes,
                            None if bar is None else bar.update)
    finally:
        if bar is not None:
            bar.close()
    m, tick, step_s, dims = out
    wall = time.perf_counter() - t_start
    E = len(hp)
    env_ticks = E * tick
    meta_common = {
        "version": __version__,
        "level": "embodied",
        "seed": sc.run.seed,
        "backend": sc.run.backend,
        "driver": driver,
        "threads": 1 if workers > 1 else threads,
        "processes": workers,
        "environments": E,
        "wall_seconds": wall,
        "step_seconds": step_s,
        "env_ticks_per_second": env_ticks / step_s if step_s > 0 else math.nan,
        "robot_ticks_per_second": env_ticks * sc.robots.count / step_s if step_s > 0
        else math.nan,
    }
    results = []
    for h, (hpk, hrk) in enumerate(histories):
        sel = slice(h * R, (h + 1) * R)
        sch = sc.copy()
        sch.controller.puck_history = int(hpk)
        sch.controller.robot_history = int(hrk)
        meta = dict(meta_common, respawn_failures=int(m["respawn_fail"][sel].sum()),
                    **_interval_stats(m["interval_ticks"][sel], sc.run.dt))
        results.append(_to_result(sch, dims, m, sel, meta))
    return results


#: Below this many env-ticks a batch is not worth spawning worker processes for (each costs
#: about two seconds of start-up: imports, Taichi init, kernels from the on-disk cache).
SPLIT_MIN_ENV_TICKS = 3_000_000


def split_workers(sc: Scenario, n_envs: int, driver: str, threads: int, processes) -> int:
    """How many worker processes a batch of ``n_envs`` environments is split over (1: run
    in this process). See :func:`simulate_batch`."""
    work = n_envs * round(sc.run.duration / sc.run.dt)
    if (driver != "env" or processes or sc.run.backend != "cpu" or threads < 2
            or n_envs < 2 or work < SPLIT_MIN_ENV_TICKS):
        return 1
    return min(threads, n_envs)


def _run_envs(sc: Scenario, run_ids, hp, hr, driver: str, threads: int, processes,
              on_advance) -> tuple[dict, int, float, tuple[int, int]]:
    """Build, run and free one world for these environments (in this process). Returns
    (metrics, ticks run, stepping seconds, (S, W))."""
    from lmms.kernels.runtime import BackendUnavailable, ensure_init
    from lmms.kernels.world import World

    try:
        ensure_init(sc.run.backend, threads)
    except BackendUnavailable as err:
        raise ScenarioError(str(err)) from None
    world = World(sc, len(hp), seed=sc.run.seed, run_ids=run_ids, puck_histories=hp,
                  robot_histories=hr, driver=driver, robot_capacity=robot_capacity(sc),
                  puck_capacity=puck_capacity(sc))
    try:
        world.reset()
        world.compile()  # now, so that the stepping time below is pure stepping
        t_step = time.perf_counter()
        tl = _run_timeline(world, sc, processes, on_advance)
        step_s = time.perf_counter() - t_step
        m = world.metrics()
    finally:
        world.close()
    return m, tl.tick, step_s, (world.S, world.W)


def set_taichi_environment() -> None:
    """Set, unless already set, the environment Taichi reads when it is imported: no version
    check over the network, no banner on stdout (stdout is for results). The one place it is
    set: the ``lmms`` command calls it first thing, and so does every worker process."""
    os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")  # no network call at init
    os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")  # stdout is for results


def _worker(sc: Scenario, run_ids, hp, hr, queue) -> None:
    """Worker process body: run a share of the environments single-threaded; report ticks
    as they pass and the metrics at the end through ``queue``."""
    set_taichi_environment()
    try:
        out = _run_envs(sc, run_ids, hp, hr, "env", 1, (), lambda n: queue.put(("tick", n)))
        queue.put(("done", out))
    except BaseException as err:  # noqa: BLE001 - reported to the parent, which re-raises
        queue.put(("error", f"{type(err).__name__}: {err}"))


@contextlib.contextmanager
def _main_hidden():
    """While starting spawned workers, keep them from re-running the caller's ``__main__``
    script: the workers need nothing from it (their target lives in this module), and a
    script that calls :func:`simulate` at top level without an ``if __name__ ==
    "__main__"`` guard would otherwise recurse."""
    main = sys.modules.get("__main__")
    saved = {k: getattr(main, k) for k in ("__file__", "__spec__") if hasattr(main, k)}
    try:
        for k in saved:
            if k == "__file__":
                delattr(main, k)
            else:
                setattr(main, k, None)
        yield
    finally:
        for k, v in saved.items():
            setattr(main, k, v)


def _run_split(sc: Scenario, run_ids, hp, hr, workers: int, bar):
    """Split the environments into ``workers`` contiguous shares, run each in a spawned
    process, and join their metrics in environment order."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    shares = np.array_split(np.arange(len(hp)), workers)
    queues = [ctx.Queue() for _ in shares]
    procs = [ctx.Process(target=_worker, args=(sc, run_ids[idx], hp[idx], hr[idx], q),
                         daemon=True) for idx, q in zip(shares, queues, strict=True)]
    with _main_hidden():
        for p in procs:
            p.start()
    outs: list = [None] * workers
    ticks = [0] * workers
    try:
        while any(o is None for o in outs):
            for k, q in enumerate(queues):
                while outs[k] is None:
                    try:
                        kind, val = q.get(timeout=0.05)
                    except Exception:  # noqa: BLE001 - queue.Empty: poll the others
                        if not procs[k].is_alive() and q.empty():
                            raise RuntimeError(f"simulation worker {k} died (exit code "
                                               f"{procs[k].exitcode})") from None
                        break
                    if kind == "tick":
                        ticks[k] += val
                        if bar is not None and k == 0:
                            bar.update(val)
                    elif kind == "done":
                        outs[k] = val
                    else:
                        raise RuntimeError(f"simulation worker {k} failed: {val}")
    finally:
        for p in procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
    ms = [o[0] for o in outs]
    m = {k: np.concatenate([mk[k] for mk in ms], axis=0) for k in ms[0]}
    step_s = max(o[2] for o in outs)
    return m, outs[0][1], step_s, outs[0][3]


def choose_driver(sc: Scenario, n_envs: int) -> str:
    """``run.driver``, with "auto" resolved: env-parallel for small swarms (its neighbour
    search is brute force, O(N^2) per environment, but it runs many ticks per launch),
    robot-parallel from ``AUTO_ROBOT_DRIVER_N`` robots up."""
    if sc.run.driver != "auto":
        return sc.run.driver
    return "robot" if sc.robots.count >= AUTO_ROBOT_DRIVER_N else "env"


#: From this many robots per environment, driver="auto" picks the robot-parallel driver
#: (measured crossover for one environment: between 1 000 and 2 000 robots).
AUTO_ROBOT_DRIVER_N = 1500


def _run_timeline(world, sc: Scenario, processes, on_advance) -> Timeline:
    env = simpy.Environment()
    tl = Timeline(env=env, world=world, scenario=sc)
    total = world.n_ticks_total
    dt = sc.run.dt
    chunk = max(1, CHUNK_ENV_TICKS // world.E)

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
                if on_advance is not None:
                    on_advance(n)
                yield env.timeout(max(0.0, tl.tick * dt - env.now))

    env.process(_schedule_process(tl))
    for proc in processes:
        env.process(proc(tl))
    done = env.process(physics())
    env.run(until=done)
    return tl


def _schedule_process(tl: Timeline):
    """Apply the scenario's schedule events at their times."""
    sc = tl.scenario
    shares = shares_in_force(sc)
    for k, ev in enumerate(sc.schedule.events):
        yield tl.env.timeout(max(0.0, ev.time - tl.env.now))
        apply_event(tl.world, sc, ev, k, shares[k + 1])


def apply_event(world, sc: Scenario, ev: Event, event_index: int,
                shares: Sequence[float] | None = None) -> None:
    """Apply one schedule event to every environment of ``world`` now.

    The random choices (which pucks change colour, which robots fail, new robots' tasks and
    spots, which pucks go or where new ones lie) come from
    :func:`lmms.schedule.event_rng` keyed by (seed, run, ``event_index``), so they do not
    depend on threads, drivers or how the runs are split over processes. ``shares``: the puck
    shares in force (for :class:`~lmms.scenario.SetPuckCount`; default: the current ones).
    A user SimPy process may call this too (``apply_event(tl.world, tl.scenario, ev, k)``,
    with a ``k`` of its own, distinct from the schedule's indices); the world's capacity must
    leave room for added robots or pucks (``World(robot_capacity=, puck_capacity=)``).
    """
    if isinstance(ev, ProportionChange):
        recolour(world, ev.puck_fractions, event_index)
        return
    names = list(sc.tasks.names)
    if isinstance(ev, FailRobots):
        st = world.state()
        for e in range(world.E):
            g = event_rng(world.seed, world.run_ids[e], event_index)
            ok = st["alive"][e] == ACTIVE
            if ev.task is not None:
                ok &= st["task"][e] == names.index(ev.task)
            eligible = np.flatnonzero(ok)
            n = ev.how_many(len(eligible))
            world.fail_robots(e, np.sort(g.choice(eligible, size=n, replace=False)), ev.mode)
    elif isinstance(ev, AddRobots):
        for e in range(world.E):
            g = event_rng(world.seed, world.run_ids[e], event_index)
            if ev.task == RANDOM_TASK:
                tasks = g.integers(0, len(names), size=ev.count)
            else:
                tasks = np.full(ev.count, names.index(ev.task))
            world.add_robots(e, tasks, g)
    elif isinstance(ev, SetPuckCount):
        for e in range(world.E):
            g = event_rng(world.seed, world.run_ids[e], event_index)
            world.set_puck_count(e, ev.count, g, shares)
    else:
        raise TypeError(f"not a schedule event: {ev!r}")


def recolour(world, fractions, event_index: int = 0) -> None:
    """Set every environment's puck-type shares to ``fractions`` by recolouring the fewest
    pucks, chosen at random (seeded by seed, run id and ``event_index``)."""
    st = world.state()
    types = st["ptype"]
    for e in range(world.E):
        g = event_rng(world.seed, world.run_ids[e], event_index, RECOLOUR_TAG)
        types[e] = recolour_plan(types[e], fractions, g)
    world.load_state({"ptype": types})


def _to_result(sc: Scenario, dims: tuple[int, int], m: dict, sel: slice, meta: dict) -> Result:
    robots = m["robots"][sel].astype(np.float64)
    pucks = m["pucks"][sel].astype(np.float64)
    alive = m["alive"][sel].astype(np.int64)
    with np.errstate(invalid="ignore", divide="ignore"):
        rf = np.where(alive[..., None] > 0, robots / np.maximum(alive[..., None], 1), 0.0)
        ptot = pucks.sum(-1, keepdims=True)
        pf = np.where(ptot > 0, pucks / np.maximum(ptot, 1), 0.0)
    return Result(
        scenario=sc,
        times=np.arange(dims[0], dtype=np.float64) * sc.run.sample_interval,
        robot_fraction=rf,
        puck_fraction=pf,
        alive=alive,
        collected=m["collected"][sel].astype(np.int64),
        window_starts=np.arange(dims[1], dtype=np.float64) * sc.run.switch_window,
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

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
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import simpy

from lmms import rule as rule_registry
from lmms.checkpoint import (
    Checkpointing,
    prune,
    read_manifest,
    read_share,
    write_manifest,
    write_share,
)
from lmms.kernels.status import ACTIVE
from lmms.process import set_taichi_environment  # noqa: F401  (re-exported)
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
    dumps_toml,
    loads_toml,
    puck_capacity,
    robot_capacity,
    split_count,
    validate,
)
from lmms.schedule import (
    RECOLOUR_TAG,
    event_rng,
    recolour_plan,
    shares_in_force,
    source_shares_in_force,
)
from lmms.version import __version__

#: Env-ticks per physics chunk: about a quarter to half a second of work on a small CPU.
CHUNK_ENV_TICKS = 150_000


@dataclass
class Timeline:
    """What a SimPy process sees: the clock, the world and the scenario.

    ``world`` is a :class:`lmms.kernels.world.World` holding every run as one environment;
    ``tick`` is the number of ticks simulated so far (the same in every environment);
    ``events_done`` the number of schedule events applied.
    """

    env: simpy.Environment
    world: object
    scenario: Scenario
    tick: int = 0
    #: Schedule events applied so far (they are applied in order).
    events_done: int = 0


def simulate(scenario: Scenario, runs: int | None = None, seed: int | None = None, *,
             threads: int | None = None, progress: bool | None = None,
             processes: Sequence[Callable[[Timeline], Iterable]] = (),
             checkpoint: Checkpointing | None = None) -> Result:
    """Simulate ``runs`` independent runs of ``scenario`` with the embodied (Taichi) model.

    ``runs``, ``seed`` and ``threads`` default to the scenario's ``run`` section. Results are
    identical for any thread count. ``progress``: show a progress bar (default: only when
    stderr is a terminal). ``processes``: extra SimPy processes, each a generator function
    of one :class:`Timeline` argument. ``checkpoint``: write the complete state every so
    many simulated seconds into a directory, and resume from it if it already holds one
    (:class:`lmms.checkpoint.Checkpointing`; not with ``processes``). Returns a
    :class:`~lmms.result.Result` whose runs are numbered 0..runs-1.
    """
    def as_int(x):
        return None if x is None else int(x)

    sc = scenario.with_run(as_int(runs), as_int(seed), as_int(threads))
    validate(sc)
    res = simulate_batch(sc, [(sc.controller.puck_history, sc.controller.robot_history)],
                         progress=progress, processes=processes, checkpoint=checkpoint)
    return res[0]


def simulate_batch(sc: Scenario, histories: Sequence[tuple[int, int]], *,
                   progress: bool | None = None,
                   processes: Sequence[Callable[[Timeline], Iterable]] = (),
                   label: str = "simulating",
                   checkpoint: Checkpointing | None = None) -> list[Result]:
    """Simulate ``sc.run.runs`` runs for each (puck history, robot history) pair in ONE
    batched world (environment axis = pairs x runs), so a whole history-length study is one
    set of kernel launches. Returns one Result per pair, in order; run r of every pair uses
    the same random streams (common random numbers).

    Parallelism: two single-threaded processes get more out of two cores than one process
    with two Taichi threads (those pay a thread-pool dispatch and barrier per parallel loop,
    ~35 us each here, and sit idle through each environment's serial steps; the launching
    thread itself waits rather than spins: benchmarks/README.md). So with
    ``run.threads`` > 1 (0: all cores), at least two environments, no user ``processes`` and
    enough work (``SPLIT_MIN_ENV_TICKS`` env-ticks for the env-parallel driver,
    ``SPLIT_MIN_ROBOT_TICKS`` robot-ticks for the robot-parallel one), the environments are
    split over that many worker processes (spawned, each single-threaded, each running the
    batch's driver); the results are identical to one process, because every random draw
    is keyed by (seed, run, ...) and every environment is simulated on its own.

    Checkpoints (``checkpoint``): every ``checkpoint.every`` simulated seconds each process
    writes its world's fields, then the manifest names them (:mod:`lmms.checkpoint`); when
    the directory already holds a manifest of this same simulation, it continues from there
    with the same split over processes, and the results are exactly those of an
    uninterrupted run.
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
    ck = _checkpoint_plan(checkpoint, sc, histories, processes, workers)
    if ck is not None:
        workers = ck.workers
    t_start = time.perf_counter()
    bar = _progress_bar(round(sc.run.duration / sc.run.dt), progress, label)
    if bar is not None and ck is not None and ck.tick:
        bar.update(ck.tick)
    try:
        if workers > 1:
            out = _run_split(sc, run_ids, hp, hr, workers, bar, ck, driver)
        else:
            out = _run_envs(sc, run_ids, hp, hr, driver, threads, processes,
                            None if bar is None else bar.update, ck, 0,
                            None if ck is None else ck.saved)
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


#: Below this many env-ticks (of 20 robots or fewer; a larger swarm's tick counts N / 20
#: times) a batch of the env-parallel driver is not worth spawning worker processes for
#: (each costs about two seconds of start-up: imports, Taichi init, kernels from the
#: on-disk cache).
SPLIT_MIN_ENV_TICKS = 3_000_000

#: The same bound for the robot-parallel driver, in robot-ticks. Measured with
#: ``benchmarks/bench_drivers.py --runs 2 --variants split,one`` (benchmarks/README.md): two
#: runs in two single-threaded workers against one process with both threads, wall time
#: start-up included, break even at 5-6e6 robot-ticks (2 000 robots x 150 s: 4.6 / 3.9 s split
#: against 4.3 / 4.0 s) and split wins above (5 000 x 150 s: 5.0 s against 6.4 s; 20 000:
#: 11.5 s against 19.6 s); below, the split costs up to 0.3 s (1 000 x 150 s: 3.2 s against
#: 2.9 s) for twice the stepping rate.
SPLIT_MIN_ROBOT_TICKS = 5_000_000


def split_workers(sc: Scenario, n_envs: int, driver: str, threads: int, processes) -> int:
    """How many worker processes a batch of ``n_envs`` environments is split over (1: run
    in this process). See :func:`simulate_batch`. Either driver splits when there are at
    least two environments and enough work; a single environment (one run of one history)
    stays in this process with Taichi's ``threads``."""
    ticks = round(sc.run.duration / sc.run.dt)
    if driver == "env":
        # in env-ticks of the paper's 20 robots: a larger swarm's tick is more work
        enough = n_envs * ticks * max(sc.robots.count, 20) >= SPLIT_MIN_ENV_TICKS * 20
    else:
        enough = n_envs * ticks * sc.robots.count >= SPLIT_MIN_ROBOT_TICKS
    if processes or sc.run.backend != "cpu" or threads < 2 or n_envs < 2 or not enough:
        return 1
    return min(threads, n_envs)


def kernel_rule_table(sc: Scenario, hp, hr) -> tuple[np.ndarray, int, int] | None:
    """The tabulated rule the kernels need for ``controller.rule`` (None for the default rule,
    which is compiled as a formula): ``(table, hr_max, hp_max)`` from
    :func:`lmms.rule.rule_table`. Computed in the calling process, where a script's
    :func:`lmms.rule.register_rule` has run, and handed to spawned workers."""
    if sc.controller.rule == rule_registry.DEFAULT_RULE:
        return None
    h_r, h_p = int(np.max(hr)), int(np.max(hp))
    return (rule_registry.rule_table(sc.controller.rule, h_r, h_p, sc.tasks.task_weights()),
            h_r, h_p)


def _run_envs(sc: Scenario, run_ids, hp, hr, driver: str, threads: int, processes,
              on_advance, ck: _Checkpoints | None = None, worker: int = 0,
              on_saved: Callable[[int, int], None] | None = None, rule_table=None
              ) -> tuple[dict, int, float, tuple[int, int]]:
    """Build, run and free one world for these environments (in this process). Returns
    (metrics, ticks run, stepping seconds, (S, W)). With ``ck``: resume from its tick (this
    process's share ``worker``) and save a share at every checkpoint tick, then call
    ``on_saved(tick, next_event)``."""
    from lmms.kernels.runtime import BackendUnavailable, ensure_init
    from lmms.kernels.world import World

    try:
        # the world below reuses a pooled engine of this process or, for a new engine,
        # starts from a fresh program where that keeps its kernels' cache keys stable
        # (lmms.kernels.runtime)
        ensure_init(sc.run.backend, threads)
    except BackendUnavailable as err:
        raise ScenarioError(str(err)) from None
    work = len(hp) * robot_capacity(sc) * round(sc.run.duration / sc.run.dt)
    world = World(sc, len(hp), seed=sc.run.seed, run_ids=run_ids, puck_histories=hp,
                  robot_histories=hr, driver=driver, robot_capacity=robot_capacity(sc),
                  puck_capacity=puck_capacity(sc),
                  rule_table=kernel_rule_table(sc, hp, hr) if rule_table is None else rule_table,
                  specialize=work >= SPECIALIZE_MIN_ROBOT_TICKS)
    try:
        world.reset()
        world.compile()  # now, so that the stepping time below is pure stepping
        start = first_event = every = 0
        save = None
        if ck is not None:
            every = ck.every_ticks
            if ck.tick > 0:
                world.restore(read_share(ck.directory, worker, ck.tick))
                start, first_event = ck.tick, ck.next_event

            def save(tick: int, next_event: int) -> None:
                write_share(ck.directory, worker, tick, world.snapshot())
                on_saved(tick, next_event)

        t_step = time.perf_counter()
        tl = _run_timeline(world, sc, processes, on_advance, start, first_event, every, save)
        step_s = time.perf_counter() - t_step
        m = world.metrics(sightings=True)
    finally:
        world.close()
    return m, tl.tick, step_s, (world.S, world.W)


def _die_with_parent(parent_pid: int) -> None:
    """Make this worker process end when its parent does, even by SIGKILL, so that no
    orphan keeps simulating or writes into the output directory: Linux's parent-death
    signal where available, and a watchdog thread that polls the parent's pid."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            import ctypes

            ctypes.CDLL(None).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != parent_pid:  # the parent died before the signal was armed
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(0.5)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, daemon=True, name="lmms-parent-watch").start()


def _worker(sc: Scenario, run_ids, hp, hr, queue, ck: _Checkpoints | None = None,
            index: int = 0, parent_pid: int | None = None, rule_table=None,
            driver: str = "env") -> None:
    """Worker process body: run a share of the environments single-threaded; report ticks
    as they pass, checkpoints as they are saved and the metrics at the end through
    ``queue``."""
    if parent_pid is not None:
        _die_with_parent(parent_pid)
    set_taichi_environment()
    try:
        out = _run_envs(sc, run_ids, hp, hr, driver, 1, (), lambda n: queue.put(("tick", n)),
                        ck, index, lambda t, k: queue.put(("saved", (t, k))), rule_table)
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


def _run_split(sc: Scenario, run_ids, hp, hr, workers: int, bar,
               ck: _Checkpoints | None = None, driver: str = "env"):
    """Split the environments into ``workers`` contiguous shares, run each in a spawned
    process, and join their metrics in environment order. With ``ck``, a checkpoint's
    manifest is written once every worker has saved its share for that tick."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    shares = np.array_split(np.arange(len(hp)), workers)
    queues = [ctx.Queue() for _ in shares]
    me = os.getpid()
    table = kernel_rule_table(sc, hp, hr)   # here, where the rule is registered
    procs = [ctx.Process(target=_worker, args=(sc, run_ids[idx], hp[idx], hr[idx], q, ck, k,
                                               me, table, driver), daemon=True)
             for k, (idx, q) in enumerate(zip(shares, queues, strict=True))]
    saved: dict[int, set[int]] = {}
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
                    elif kind == "saved":
                        tick, next_event = val
                        saved.setdefault(tick, set()).add(k)
                        if len(saved[tick]) == workers:
                            ck.saved(tick, next_event)
                            saved = {t: v for t, v in saved.items() if t > tick}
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


@dataclass
class _Checkpoints:
    """A simulation's checkpointing, as the runner and its workers use it (picklable: it
    travels to spawned workers). ``tick``/``next_event``: where the run resumes (0/0: from
    the start)."""

    directory: Path
    every_ticks: int
    workers: int
    tick: int
    next_event: int
    info: dict

    def saved(self, tick: int, next_event: int) -> None:
        """Every share of ``tick`` is on disk: name them in the manifest, drop older ones."""
        write_manifest(self.directory, dict(self.info, tick=int(tick),
                                            next_event=int(next_event)))
        prune(self.directory, tick)


def _checkpoint_plan(checkpoint: Checkpointing | None, sc: Scenario, histories, processes,
                     workers: int) -> _Checkpoints | None:
    """Check the checkpoint settings; resume from the directory's manifest when it is one of
    this simulation, else start a new one (its manifest at tick 0: a kill before the first
    checkpoint resumes from the start)."""
    if checkpoint is None:
        return None
    if processes:
        raise ValueError("checkpoints cannot hold user SimPy processes: run without "
                         "processes, or without checkpoint")
    every = float(checkpoint.every)
    ratio = every / sc.run.dt if math.isfinite(every) else math.nan
    if not (every > 0 and math.isfinite(every) and abs(ratio - round(ratio)) <= 1e-9 * ratio):
        raise ScenarioError(f"the checkpoint interval must be a positive whole multiple of "
                            f"run.dt ({sc.run.dt!r} s), got {checkpoint.every!r}")
    d = Path(checkpoint.directory)
    pairs = [[int(a), int(b)] for a, b in histories]
    man = read_manifest(d)
    if man is not None:
        mine = loads_toml(man["scenario"], str(d / "manifest.json")).with_run(
            threads=sc.run.threads)
        if mine != sc or man["histories"] != pairs:
            raise ScenarioError(f"{d} holds a checkpoint of another simulation (its scenario "
                                "or history lengths differ); resume it with the same settings "
                                "or remove it")
        info = {k: man[k] for k in ("workers", "every", "scenario", "histories", "extra")
                if k in man}
        return _Checkpoints(d, int(round(float(man["every"]) / sc.run.dt)),
                            int(man["workers"]), int(man["tick"]), int(man["next_event"]),
                            info)
    d.mkdir(parents=True, exist_ok=True)
    info = {"workers": int(workers), "every": every, "scenario": dumps_toml(sc),
            "histories": pairs, "extra": checkpoint.extra or {}}
    ck = _Checkpoints(d, int(round(ratio)), int(workers), 0, 0, info)
    ck.saved(0, 0)
    return ck


def choose_driver(sc: Scenario, n_envs: int) -> str:
    """``run.driver``, with "auto" resolved: env-parallel for small swarms (its neighbour
    search is brute force, O(N^2) per environment, but it runs many ticks per launch),
    robot-parallel from ``AUTO_ROBOT_DRIVER_N`` robots up."""
    if sc.run.driver != "auto":
        return sc.run.driver
    return "robot" if sc.robots.count >= AUTO_ROBOT_DRIVER_N else "env"


#: From this much work (robot slots x environments x ticks) a world is specialised
#: (``World(specialize=True)``): its numbers and exact sizes are compiled into its kernels, a
#: compile per scenario (15-35 s, then Taichi's offline cache) for faster stepping (the
#: env-parallel driver ~25 % faster at the paper's 20 robots: benchmarks/README.md, "Compile
#: cost"). Below it the world shares its engine's kernels: nothing compiles for a new seed,
#: duration, parameter or nearby size. 3e8 robot-ticks take ~40 s at 130 ns each, where a
#: quarter more stepping time costs about what a compile does. Results are identical.
SPECIALIZE_MIN_ROBOT_TICKS = 300_000_000

#: From this many robots per environment, driver="auto" picks the robot-parallel driver
#: (measured crossover for one environment: between 1 000 and 2 000 robots).
AUTO_ROBOT_DRIVER_N = 1500


def _run_timeline(world, sc: Scenario, processes, on_advance, start_tick: int = 0,
                  first_event: int = 0, checkpoint_ticks: int = 0,
                  save: Callable[[int, int], None] | None = None) -> Timeline:
    """Run the SimPy timeline from ``start_tick`` (schedule events from index
    ``first_event`` on) to the end; with ``save``, call ``save(tick, next_event)`` at every
    multiple of ``checkpoint_ticks`` before the end, once the processes due then have acted
    (so a resumed timeline starts exactly where this one stood)."""
    dt = sc.run.dt
    env = simpy.Environment(initial_time=start_tick * dt)
    tl = Timeline(env=env, world=world, scenario=sc, tick=start_tick, events_done=first_event)
    total = world.n_ticks_total
    chunk = max(1, CHUNK_ENV_TICKS // world.E)
    every = int(checkpoint_ticks) if save is not None else 0
    next_save = (start_tick // every + 1) * every if every else math.inf

    def physics():
        nonlocal next_save
        while tl.tick < total:
            # Let every process due now act before the world moves on.
            yield env.timeout(0)
            if tl.tick == next_save:
                save(tl.tick, tl.events_done)
                next_save += every
            nxt = env.peek()
            target = min(total, tl.tick + chunk, next_save)
            if nxt < math.inf:
                target = min(target, max(tl.tick, math.ceil(nxt / dt - 1e-9)))
            n = target - tl.tick
            if n > 0:
                world.advance(n)
                tl.tick = target
                if on_advance is not None:
                    on_advance(n)
                yield env.timeout(max(0.0, tl.tick * dt - env.now))
            elif nxt > env.now:
                # the next event lies within rounding of this tick: let it act, then go on
                yield env.timeout(nxt - env.now)

    env.process(_schedule_process(tl))
    for proc in processes:
        env.process(proc(tl))
    done = env.process(physics())
    env.run(until=done)
    return tl


def _schedule_process(tl: Timeline):
    """Apply the scenario's schedule events at their times."""
    sc = tl.scenario
    # the shares a pucks event keeps: of all pucks, or with puck sources of each source
    shares = source_shares_in_force(sc) if sc.pucks.sources else shares_in_force(sc)
    for k in range(tl.events_done, len(sc.schedule.events)):
        ev = sc.schedule.events[k]
        yield tl.env.timeout(max(0.0, ev.time - tl.env.now))
        apply_event(tl.world, sc, ev, k, shares[k + 1])
        tl.events_done = k + 1


def apply_event(world, sc: Scenario, ev: Event, event_index: int,
                shares: Sequence[float] | None = None) -> None:
    """Apply one schedule event to every environment of ``world`` now.

    The random choices (which pucks change colour, which robots fail, new robots' tasks and
    spots, which pucks go or where new ones lie) come from
    :func:`lmms.schedule.event_rng` keyed by (seed, run, ``event_index``), so they do not
    depend on threads, drivers or how the runs are split over processes. ``shares``: the puck
    shares in force (for :class:`~lmms.scenario.SetPuckCount`; default: the current ones;
    with puck sources one list per source: :func:`set_source_counts`).
    A user SimPy process may call this too (``apply_event(tl.world, tl.scenario, ev, k)``,
    with a ``k`` of its own, distinct from the schedule's indices); the world's capacity must
    leave room for added robots or pucks (``World(robot_capacity=, puck_capacity=)``).
    """
    if isinstance(ev, ProportionChange):
        recolour(world, ev.puck_fractions, event_index, ev.source)
        return
    names = list(sc.tasks.names)
    if isinstance(ev, FailRobots):
        st = world.state()
        for e in range(world.E):
            g = event_rng(world.host_seed, world.run_ids[e], event_index)
            ok = st["alive"][e] == ACTIVE
            if ev.task is not None:
                ok &= st["task"][e] == names.index(ev.task)
            eligible = np.flatnonzero(ok)
            n = ev.how_many(len(eligible))
            world.fail_robots(e, np.sort(g.choice(eligible, size=n, replace=False)), ev.mode)
    elif isinstance(ev, AddRobots):
        for e in range(world.E):
            g = event_rng(world.host_seed, world.run_ids[e], event_index)
            if ev.task == RANDOM_TASK:
                tasks = g.integers(0, len(names), size=ev.count)
            else:
                tasks = np.full(ev.count, names.index(ev.task))
            world.add_robots(e, tasks, g)
    elif isinstance(ev, SetPuckCount) and sc.pucks.sources:
        set_source_counts(world, sc, ev, event_index, shares)
    elif isinstance(ev, SetPuckCount):
        for e in range(world.E):
            g = event_rng(world.host_seed, world.run_ids[e], event_index)
            world.set_puck_count(e, ev.count, g, shares)
    else:
        raise TypeError(f"not a schedule event: {ev!r}")


def set_source_counts(world, sc: Scenario, ev: SetPuckCount, event_index: int,
                      shares=None) -> None:
    """A ``pucks`` event with puck sources, in every environment of ``world``: source
    ``ev.source`` gets ``ev.count`` pucks, or (no source) the sources' counts now are split
    to add up to ``ev.count`` (:func:`lmms.scenario.split_count`); each source that changes
    keeps its shares (``shares``: one list per source, the shares in force,
    :func:`lmms.schedule.source_shares_in_force`; default: its pucks' current shares)."""
    names = [src.name for src in sc.pucks.sources]
    types = world.state()["ptype"]
    for e in range(world.E):
        g = event_rng(world.host_seed, world.run_ids[e], event_index)
        now = [int((types[e, lo:hi] >= 0).sum()) for _, lo, hi in world.puck_sources()]
        new = list(now)
        if ev.source is None:
            new = split_count(ev.count, now)
        else:
            new[names.index(ev.source)] = int(ev.count)
        for k in range(len(names)):
            if new[k] != now[k]:
                world.set_source_count(e, k, new[k], g, None if shares is None else shares[k])


def recolour(world, fractions, event_index: int = 0, source: str | None = None) -> None:
    """Set every environment's puck-type shares to ``fractions`` by recolouring the fewest
    pucks, chosen at random (seeded by seed, run id and ``event_index``). With puck sources:
    the pucks of source ``source`` (its name), or of each source in turn when None (each
    source then has these shares; its pucks stay its own)."""
    st = world.state()
    types = st["ptype"]
    sources = world.puck_sources() if hasattr(world, "puck_sources") else None
    for e in range(world.E):
        g = event_rng(world.host_seed, world.run_ids[e], event_index, RECOLOUR_TAG)
        if sources is None:
            types[e] = recolour_plan(types[e], fractions, g)
            continue
        for name, lo, hi in sources:
            if source is None or source == name:
                types[e, lo:hi] = recolour_plan(types[e, lo:hi], fractions, g)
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
        sightings=m["by_task"][sel].astype(np.int64) if "by_task" in m else None,
        region_robots=m["regions"][sel].astype(np.int64) if "regions" in m else None,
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

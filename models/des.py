"""Microscopic stochastic model: one SimPy process per robot in a well-mixed world.

What is kept from the embodied model: every robot, its foraging state, its two ring-buffer
histories (the last ``controller.puck_history`` puck colours and the last
``controller.robot_history`` beacon colours), the observation instants and the transition rule
(:mod:`lmms.rule`, Eq. 1-2, called here and nowhere re-implemented). What is replaced: space.
An observation sees a random number of pucks and of other robots, and each one's colour is drawn
from the *current global* shares - pucks from the schedule's current puck fractions, robots
from the current states of the other ``N - 1`` robots (well-mixed assumption: no spatial
correlation, no repeated sightings of the same object). The counts and the intervals follow an
:class:`~lmms.models.common.ObservationModel` (defaults from the geometry; see
:mod:`lmms.models.common`).

Per run, one ``simpy.Environment`` holds

- ``N`` robot processes (plain generators). Each waits a gamma-distributed interval (mean
  ``interval_mean``, coefficient of variation ``interval_cv``), then observes: it draws
  ``Poisson(pucks_mean)`` puck colours and ``Poisson(robots_mean)`` robot colours one by one
  (i.i.d.; red with the current probability), pushes each into its ``collections.deque(maxlen)``
  history while a running red count is kept (O(1) per entry), and switches task with the
  probability the rule gives for its histories, using its own uniform draw. Empty history (no
  puck or no robot seen yet): no switch (the rule's convention). All robots start with empty
  histories; ``round(initial_fractions[0] * N)`` of them on red, the rest on green.
- one schedule process that changes the puck shares at the events' times;
- one sampling process recording, at ``0, sample_interval, ..., duration``, the share of robots
  on each task (the global red count is kept incrementally, so a sample is O(1)).

Not modelled: puck collection (``collected`` is all zeros - the DES has no pucks to grasp; the
puck shares are imposed by the schedule), robot failures (``alive`` = N throughout), travel,
occlusion. Switches are counted into ``run.switch_window`` windows by their time.

Randomness: run ``r`` uses ``numpy.random.default_rng([seed, r])`` only; identical seeds give
identical results. Random numbers are drawn in blocks (Python lists) and consumed in the
deterministic order in which SimPy processes the events.

Speed: the per-observation Python work is a handful of list/deque operations; the transition
probabilities for full histories are a precomputed ``(H_r+1) x (H_p+1)`` table per state (built
with :func:`lmms.rule.switch_probability_counts`), and for part-filled histories a per-call
cache of the same function. Measured (2-core machine, CPython 3.11, SimPy 4.1): see
``simulate_des``'s docstring.
"""

from __future__ import annotations

import itertools
import time
from collections import deque
from collections.abc import Iterator

import numpy as np
import simpy
from simpy.events import Timeout

from lmms import rule
from lmms.models.common import (
    ObservationModel,
    check_two_tasks,
    initial_red_count,
    puck_fractions_at,
    sample_times,
    schedule_phases,
    window_starts,
)
from lmms.result import Result
from lmms.scenario import Scenario

_BLOCK = 1 << 15


def _stream(draw, block: int = _BLOCK) -> Iterator:
    """Endless iterator over values drawn ``block`` at a time by ``draw(block)``."""
    while True:
        yield from draw(block).tolist()


class _RuleTable:
    """Switch probabilities from :mod:`lmms.rule`, looked up by history red counts.

    ``full[s][kr][kp]``: probability that a robot in state ``s`` (1 = red, 0 = green) with full
    histories holding ``kr`` red robot entries and ``kp`` red puck entries leaves its task.
    ``partial(s, kr, lr, kp, lp)``: the same for histories of lengths ``lr``, ``lp`` (cached).
    Built per simulation call, so that a monkeypatched rule is honoured.
    """

    def __init__(self, hr: int, hp: int) -> None:
        self.hr, self.hp = hr, hp
        kr, kp = np.meshgrid(np.arange(hr + 1), np.arange(hp + 1), indexing="ij")
        red = rule.switch_probability_counts(kr, hr, kp, hp)
        green = rule.switch_probability_counts(hr - kr, hr, hp - kp, hp)
        self.full = (np.asarray(green, dtype=float).tolist(), np.asarray(red, dtype=float).tolist())
        self.cache: dict[tuple[int, int, int, int, int], float] = {}

    def partial(self, s: int, kr: int, lr: int, kp: int, lp: int) -> float:
        key = (s, kr, lr, kp, lp)
        p = self.cache.get(key)
        if p is None:
            if s:
                p = float(rule.switch_probability_counts(kr, lr, kp, lp))
            else:
                p = float(rule.switch_probability_counts(lr - kr, lr, lp - kp, lp))
            self.cache[key] = p
        return p


def simulate_des(sc: Scenario, runs: int | None = None, seed: int | None = None, *,
                 obs_interval: float | None = None, pucks_per_obs: float | None = None,
                 robots_per_obs: float | None = None,
                 obs_model: ObservationModel | None = None) -> Result:
    """Run the stochastic well-mixed model of scenario ``sc``; return a :class:`Result`.

    ``runs``: independent replicates (default ``sc.run.runs``); ``seed``: master seed (default
    ``sc.run.seed``), run ``r`` uses ``numpy.random.default_rng([seed, r])``.
    ``obs_model``: the observation statistics (default
    :meth:`ObservationModel.from_scenario`); ``obs_interval`` (s), ``pucks_per_obs`` and
    ``robots_per_obs`` override its means.

    Result shapes follow :mod:`lmms.result`: ``times`` ``0..duration`` step
    ``sample_interval``; ``robot_fraction``/``puck_fraction`` ``(R, S, 2)``; ``alive`` = N;
    ``collected`` zeros (collection is not modelled); ``switches`` ``(R, W)`` per
    ``switch_window``; ``observations``/``pucks_seen``/``robots_seen`` totals per run.
    ``meta``: ``level="des"``, ``seed``, ``wall_seconds``, ``observation_model``.

    Measured on the 2-core dev machine (``python benchmarks/bench_models.py``, CPython 3.11):
    paper scenario (20 robots, 30 000 s, H = 10) ~0.13 s per run; 1000 robots x 30 000 s
    (4.5 M observations) ~10 s per run.
    """
    check_two_tasks(sc)
    runs = int(sc.run.runs if runs is None else runs)
    seed = int(sc.run.seed if seed is None else seed)
    if runs < 1:
        raise ValueError(f"runs = {runs!r}: must be >= 1")
    if seed < 0:
        raise ValueError(f"seed = {seed!r}: must be >= 0 (numpy SeedSequence entropy)")
    om = (obs_model or ObservationModel.from_scenario(sc)).with_overrides(
        interval=obs_interval, pucks=pucks_per_obs, robots=robots_per_obs)

    t_wall = time.perf_counter()
    times = sample_times(sc)
    wst = window_starts(sc)
    table = _RuleTable(sc.controller.robot_history, sc.controller.puck_history)
    n = sc.robots.count
    s_count, w_count = len(times), len(wst)

    red = np.empty((runs, s_count))
    switches = np.zeros((runs, w_count), dtype=np.int64)
    totals = np.zeros((runs, 3), dtype=np.int64)
    for r in range(runs):
        rng = np.random.default_rng([seed, r])
        red[r], switches[r], totals[r] = _one_run(sc, om, rng, times, w_count, table)

    robot_fraction = np.empty((runs, s_count, 2))
    robot_fraction[:, :, 0] = red / n
    robot_fraction[:, :, 1] = 1.0 - robot_fraction[:, :, 0]
    puck_fraction = np.broadcast_to(puck_fractions_at(sc, times), (runs, s_count, 2)).copy()
    return Result(
        scenario=sc,
        times=times,
        robot_fraction=robot_fraction,
        puck_fraction=puck_fraction,
        alive=np.full((runs, s_count), n, dtype=np.int64),
        collected=np.zeros((runs, s_count, 2)),
        window_starts=wst,
        switches=switches,
        observations=totals[:, 0].copy(),
        pucks_seen=totals[:, 1].copy(),
        robots_seen=totals[:, 2].copy(),
        meta={"level": "des", "seed": seed, "runs": runs,
              "wall_seconds": time.perf_counter() - t_wall,
              "observation_model": om.as_dict()},
    )


def _one_run(sc: Scenario, om: ObservationModel, rng: np.random.Generator, times: np.ndarray,
             w_count: int, table: _RuleTable) -> tuple[list[int], list[int], list[int]]:
    """One replicate: red-robot counts at ``times``, switches per window, (obs, pucks, robots)."""
    env = simpy.Environment()
    n = sc.robots.count
    hp, hr = sc.controller.puck_history, sc.controller.robot_history
    duration = float(sc.run.duration)
    sw = float(sc.run.switch_window)
    starts, fracs = schedule_phases(sc)

    if om.interval_cv > 0:
        k = 1.0 / om.interval_cv**2
        theta = om.interval_mean / k
        next_interval = _stream(lambda m: rng.gamma(k, theta, m)).__next__
    else:
        next_interval = itertools.repeat(float(om.interval_mean)).__next__
    next_npucks = _stream(lambda m: rng.poisson(om.pucks_mean, m)).__next__
    next_nrobots = _stream(lambda m: rng.poisson(om.robots_mean if n > 1 else 0.0, m)).__next__
    next_u = _stream(rng.random).__next__
    full = table.full
    partial = table.partial
    inv_others = 1.0 / (n - 1) if n > 1 else 0.0

    red = initial_red_count(sc)
    p_red = float(fracs[0][0])
    n_obs = n_pucks = n_robots = 0
    sw_counts = [0] * w_count
    rec: list[int | None] = [None] * len(times)

    def robot(s: int):
        """One robot: ``s`` = 1 red, 0 green. Observes forever."""
        nonlocal red, n_obs, n_pucks, n_robots
        ph: deque[int] = deque(maxlen=hp)
        rh: deque[int] = deque(maxlen=hr)
        kp = kr = 0      # red entries in the puck / robot history
        lp = lr = 0      # entries in the puck / robot history
        while True:
            yield Timeout(env, next_interval())
            n_obs += 1
            m = next_npucks()
            if m:
                n_pucks += m
                q = p_red
                for _ in range(m):
                    c = 1 if next_u() < q else 0
                    if lp == hp:
                        kp += c - ph[0]
                    else:
                        lp += 1
                        kp += c
                    ph.append(c)
            m = next_nrobots()
            if m:
                n_robots += m
                q = (red - s) * inv_others
                for _ in range(m):
                    c = 1 if next_u() < q else 0
                    if lr == hr:
                        kr += c - rh[0]
                    else:
                        lr += 1
                        kr += c
                    rh.append(c)
            if lp and lr:
                if lp == hp and lr == hr:
                    p = full[s][kr][kp]
                else:
                    p = partial(s, kr, lr, kp, lp)
                if p > 0.0 and next_u() < p:
                    if s:
                        s = 0
                        red -= 1
                    else:
                        s = 1
                        red += 1
                    w = int(env.now // sw)
                    if w < w_count:
                        sw_counts[w] += 1

    def schedule():
        nonlocal p_red
        for t, f in zip(starts[1:], fracs[1:]):
            if t >= duration:
                break
            yield Timeout(env, t - env.now)
            p_red = float(f[0])

    def sampler():
        for j, t in enumerate(times):
            d = t - env.now
            if d > 0:
                yield Timeout(env, d)
            rec[j] = red

    env.process(schedule())
    env.process(sampler())
    n_red0 = red
    for i in range(n):
        env.process(robot(1 if i < n_red0 else 0))
    env.run(until=duration)
    # SimPy stops before the events due at ``until``: the last sample is taken here.
    out = [red if v is None else v for v in rec]
    return out, sw_counts, [n_obs, n_pucks, n_robots]

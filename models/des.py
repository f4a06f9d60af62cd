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
  ``interval_mean``, coefficient of variation ``interval_cv``), then observes: it sees
  ``Poisson(pucks_mean)`` pucks and ``Poisson(robots_mean)`` other robots, each red
  independently with the current probability (pucks: the schedule's red share; robots: the share
  of red among the other robots at that instant), pushes their colours into its two
  histories, and switches task with the probability the rule gives for its histories, using
  its own uniform draw. Of more than H entries seen at once only the last H are drawn (the
  others would drop out at once). Empty history (no puck or no robot seen yet): no switch
  (the rule's convention). All robots start with empty histories;
  ``round(initial_fractions[0] * N)`` of them on red, the rest on green.
- one schedule process that applies the schedule's events at their times (below);
- one sampling process recording, at ``0, sample_interval, ..., duration``, the robots on red
  and the robots alive (both kept incrementally, so a sample is O(1)).

Schedule events (:mod:`lmms.scenario`), the same objects the embodied level applies:

- ``puck_fractions``: from its time on, puck colours are drawn with the new shares;
- ``fail``: ``FailRobots.how_many(eligible)`` robots, drawn uniformly among the alive ones (of
  ``task``, if given), leave the world: their processes end, they no longer count as alive or
  on a task, and no one sees them. "stop" and "remove" are the same here (a stopped robot's
  beacon is dark; that it still blocks others' paths is not modelled);
- ``add``: ``count`` new robot processes with empty histories, on ``task`` or, with
  ``"random"``, each on a task drawn uniformly;
- ``pucks``: the puck count becomes ``count`` (shares kept).

The swarm events take effect at the first physics tick at or after their time, after a sample
due then (:func:`lmms.models.common.event_apply_time`), exactly as in the embodied runner, so
``Result.alive`` follows the embodied rule sample for sample. After each, the observation model
is rescaled to the new densities (:func:`lmms.models.common.density_scaled`: pucks seen in
proportion to the puck count, robots seen to the other alive robots). The number of robots an
observation sees is drawn when the robot starts waiting for it, so an observation whose
interval spans a swarm event still sees the old density (one interval, a few seconds; robots
seen when no other robot is alive are dropped).

Task-conditional model (``[model]`` with ``pucks_other_rate``, ``pucks_own_extra``,
``robots_own_bias``; :mod:`lmms.models.common`): a robot's pucks are drawn with the count and
colours of its own task at the current shares, its robots with the own-task bias, and each
entry repeats the one before it w.p. the chain's c for its history length
(:meth:`_Swarm.robot_conditional`, a separate, untuned process: ~1.5x slower); without those
fields the code and draws below are exactly the plain model's.

Noisy sensing: ``sensors.camera_detect_probability`` thins the counts through the observation
model (:mod:`lmms.models.common`); ``sensors.camera_misclassify_probability`` ``m`` turns a red
share ``q`` into the recorded ``q (1 - m) + (1 - q) m``, for pucks and beacons
(:func:`lmms.models.common.observed_share`; exactly ``q`` for ``m = 0``).

More than two tasks (``tasks.names`` with K > 2): a plain path (:class:`_SwarmK`, the same
observation model and events) with deque histories and count vectors per robot, colours drawn
from the K shares, and the decision of :func:`lmms.rule.decision` (leave, then where to, in
proportion to the deficits). The two-task code below is kept as it was (bit for bit); it takes
task weights and other decision functions through its rule tables.

Not modelled: puck collection (``collected`` is all zeros - the DES has no pucks to grasp; the
puck shares are imposed by the schedule), travel, occlusion. Switches are counted into
``run.switch_window`` windows by their time.

Randomness: run ``r`` uses ``numpy.random.default_rng([seed, r])`` for everything the robots
draw; identical seeds give identical results. Random numbers are drawn in blocks (Python lists)
and consumed in the deterministic order in which SimPy processes the events. The choices of a
swarm event (which robots fail, the tasks of new robots) come from
:func:`lmms.schedule.event_rng` keyed by (seed, run, event index), the stream the embodied level
keys them by; they draw nothing from the run's generator, so a scenario whose events are all
``puck_fractions`` gives the same numbers as before swarm events existed.

Histories: each is a FIFO ring buffer of the last H colours with a running red count. It is
stored bit-packed in a Python int (bit 0 = newest, 1 = red), which has exactly the semantics of
``collections.deque(maxlen=H)`` of 0/1 plus a running count, but pushes any number of entries
in three integer operations (:func:`push_bits`, the one definition the robots call and the
tests check against a deque) and counts with ``int.bit_count()``. A ``deque`` costs ~0.2 us
per entry; at 1000 robots that alone would have missed the speed target.

Speed: apart from SimPy's own event handling (~1.2-2 us per event), an observation costs a few
hundred nanoseconds: random numbers are drawn in numpy blocks; puck colours (which depend only
on the schedule phase) are drawn and bit-packed per block and phase; robot colours (which depend
on the others' states at the observation instant) take one block-drawn uniform each, compared
at the observation (in C, through ``map``, when there are many); the transition probabilities
for full histories are a precomputed ``(H_r+1) x (H_p+1)`` table per state (built with
:func:`lmms.rule.switch_probability_counts`), and for part-filled histories a per-call cache of
the same function. Measured figures: see ``simulate_des``'s docstring.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterable, Iterator

import numpy as np
import simpy
from simpy.events import Timeout
from simpy.exceptions import Interrupt

from lmms import rule
from lmms.models.common import (
    ObservationModel,
    check_scenario,
    density_scaled,
    event_apply_time,
    initial_red_count,
    initial_task_counts,
    misclassify_probability,
    observed_share,
    observed_shares,
    puck_fractions_at,
    rule_kwargs,
    sample_times,
    schedule_phases,
    swarm_events,
    window_starts,
)
from lmms.result import Result
from lmms.scenario import RANDOM_TASK, AddRobots, Event, FailRobots, Scenario, SetPuckCount
from lmms.schedule import event_rng

_BLOCK = 1 << 15


def _stream(draw, block: int = _BLOCK) -> Iterator:
    """Endless iterator over the values of ``draw(block)`` (an iterable), block after block."""
    while True:
        yield from draw(block)


class _RuleTable:
    """Switch probabilities from :mod:`lmms.rule`, looked up by history red counts (K = 2).

    ``full[s][kr][kp]``: probability that a robot in state ``s`` (1 = red, 0 = green) with full
    histories holding ``kr`` red robot entries and ``kp`` red puck entries leaves its task.
    ``partial(s, kr, lr, kp, lp)``: the same for histories of lengths ``lr``, ``lp`` (cached).
    ``kw``: the rule's name and the task weights per state (:func:`~lmms.models.common.
    rule_kwargs`; the paper's rule by default). Built per simulation call, so that a
    monkeypatched rule is honoured.
    """

    def __init__(self, hr: int, hp: int, kw: tuple[dict, dict] = ({}, {})) -> None:
        self.hr, self.hp = hr, hp
        self.kw_red, self.kw_green = kw
        kr, kp = np.meshgrid(np.arange(hr + 1), np.arange(hp + 1), indexing="ij")
        red = rule.switch_probability_counts(kr, hr, kp, hp, **self.kw_red)
        green = rule.switch_probability_counts(hr - kr, hr, hp - kp, hp, **self.kw_green)
        self.full = (np.asarray(green, dtype=float).tolist(), np.asarray(red, dtype=float).tolist())
        self.cache: dict[tuple[int, int, int, int, int], float] = {}

    def partial(self, s: int, kr: int, lr: int, kp: int, lp: int) -> float:
        key = (s, kr, lr, kp, lp)
        p = self.cache.get(key)
        if p is None:
            if s:
                p = float(rule.switch_probability_counts(kr, lr, kp, lp, **self.kw_red))
            else:
                p = float(rule.switch_probability_counts(lr - kr, lr, lp - kp, lp,
                                                         **self.kw_green))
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
    ``sample_interval``; ``robot_fraction``/``puck_fraction`` ``(R, S, 2)`` (robot shares over
    the alive robots; both 0 when none is alive, as the embodied level reports);
    ``alive`` ``(R, S)`` the alive robots (integers, following the schedule's ``fail`` and
    ``add`` events);
    ``collected`` zeros (collection is not modelled); ``switches`` ``(R, W)`` per
    ``switch_window``; ``observations``/``pucks_seen``/``robots_seen`` totals per run.
    ``meta``: ``level="des"``, ``seed``, ``wall_seconds``, ``observation_model``.

    Measured (2-core dev machine shared with other jobs, CPython 3.11, SimPy 4.1): the paper
    scenario (20 robots, 30 000 s, 90 000 observations) 0.17-0.21 s per run for H = 10,
    0.20-0.25 s for H = 100; 1000 robots x 30 000 s (4.5 M observations) 10.5-11.5 s at the
    paper's density (arena and pucks scaled with N: 1.6 pucks and 0.8 robots per observation),
    about 21 s in the paper's 315 m^2 arena (33 robots per observation). SimPy's own event
    handling is 1.2-2 us of the ~2.5 us per observation, the :func:`push_bits` calls ~0.15 us.
    """
    check_scenario(sc)
    runs = int(sc.run.runs if runs is None else runs)
    seed = int(sc.run.seed if seed is None else seed)
    if runs < 1:
        raise ValueError(f"runs = {runs!r}: must be >= 1")
    if seed < 0:
        raise ValueError(f"seed = {seed!r}: must be >= 0 (numpy SeedSequence entropy)")
    om = (obs_model or ObservationModel.from_scenario(sc)).with_overrides(
        interval=obs_interval, pucks=pucks_per_obs, robots=robots_per_obs)

    t_wall = time.perf_counter()
    if sc.n_tasks > 2:
        return _simulate_k(sc, om, runs, seed, t_wall)
    times = sample_times(sc)
    wst = window_starts(sc)
    default = sc.controller.rule == rule.DEFAULT_RULE and rule.is_uniform(
        sc.tasks.task_weights())
    table = _RuleTable(sc.controller.robot_history, sc.controller.puck_history,
                       ({}, {}) if default else (rule_kwargs(sc, 0), rule_kwargs(sc, 1)))
    n = sc.robots.count
    s_count, w_count = len(times), len(wst)

    red = np.empty((runs, s_count))
    alive = np.full((runs, s_count), n, dtype=np.int64)
    switches = np.zeros((runs, w_count), dtype=np.int64)
    totals = np.zeros((runs, 3), dtype=np.int64)
    for r in range(runs):
        rng = np.random.default_rng([seed, r])
        red[r], alive[r], switches[r], totals[r] = _one_run(sc, om, rng, times, w_count, table,
                                                            seed, r)

    robot_fraction = np.zeros((runs, s_count, 2))
    if (alive == n).all():
        robot_fraction[:, :, 0] = red / n
        robot_fraction[:, :, 1] = 1.0 - robot_fraction[:, :, 0]
    else:
        some = alive > 0
        robot_fraction[:, :, 0][some] = red[some] / alive[some]
        robot_fraction[:, :, 1][some] = 1.0 - robot_fraction[:, :, 0][some]
    puck_fraction = np.broadcast_to(puck_fractions_at(sc, times), (runs, s_count, 2)).copy()
    return Result(
        scenario=sc,
        times=times,
        robot_fraction=robot_fraction,
        puck_fraction=puck_fraction,
        alive=alive,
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


_BIN = bytes.maketrans(b"\x00\x01", b"01")


def _pack_bits(bits: np.ndarray, k: np.ndarray) -> list[int]:
    """Pack consecutive segments (lengths ``k``) of the 0/1 array ``bits`` into Python ints;
    bit ``i`` of code ``j`` is element ``i`` of segment ``j`` (vectorised; segments over 62
    bits are packed one by one)."""
    n = len(k)
    codes = np.zeros(n, dtype=np.int64)
    if bits.size:
        starts = np.concatenate(([0], np.cumsum(k)[:-1]))
        pos = np.arange(bits.size) - np.repeat(starts, k)
        big = k > 62
        ok = ~np.repeat(big, k)
        w = np.where(ok, bits.astype(np.int64) << np.where(ok, pos, 0), 0)
        nonempty = k > 0
        codes[nonempty] = np.add.reduceat(w, starts[nonempty])
    out = codes.tolist()
    if bits.size and big.any():
        for j in np.flatnonzero(big).tolist():
            seg = bits[starts[j]:starts[j] + k[j]].astype(np.uint8)
            out[j] = int(seg[::-1].tobytes().translate(_BIN), 2)
    return out


def push_bits(hist: int, length: int, h: int, m: int, code: int) -> tuple[int, int]:
    """Push ``m`` colours (1 = red; bit ``i`` of ``code`` is the ``i``-th most recent of them)
    into the bit-packed ring buffer ``hist`` of capacity ``h``; return ``(hist, length)``.

    Bit 0 holds the newest entry; entries shifted past bit ``h - 1`` are the oldest and drop
    out, exactly as ``collections.deque(maxlen=h)`` drops from its left end. The red count is
    ``hist.bit_count()``. Every push of the DES's robots goes through here (tested against a
    deque in tests/test_des.py; the call costs ~0.1 us, 15-20 % of a paper run). Only the last
    ``h`` of the ``m`` entries can survive, so ``code`` may hold just those.
    """
    k = m if m < h else h
    hist = ((hist << k) | (code & ((1 << k) - 1))) & ((1 << h) - 1)
    return hist, (length + m if length + m < h else h)


# --------------------------------------------------------------------------------------------
# one replicate
#
# The order in which the random streams below draw from the run's generator fixes every result
# (bit for bit): each stream draws a block when its previous one is used up, at the moment the
# processes ask for it, so only the order of the requests matters - keep it when changing code.


def _interval_source(rng: np.random.Generator, om: ObservationModel
                     ) -> Callable[[int], Iterable[float]]:
    """``draw(m)``: the next ``m`` intervals between two observations of one robot, seconds.

    Gamma distributed with mean ``om.interval_mean`` and coefficient of variation
    ``om.interval_cv`` (shape ``1/cv^2``); all equal to the mean when the CV is 0 (periodic).
    """
    if om.interval_cv > 0:
        shape = 1.0 / om.interval_cv**2
        theta = om.interval_mean / shape

        def draw(m: int) -> list[float]:
            return rng.gamma(shape, theta, m).tolist()
    else:
        def draw(m: int) -> Iterable[float]:
            return itertools.repeat(float(om.interval_mean), m)
    return draw


def _observation_source(rng: np.random.Generator, om: ObservationModel, mu_r: float,
                        hr: int) -> Callable[[], tuple[float, int, int]]:
    """``next_obs()``: ``(interval, robots seen, robots kept)`` of the next observation of any
    robot, drawn before it: the wait in seconds, ``Poisson(mu_r)`` robots seen, and how many
    of them enter the robot history (the last ``hr`` at most; older ones would drop out
    within the same observation)."""
    draw_interval = _interval_source(rng, om)

    def draw(m: int):
        seen = rng.poisson(mu_r, m)                  # drawn before the block's intervals
        return zip(draw_interval(m), seen.tolist(), np.minimum(seen, hr).tolist(), strict=False)

    return _stream(draw).__next__


def _puck_source(rng: np.random.Generator, mu_p: float, hp: int, q: float
                 ) -> Callable[[], tuple[int, int, int]]:
    """``next_puck()``: ``(pucks seen, pucks kept, packed colours)`` of the next observation
    while the red puck share is ``q``: ``Poisson(mu_p)`` pucks, the last ``hp`` at most
    kept, each red with probability ``q``, packed as :func:`push_bits` takes them (bit ``i``
    = ``i``-th most recent). Colours depend only on the schedule phase, so a whole block is
    drawn and packed at once; a schedule change starts a new source."""

    def blocks() -> Iterator[tuple[int, int, int]]:
        while True:
            m = rng.poisson(mu_p, _BLOCK)
            k = np.minimum(m, hp)
            bits = rng.random(int(k.sum())) < q
            yield from zip(m.tolist(), k.tolist(), _pack_bits(bits, k), strict=False)

    return blocks().__next__


def _count_source(rng: np.random.Generator, mu: float, hp: int
                  ) -> Callable[[], tuple[int, int]]:
    """``next()``: ``(pucks seen, pucks kept)`` of the next observation, ``Poisson(mu)`` and
    at most ``hp`` of them (the task-conditional model draws their colours at the
    observation)."""

    def blocks() -> Iterator[tuple[int, int]]:
        while True:
            m = rng.poisson(mu, _BLOCK)
            yield from zip(m.tolist(), np.minimum(m, hp).tolist(), strict=False)

    return blocks().__next__


def _uniform_sources(rng: np.random.Generator
                     ) -> tuple[Callable[[], float], Callable[[int, float], int]]:
    """``(next_u, robot_code)``: uniforms on [0, 1), one at a time (decisions and a few robot
    colours), and ``robot_code(k, q)``, ``k`` robot colours each red with probability ``q``
    packed as :func:`push_bits` takes them (bit ``i`` = ``i``-th).

    Robot colours depend on the other robots' states at the observation instant, so they
    cannot be drawn ahead like the pucks' - only their uniforms can. Fewer than 5 take one
    ``next_u()`` each; more take a slice of a second block of uniforms and are compared with
    ``q`` in C (``map``), which is what keeps crowded arenas (tens of robots in view) fast.
    """
    next_u = _stream(lambda m: rng.random(m).tolist()).__next__
    ublock: list[float] = []
    ui = 0

    def robot_code(k: int, q: float) -> int:
        nonlocal ublock, ui
        if k < 5:
            code = 0
            for _ in range(k):
                code = (code << 1) | (next_u() < q)
            return code
        j = ui + k
        if j > len(ublock):
            ublock = ublock[ui:] + rng.random(max(_BLOCK, k)).tolist()
            ui, j = 0, k
        seg = ublock[ui:j]
        ui = j
        return int(bytes(map(q.__gt__, seg)).translate(_BIN), 2)

    return next_u, robot_code


def _run_schedule(swarm, starts: np.ndarray, fracs: np.ndarray, duration: float,
                  share: Callable, set_pucks: Callable[[], None]):
    """The schedule process both swarms run (see :meth:`_Swarm.schedule`): at each phase
    start after the first, ``swarm.q_puck = share(phase fractions)`` then ``set_pucks()``;
    each swarm event at its apply time, after a zero wait, through ``swarm.apply``. Puck
    changes go before swarm events at the same instant, each in schedule order."""
    env = swarm.env
    actions: list = [(float(t), 0, j, None, share(f))
                     for j, (t, f) in enumerate(zip(starts[1:], fracs[1:], strict=False))]
    actions += [(event_apply_time(swarm.sc, ev.time), 1, k, ev, None)
                for k, ev in swarm_events(swarm.sc)]
    actions.sort(key=lambda a: (a[0], a[1], a[2]))
    for t, kind, k, ev, q in actions:
        if t >= duration:
            break
        yield Timeout(env, t - env.now)
        if kind == 0:
            swarm.q_puck = q
            set_pucks()
        else:
            yield Timeout(env, 0.0)
            swarm.apply(ev, k)


class _Swarm:
    """What the SimPy processes of one replicate share: the random sources, the rule table,
    the robots' tasks and processes, the number of robots on red and alive, and the running
    totals (observations, pucks and robots seen, switches per ``run.switch_window`` window).

    ``red`` and ``alive`` are kept incrementally (one switch changes ``red`` by one), so the
    robots' colour draws and the sampler read them in O(1); ``task[i]`` (1 red, 0 green) and
    ``procs[i]`` (``None`` once failed) are what a ``fail`` event picks from. The processes
    are :meth:`robot` (one per robot), :meth:`schedule` and :meth:`sampler`. Attributes, not
    closures, carry the shared state; the robot process copies what does not change into
    locals, as its loop body runs once per observation (90 000 times in a paper run).

    Robot colours: an observing robot in state ``s`` records each robot it sees red w.p.
    ``(red - s) * q_scale + q_off``, i.e. the red share among the ``others = alive - 1`` other
    alive robots passed through :func:`~lmms.models.common.observed_share`
    (``q_scale = (1 - 2m) / others``, ``q_off = m``; ``1 / others`` and ``0`` without
    misclassification, exactly the share).
    """

    __slots__ = ("env", "rng", "sc", "seed", "run", "om0", "om", "hp", "hr", "mu_p", "q_puck",
                 "mis", "next_obs", "next_pucks", "next_u", "robot_code", "table", "red",
                 "cond", "bias", "p_red", "c_p", "c_r",
                 "alive", "others", "q_scale", "q_off", "pucks", "task", "procs", "n_obs",
                 "n_pucks", "n_robots", "switch_window", "switch_counts")

    def __init__(self, env: simpy.Environment, sc: Scenario, om: ObservationModel,
                 rng: np.random.Generator, table: _RuleTable, w_count: int, seed: int = 0,
                 run: int = 0) -> None:
        n = sc.robots.count
        self.env, self.rng, self.table, self.sc = env, rng, table, sc
        self.seed, self.run, self.om0 = seed, run, om
        self.hp, self.hr = sc.controller.puck_history, sc.controller.robot_history
        self.mis = misclassify_probability(sc)
        self.mu_p = om.pucks_mean
        mu_r = om.robots_mean if n > 1 else 0.0      # a lone robot has no one to see
        self.alive, self.pucks = n, int(sc.pucks.count)
        self._set_others()
        self.next_obs = _observation_source(rng, om, mu_r, self.hr)
        self.q_puck = float(schedule_phases(sc)[1][0][0])
        self.om, self.cond = om, om.conditional
        self.bias = float(om.robots_own_bias) if self.cond else 1.0
        self.c_p = om.repeat_chain("pucks", self.hp)
        self.c_r = om.repeat_chain("robots", self.hr)
        self._set_puck_sources()
        self.next_u, self.robot_code = _uniform_sources(rng)
        self.red = initial_red_count(sc)
        self.task: list[int] = []
        self.procs: list[simpy.Process | None] = []
        self.n_obs = self.n_pucks = self.n_robots = 0
        self.switch_window = float(sc.run.switch_window)
        self.switch_counts = [0] * w_count

    def _set_puck_sources(self) -> None:
        """``next_pucks[s]``: the puck source of a robot in state ``s`` (0 green, 1 red) for
        the current red puck share and observation model. Plain model: one source shared by
        both states (the draws of the original code, bit for bit); task-conditional: one per
        state, with that state's counts and red share (``ObservationModel.puck_means``)."""
        if not self.cond:
            src = _puck_source(self.rng, self.mu_p, self.hp,
                               observed_share(self.q_puck, self.mis))
            self.next_pucks = (src, src)
            return
        q = np.array([self.q_puck, 1.0 - self.q_puck])
        srcs, p_red = [], []
        for task in (1, 0):                       # state 0 forages green (task 1), 1 red
            m = self.om.puck_means(q, task)
            mu = float(m.sum())
            srcs.append(_count_source(self.rng, mu, self.hp))
            p_red.append(observed_share(float(m[0]) / mu if mu > 0 else 0.0, self.mis))
        self.next_pucks = tuple(srcs)
        self.p_red = tuple(p_red)

    def sticky_code(self, k: int, q: float, prev: int, c: float) -> int:
        """``k`` colours (1 = red), packed as :func:`push_bits` takes them, of entries that
        each copy the colour of the entry before them w.p. ``c`` (a repeated sighting) and
        are otherwise red w.p. ``q``; ``prev`` is the colour of the history's newest entry
        (-1: empty history, so the first entry is fresh)."""
        next_u = self.next_u
        code = 0
        for _ in range(k):
            if prev >= 0 and c > 0.0 and next_u() < c:
                v = prev
            else:
                v = 1 if next_u() < q else 0
            code = (code << 1) | v
            prev = v
        return code

    def robot_q(self, s: int) -> float:
        """Task-conditional model: the chance that a robot seen by a robot in state ``s`` is
        recorded red (the other alive robots weighted by ``robots_own_bias`` for the
        observer's own task; misclassification applied)."""
        b, red, others = self.bias, self.red, self.others
        if s:
            own = b * (red - 1)
            q = own / (own + others - red + 1) if own + others - red + 1 > 0 else 0.0
        else:
            own = b * (others - red)
            q = red / (red + own) if red + own > 0 else 0.0
        return observed_share(q, self.mis)

    def _set_others(self) -> None:
        """``others``, ``q_scale`` and ``q_off`` for the current ``alive`` count."""
        self.others = max(self.alive - 1, 0)
        inv = 1.0 / self.others if self.others else 0.0
        self.q_scale = inv if self.mis == 0.0 else inv * (1.0 - 2.0 * self.mis)
        self.q_off = self.mis if self.mis else 0.0

    def start_robot(self, s: int) -> None:
        """Start a new robot process in state ``s`` (1 red, 0 green) with empty histories."""
        i = len(self.task)
        self.task.append(s)
        proc = self.robot_conditional if self.cond else self.robot
        self.procs.append(self.env.process(proc(i, s)))

    def switched(self, i: int, s: int) -> int:
        """Robot ``i`` in state ``s`` (1 red, 0 green) switches now: update ``red`` and
        ``task[i]``, count the switch in the window of ``env.now``; return the new state."""
        if s:
            self.red -= 1
        else:
            self.red += 1
        w = int(self.env.now // self.switch_window)
        if w < len(self.switch_counts):
            self.switch_counts[w] += 1
        s = 0 if s else 1
        self.task[i] = s
        return s

    def robot(self, i: int, s: int):
        """Robot ``i``'s process: ``s`` = 1 red, 0 green at the start; observes until it
        fails (a ``fail`` event interrupts it).

        Per observation: wait the interval, push the pucks and robots seen into the two
        histories (:func:`push_bits`; bit-packed, bit 0 newest, 1 = red), then switch with the
        rule's probability for the histories' red counts, using its own uniform draw. Two
        copies of that step: while a history is filling (lengths tracked, the rule's cache
        for part-filled histories; no switch while either is empty), and once both are full
        (the common case: a plain table lookup).
        """
        env, next_u, robot_code = self.env, self.next_u, self.robot_code
        full, partial = self.table.full, self.table.partial
        cond = self.cond
        hp, hr = self.hp, self.hr
        ph = rh = 0      # bit-packed puck / robot history, bit 0 = newest, 1 = red
        kp = kr = 0      # red entries in the puck / robot history
        lp = lr = 0      # entries in the puck / robot history
        try:
            while lp < hp or lr < hr:
                dt, mr, kr_ = self.next_obs()
                yield Timeout(env, dt)
                self.n_obs += 1
                mp, _, code = self.next_pucks[s]()
                if mp:
                    self.n_pucks += mp
                    ph, lp = push_bits(ph, lp, hp, mp, code)
                    kp = ph.bit_count()
                if mr and self.others:
                    self.n_robots += mr
                    q = self.robot_q(s) if cond else \
                        (self.red - s) * self.q_scale + self.q_off   # red among the others
                    rh, lr = push_bits(rh, lr, hr, mr, robot_code(kr_, q))
                    kr = rh.bit_count()
                if lp and lr:
                    if lp == hp and lr == hr:
                        p = full[s][kr][kp]
                    else:
                        p = partial(s, kr, lr, kp, lp)
                    if p > 0.0 and next_u() < p:
                        s = self.switched(i, s)
            tab = full[s]
            while True:
                dt, mr, kr_ = self.next_obs()
                yield Timeout(env, dt)
                self.n_obs += 1
                mp, _, code = self.next_pucks[s]()
                if mp:
                    self.n_pucks += mp
                    ph, _ = push_bits(ph, hp, hp, mp, code)
                    kp = ph.bit_count()
                if mr and self.others:
                    self.n_robots += mr
                    q = self.robot_q(s) if cond else (self.red - s) * self.q_scale + self.q_off
                    # one robot seen (the usual case): its colour without a robot_code call
                    rh, _ = push_bits(rh, hr, hr, mr,
                                      next_u() < q if kr_ == 1 else robot_code(kr_, q))
                    kr = rh.bit_count()
                p = tab[kr][kp]
                if p and next_u() < p:
                    s = self.switched(i, s)
                    tab = full[s]
        except Interrupt:
            return

    def robot_conditional(self, i: int, s: int):
        """Robot ``i``'s process under the task-conditional observation model (module
        docstring): as :meth:`robot`, with the puck count and red share of its own state
        (``next_pucks[s]``, ``p_red[s]``), robot colours from :meth:`robot_q`, and each
        entry a repeat of the one before it w.p. :meth:`ObservationModel.repeat_chain` of
        its history length (:meth:`sticky_code`). One loop for filling and full histories
        (not tuned)."""
        env, next_u = self.env, self.next_u
        full, partial = self.table.full, self.table.partial
        hp, hr, c_p, c_r = self.hp, self.hr, self.c_p, self.c_r
        ph = rh = 0
        kp = kr = 0
        lp = lr = 0
        try:
            while True:
                dt, mr, kr_ = self.next_obs()
                yield Timeout(env, dt)
                self.n_obs += 1
                mp, kp_ = self.next_pucks[s]()
                if mp:
                    self.n_pucks += mp
                    code = self.sticky_code(kp_, self.p_red[s], (ph & 1) if lp else -1, c_p)
                    ph, lp = push_bits(ph, lp, hp, mp, code)
                    kp = ph.bit_count()
                if mr and self.others:
                    self.n_robots += mr
                    code = self.sticky_code(kr_, self.robot_q(s), (rh & 1) if lr else -1, c_r)
                    rh, lr = push_bits(rh, lr, hr, mr, code)
                    kr = rh.bit_count()
                if lp and lr:
                    p = full[s][kr][kp] if lp == hp and lr == hr else partial(s, kr, lr, kp, lp)
                    if p > 0.0 and next_u() < p:
                        s = self.switched(i, s)
        except Interrupt:
            return

    def schedule(self, starts: np.ndarray, fracs: np.ndarray, duration: float):
        """Process: the schedule's events in time order, up to ``duration`` (s).

        At each phase start of :func:`~lmms.models.common.schedule_phases` (the
        ``puck_fractions`` events), a new puck source with that phase's red share (pucks
        already drawn for the old phase are discarded). Each swarm event (``fail``, ``add``,
        ``pucks``) at its :func:`~lmms.models.common.event_apply_time`, after a zero wait that
        lets a sample due at that instant record the state before it (:meth:`apply`).
        """
        yield from _run_schedule(self, starts, fracs, duration, lambda f: float(f[0]),
                                 self._set_puck_sources)

    def apply(self, ev: Event, k: int) -> None:
        """Apply swarm event ``ev`` (schedule index ``k``) now: see the module docstring. The
        robots that fail and the tasks of new ones come from
        :func:`lmms.schedule.event_rng` ``(seed, run, k)``; the observation model is then
        rescaled to the new densities (:func:`~lmms.models.common.density_scaled`)."""
        names = list(self.sc.tasks.names)
        g = event_rng(self.seed, self.run, k)
        if isinstance(ev, FailRobots):
            want = None if ev.task is None else (1 if names.index(ev.task) == 0 else 0)
            eligible = [i for i, p in enumerate(self.procs)
                        if p is not None and (want is None or self.task[i] == want)]
            m = ev.how_many(len(eligible))
            if m:
                for i in np.sort(g.choice(np.asarray(eligible), size=m, replace=False)).tolist():
                    self.procs[i].interrupt()
                    self.procs[i] = None
                    self.red -= self.task[i]
                    self.alive -= 1
        elif isinstance(ev, AddRobots):
            if ev.task == RANDOM_TASK:
                idx = g.integers(0, len(names), size=ev.count).tolist()
            else:
                idx = [names.index(ev.task)] * int(ev.count)
            for t in idx:
                s = 1 if t == 0 else 0
                self.red += s
                self.alive += 1
                self.start_robot(s)
        elif isinstance(ev, SetPuckCount):
            self.pucks = int(ev.count)
        else:
            raise TypeError(f"not a swarm event: {ev!r}")
        om = self.om = density_scaled(self.om0, self.sc, self.alive, self.pucks)
        if isinstance(ev, SetPuckCount):
            self.mu_p = om.pucks_mean
            self._set_puck_sources()
        else:
            self._set_others()
            mu_r = om.robots_mean if self.alive > 1 else 0.0
            self.next_obs = _observation_source(self.rng, om, mu_r, self.hr)

    def sampler(self, times: np.ndarray, rec: list[int | None], rec_alive: list[int | None]):
        """Process: ``rec[j]`` = robots on red and ``rec_alive[j]`` = robots alive at
        ``times[j]`` (s). SimPy stops before the events due at ``until``, so the last entries
        may stay ``None`` (see :func:`_one_run`)."""
        env = self.env
        for j, t in enumerate(times):
            d = t - env.now
            if d > 0:
                yield Timeout(env, d)
            rec[j] = self.red
            rec_alive[j] = self.alive


def _one_run(sc: Scenario, om: ObservationModel, rng: np.random.Generator, times: np.ndarray,
             w_count: int, table: _RuleTable, seed: int = 0, run: int = 0
             ) -> tuple[list[int], list[int], list[int], list[int]]:
    """One replicate: red-robot and alive-robot counts at ``times``, switches per window,
    (obs, pucks, robots).

    One ``simpy.Environment`` with the schedule, the sampler and ``N`` robot processes (see
    :class:`_Swarm`), created in that order (SimPy breaks ties between simultaneous events by
    creation order, so the order is part of the result); robots ``0 .. round(f N) - 1`` start
    on red. All random numbers of the robots come from ``rng``; a swarm event's choices from
    :func:`lmms.schedule.event_rng` ``(seed, run, event index)``.
    """
    env = simpy.Environment()
    swarm = _Swarm(env, sc, om, rng, table, w_count, seed, run)
    duration = float(sc.run.duration)
    starts, fracs = schedule_phases(sc)
    rec: list[int | None] = [None] * len(times)
    rec_alive: list[int | None] = [None] * len(times)
    env.process(swarm.schedule(starts, fracs, duration))
    env.process(swarm.sampler(times, rec, rec_alive))
    n_red0 = swarm.red
    for i in range(sc.robots.count):
        swarm.start_robot(1 if i < n_red0 else 0)
    env.run(until=duration)
    # SimPy stops before the events due at ``until``: the last sample is taken here.
    out = [swarm.red if v is None else v for v in rec]
    out_alive = [swarm.alive if v is None else v for v in rec_alive]
    return out, out_alive, swarm.switch_counts, [swarm.n_obs, swarm.n_pucks, swarm.n_robots]


# --------------------------------------------------------------------------------------------
# K > 2 tasks
#
# The same well-mixed model for any number of tasks, written plainly (the K = 2 code above is
# tuned for speed and kept as it was, so its results stay bit for bit): each robot's histories
# are deques of the last H colours with a count per colour; pucks seen are each of type k with
# the schedule's (recorded) share, robots seen each on task k with the (recorded) share of the
# other alive robots on it; the decision is :func:`lmms.rule.decision` (leave, then where to,
# in proportion to the deficits), cached by history contents.


class _SwarmK:
    """The SimPy processes of one K-task replicate: robots, schedule, sampler (as
    :class:`_Swarm`, with task counts ``cnt`` instead of the red count)."""

    def __init__(self, env: simpy.Environment, sc: Scenario, om: ObservationModel,
                 rng: np.random.Generator, w_count: int, seed: int, run: int) -> None:
        self.env, self.sc, self.rng, self.om0 = env, sc, rng, om
        self.seed, self.run = seed, run
        self.k = sc.n_tasks
        self.hp, self.hr = sc.controller.puck_history, sc.controller.robot_history
        self.mis = misclassify_probability(sc)
        self.rule, self.weights = sc.controller.rule, sc.tasks.task_weights()
        self.cache: dict[tuple, tuple[float, np.ndarray | None]] = {}
        self.cnt = [0] * self.k
        self.alive, self.pucks = int(sc.robots.count), int(sc.pucks.count)
        self.q_puck = np.asarray(schedule_phases(sc)[1][0], dtype=float)
        self._set_density(om)
        self.task: list[int] = []
        self.procs: list[simpy.Process | None] = []
        self.n_obs = self.n_pucks = self.n_robots = 0
        self.switch_window = float(sc.run.switch_window)
        self.switch_counts = [0] * w_count
        cv = om.interval_cv
        self.shape = 1.0 / cv**2 if cv > 0 else 0.0

    def _set_density(self, om: ObservationModel) -> None:
        self.om = om
        self.mu_p = om.pucks_mean
        self.mu_r = om.robots_mean if self.alive > 1 else 0.0
        self._set_pucks()

    def _set_pucks(self) -> None:
        """Puck counts and colour CDFs per observer task (``mu_ps``, ``p_cdfs``): the same
        for every task in the plain model, the task-conditional ones otherwise."""
        om = self.om
        self.p_cdf = np.cumsum(observed_shares(self.q_puck, self.mis))
        if not om.conditional:
            self.mu_ps = [self.mu_p] * self.k
            self.p_cdfs = [self.p_cdf] * self.k
            return
        self.mu_ps, self.p_cdfs = [], []
        for t in range(self.k):
            m = om.puck_means(self.q_puck, t)
            tot = float(m.sum())
            self.mu_ps.append(tot)
            self.p_cdfs.append(np.cumsum(observed_shares(m / tot, self.mis)) if tot > 0
                               else self.p_cdf)

    def interval(self) -> float:
        """Seconds to the next observation (gamma, mean ``interval_mean``, CV as set)."""
        om = self.om
        if self.shape == 0.0:
            return float(om.interval_mean)
        return float(self.rng.gamma(self.shape, om.interval_mean / self.shape))

    def start_robot(self, s: int) -> None:
        i = len(self.task)
        self.task.append(s)
        self.cnt[s] += 1
        self.procs.append(self.env.process(self.robot(i, s)))

    def robot(self, i: int, s: int):
        """Robot ``i`` on task ``s``: observe, push, decide, until it fails."""
        from collections import deque
        rng, k = self.rng, self.k
        cond = self.om.conditional
        c_p = self.om.repeat_chain("pucks", self.hp)
        c_r = self.om.repeat_chain("robots", self.hr)
        ph: deque[int] = deque(maxlen=self.hp)
        rh: deque[int] = deque(maxlen=self.hr)
        pc = [0] * k
        rc = [0] * k
        try:
            while True:
                mr = int(rng.poisson(self.mu_r)) if self.mu_r > 0 else 0
                yield Timeout(self.env, self.interval())
                self.n_obs += 1
                mu_p = self.mu_ps[s]
                mp = int(rng.poisson(mu_p)) if mu_p > 0 else 0
                if mp:
                    self.n_pucks += mp
                    cols = np.searchsorted(self.p_cdfs[s], rng.random(min(mp, self.hp)),
                                           side="right")
                    if c_p:
                        cols = self._repeat(cols, ph[-1] if ph else -1, c_p)
                    for c in np.minimum(cols, k - 1).tolist():
                        if len(ph) == self.hp:
                            pc[ph[0]] -= 1
                        ph.append(c)
                        pc[c] += 1
                others = self.alive - 1
                if mr and others > 0:
                    self.n_robots += mr
                    q = np.asarray(self.cnt, dtype=float)
                    q[s] -= 1.0
                    if cond:
                        q = observed_shares(self.om.robot_weights(np.maximum(q, 0.0), s),
                                            self.mis)
                    else:
                        q = observed_shares(np.maximum(q, 0.0) / others, self.mis)
                    cols = np.searchsorted(np.cumsum(q), rng.random(min(mr, self.hr)),
                                           side="right")
                    if c_r:
                        cols = self._repeat(cols, rh[-1] if rh else -1, c_r)
                    for c in np.minimum(cols, k - 1).tolist():
                        if len(rh) == self.hr:
                            rc[rh[0]] -= 1
                        rh.append(c)
                        rc[c] += 1
                if ph and rh:
                    key = (s, tuple(rc), tuple(pc))
                    dec = self.cache.get(key)
                    if dec is None:
                        dec = self.cache[key] = rule.decision(rc, pc, s, rule=self.rule,
                                                              weights=self.weights)
                    p, dest = dec
                    if p > 0.0 and rng.random() < p:
                        new = int(rng.choice(k, p=dest))
                        self.cnt[s] -= 1
                        self.cnt[new] += 1
                        s = self.task[i] = new
                        w = int(self.env.now // self.switch_window)
                        if w < len(self.switch_counts):
                            self.switch_counts[w] += 1
        except Interrupt:
            return

    def _repeat(self, cols: np.ndarray, prev: int, c: float) -> np.ndarray:
        """Task-conditional model: each entry (oldest first) repeats the one before it w.p.
        ``c`` (the first repeats ``prev``, the history's newest entry; -1: none)."""
        out = cols.copy()
        u = self.rng.random(len(out))
        for j in range(len(out)):
            if u[j] < c and prev >= 0:
                out[j] = prev
            prev = int(out[j])
        return out

    def schedule(self, starts: np.ndarray, fracs: np.ndarray, duration: float):
        """Process: puck-share changes at the phase starts, swarm events at their apply
        times (after a sample due then), as :meth:`_Swarm.schedule`."""
        yield from _run_schedule(self, starts, fracs, duration,
                                 lambda f: np.asarray(f, dtype=float), self._set_pucks)

    def apply(self, ev: Event, j: int) -> None:
        """Swarm event ``ev`` (schedule index ``j``), choices from
        :func:`lmms.schedule.event_rng` as at the other levels."""
        names = list(self.sc.tasks.names)
        g = event_rng(self.seed, self.run, j)
        if isinstance(ev, FailRobots):
            want = None if ev.task is None else names.index(ev.task)
            eligible = [i for i, p in enumerate(self.procs)
                        if p is not None and (want is None or self.task[i] == want)]
            m = ev.how_many(len(eligible))
            if m:
                for i in np.sort(g.choice(np.asarray(eligible), size=m, replace=False)).tolist():
                    self.procs[i].interrupt()
                    self.procs[i] = None
                    self.cnt[self.task[i]] -= 1
                    self.alive -= 1
        elif isinstance(ev, AddRobots):
            if ev.task == RANDOM_TASK:
                idx = g.integers(0, len(names), size=ev.count).tolist()
            else:
                idx = [names.index(ev.task)] * int(ev.count)
            for t in idx:
                self.alive += 1
                self.start_robot(int(t))
        elif isinstance(ev, SetPuckCount):
            self.pucks = int(ev.count)
        else:
            raise TypeError(f"not a swarm event: {ev!r}")
        self._set_density(density_scaled(self.om0, self.sc, self.alive, self.pucks))

    def sampler(self, times: np.ndarray, rec: list, rec_alive: list):
        """Process: task counts and alive robots at the sample times."""
        env = self.env
        for j, t in enumerate(times):
            d = t - env.now
            if d > 0:
                yield Timeout(env, d)
            rec[j] = list(self.cnt)
            rec_alive[j] = self.alive


def _simulate_k(sc: Scenario, om: ObservationModel, runs: int, seed: int,
                t_wall: float) -> Result:
    """:func:`simulate_des` for K > 2 tasks (see the section comment above)."""
    times = sample_times(sc)
    wst = window_starts(sc)
    k = sc.n_tasks
    s_count, w_count = len(times), len(wst)
    counts = np.zeros((runs, s_count, k))
    alive = np.zeros((runs, s_count), dtype=np.int64)
    switches = np.zeros((runs, w_count), dtype=np.int64)
    totals = np.zeros((runs, 3), dtype=np.int64)
    starts, fracs = schedule_phases(sc)
    duration = float(sc.run.duration)
    for r in range(runs):
        rng = np.random.default_rng([seed, r])
        env = simpy.Environment()
        sw = _SwarmK(env, sc, om, rng, w_count, seed, r)
        rec: list = [None] * s_count
        rec_alive: list = [None] * s_count
        env.process(sw.schedule(starts, fracs, duration))
        env.process(sw.sampler(times, rec, rec_alive))
        for t, c in enumerate(initial_task_counts(sc).tolist()):
            for _ in range(c):
                sw.start_robot(t)
        env.run(until=duration)
        counts[r] = [list(sw.cnt) if v is None else v for v in rec]
        alive[r] = [sw.alive if v is None else v for v in rec_alive]
        switches[r] = sw.switch_counts
        totals[r] = [sw.n_obs, sw.n_pucks, sw.n_robots]
    some = alive > 0
    robot_fraction = np.zeros((runs, s_count, k))
    robot_fraction[some] = counts[some] / alive[some][:, None]
    puck_fraction = np.broadcast_to(puck_fractions_at(sc, times), (runs, s_count, k)).copy()
    return Result(
        scenario=sc, times=times, robot_fraction=robot_fraction, puck_fraction=puck_fraction,
        alive=alive, collected=np.zeros((runs, s_count, k)), window_starts=wst,
        switches=switches, observations=totals[:, 0].copy(), pucks_seen=totals[:, 1].copy(),
        robots_seen=totals[:, 2].copy(),
        meta={"level": "des", "seed": seed, "runs": runs,
              "wall_seconds": time.perf_counter() - t_wall,
              "observation_model": om.as_dict()})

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
- one schedule process that changes the puck shares at the events' times;
- one sampling process recording, at ``0, sample_interval, ..., duration``, the share of robots
  on each task (the global red count is kept incrementally, so a sample is O(1)).

Not modelled: puck collection (``collected`` is all zeros - the DES has no pucks to grasp; the
puck shares are imposed by the schedule), robot failures (``alive`` = N throughout), travel,
occlusion. Switches are counted into ``run.switch_window`` windows by their time.

Randomness: run ``r`` uses ``numpy.random.default_rng([seed, r])`` only; identical seeds give
identical results. Random numbers are drawn in blocks (Python lists) and consumed in the
deterministic order in which SimPy processes the events.

Histories: each is a FIFO ring buffer of the last H colours with a running red count. It is
stored bit-packed in a Python int (bit 0 = newest, 1 = red; see :func:`push_bits`), which has
exactly the semantics of ``collections.deque(maxlen=H)`` of 0/1 plus a running count (the tests
check this against a deque), but pushes any number of entries in three integer operations and
counts with ``int.bit_count()``. A ``deque`` costs ~0.2 us per entry; at 1000 robots that alone
would have missed the speed target.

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
    """Endless iterator over the values of ``draw(block)`` (an iterable), block after block."""
    while True:
        yield from draw(block)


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

    Measured (2-core dev machine shared with other jobs, CPython 3.11, SimPy 4.1): the paper
    scenario (20 robots, 30 000 s, 90 000 observations) 0.17-0.22 s per run for H = 10,
    0.20-0.27 s for H = 100; 1000 robots x 30 000 s (4.5 M observations) 10-11 s at the paper's
    density (arena and pucks scaled with N: 1.6 pucks and 0.8 robots per observation), 20 s in
    the paper's 315 m^2 arena (33 robots per observation). SimPy's own event handling is
    1.2-2 us of the 2.3 us per observation.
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
    ``hist.bit_count()``. The DES inlines this (tested against a deque in tests/test_des.py).
    Only the last ``h`` of the ``m`` entries can survive, so ``code`` may hold just those.
    """
    k = m if m < h else h
    hist = ((hist << k) | (code & ((1 << k) - 1))) & ((1 << h) - 1)
    return hist, (length + m if length + m < h else h)


def _one_run(sc: Scenario, om: ObservationModel, rng: np.random.Generator, times: np.ndarray,
             w_count: int, table: _RuleTable) -> tuple[list[int], list[int], list[int]]:
    """One replicate: red-robot counts at ``times``, switches per window, (obs, pucks, robots).

    Histories are bit-packed ring buffers (Python ints, see :func:`push_bits`): a push of any
    number of entries is a shift, an or and a mask, and the red count a ``bit_count()``, which
    keeps the per-observation work at a few hundred nanoseconds. Puck colours depend only on
    the schedule phase, so they are drawn and packed in numpy blocks per phase; robot colours
    depend on the other robots' states at the instant of the observation and are drawn then.
    """
    env = simpy.Environment()
    n = sc.robots.count
    hp, hr = sc.controller.puck_history, sc.controller.robot_history
    pmask, rmask = (1 << hp) - 1, (1 << hr) - 1
    duration = float(sc.run.duration)
    sw = float(sc.run.switch_window)
    starts, fracs = schedule_phases(sc)
    mu_p = om.pucks_mean
    mu_r = om.robots_mean if n > 1 else 0.0

    # Per observation, drawn before it: (interval, robots seen, how many of them are kept:
    # the last h_r at most, as older ones would drop out within the same observation).
    if om.interval_cv > 0:
        shape = 1.0 / om.interval_cv**2
        theta = om.interval_mean / shape

        def draw_interval(m: int) -> list[float]:
            return rng.gamma(shape, theta, m).tolist()
    else:
        def draw_interval(m: int):
            return itertools.repeat(float(om.interval_mean), m)

    def draw_obs(m: int):
        nr = rng.poisson(mu_r, m)
        return zip(draw_interval(m), nr.tolist(), np.minimum(nr, hr).tolist(), strict=False)

    def puck_stream(q: float) -> Iterator[tuple[int, int, int]]:
        """(pucks seen, how many kept, packed colours) per observation, for red share q."""
        while True:
            m = rng.poisson(mu_p, _BLOCK)
            k = np.minimum(m, hp)
            bits = rng.random(int(k.sum())) < q
            yield from zip(m.tolist(), k.tolist(), _pack_bits(bits, k), strict=False)

    next_obs = _stream(draw_obs).__next__
    next_puck = puck_stream(float(fracs[0][0])).__next__
    next_u = _stream(lambda m: rng.random(m).tolist()).__next__
    ublock: list[float] = []
    ui = 0

    def robot_code(k: int, q: float) -> int:
        """``k`` robot colours, red w.p. ``q`` each, packed (bit i = i-th): one uniform each,
        compared in C for many (a second block source of uniforms)."""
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

    full = table.full
    partial = table.partial
    inv_others = 1.0 / (n - 1) if n > 1 else 0.0

    red = initial_red_count(sc)
    n_obs = n_pucks = n_robots = 0
    sw_counts = [0] * w_count
    rec: list[int | None] = [None] * len(times)

    def robot(s: int):
        """One robot: ``s`` = 1 red, 0 green. Observes forever.

        Two copies of the observation step: while a history is filling (lengths tracked, the
        rule's cache for part-filled histories), and once both are full (the common case)."""
        nonlocal red, n_obs, n_pucks, n_robots
        ph = rh = 0      # bit-packed puck / robot history, bit 0 = newest, 1 = red
        kp = kr = 0      # red entries in the puck / robot history
        lp = lr = 0      # entries in the puck / robot history
        while lp < hp or lr < hr:
            dt, mr, kr_ = next_obs()
            yield Timeout(env, dt)
            n_obs += 1
            mp, kp_, code = next_puck()
            if mp:
                n_pucks += mp
                ph = ((ph << kp_) | code) & pmask
                lp = lp + mp if lp + mp < hp else hp
                kp = ph.bit_count()
            if mr:
                n_robots += mr
                rh = ((rh << kr_) | robot_code(kr_, (red - s) * inv_others)) & rmask
                lr = lr + mr if lr + mr < hr else hr
                kr = rh.bit_count()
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
        tab = full[s]
        while True:
            dt, mr, kr_ = next_obs()
            yield Timeout(env, dt)
            n_obs += 1
            mp, kp_, code = next_puck()
            if mp:
                n_pucks += mp
                ph = ((ph << kp_) | code) & pmask
                kp = ph.bit_count()
            if mr:
                n_robots += mr
                if kr_ == 1:
                    rh = ((rh << 1) | (next_u() < (red - s) * inv_others)) & rmask
                else:
                    rh = ((rh << kr_) | robot_code(kr_, (red - s) * inv_others)) & rmask
                kr = rh.bit_count()
            p = tab[kr][kp]
            if p and next_u() < p:
                if s:
                    s = 0
                    red -= 1
                else:
                    s = 1
                    red += 1
                tab = full[s]
                w = int(env.now // sw)
                if w < w_count:
                    sw_counts[w] += 1

    def schedule():
        nonlocal next_puck
        for t, f in zip(starts[1:], fracs[1:], strict=False):
            if t >= duration:
                break
            yield Timeout(env, t - env.now)
            next_puck = puck_stream(float(f[0])).__next__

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

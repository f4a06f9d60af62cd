"""Invariants of the embodied model under random small scenarios (issue 12, item 5).

Hypothesis draws scenarios (2-30 robots, 5-80 pucks, arenas from roomy to crowded, random
valid schedules of puck-share changes, failures, additions and puck counts, 100-300 s, 1-3 runs
of one or two history pairs, either driver) and a SimPy process (``simulate_batch(...,
processes=[...])``) inspects the world every 10 s. Events fall at odd multiples of 5 s and the
checks at multiples of 10 s, so a check never coincides with an event (which one acts first
at a shared instant is not specified). What must hold:

- every robot in the arena (active or stopped) is inside the wall: distance from the centre
  <= R - r_robot + ``tol_wall``;
- no two robots in the arena overlap: centre distance >= 2 r_robot - ``tol_pair``;
- the pucks of each type number ``target_counts(pucks in force, shares in force)``
  (:func:`lmms.schedule.shares_in_force`, :func:`lmms.schedule.target_counts`);
- no history holds more than its length, and its running counts match its entries;
- robot and puck shares of the Result, and the switching probability each robot's histories
  give (:func:`lmms.rule.switch_probability_counts`), lie in [0, 1];
- the active robots number within :func:`lmms.scenario.swarm_bounds` (exactly, where the
  bounds meet), and the robots in the arena no more than its slot bound.

Tolerances come from the kernels' 32-bit floats (unit roundoff u = 2**-24): positions are
f32 (rounding a coordinate of magnitude <= R moves it by <= u R), and the wall and contact
tests compare f32 squared distances (a relative error of a few u). Bounding every rounding
by ``8 u`` of the lengths involved gives ``tol_wall = 8 u R`` and
``tol_pair = 16 u (R + 2 r_robot)`` (about 1e-5 m at the paper's 10-m radius): orders of
magnitude below a tick's step (0.03 m), so a real overlap cannot hide in them.
"""

from __future__ import annotations

import math
import os

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lmms.kernels.status import ACTIVE, GONE
from lmms.rule import switch_probability_counts
from lmms.runner import simulate_batch
from lmms.scenario import (
    AddRobots,
    FailRobots,
    ProportionChange,
    Scenario,
    ScenarioError,
    SetPuckCount,
    swarm_bounds,
    validate,
)
from lmms.schedule import shares_in_force, target_counts

U = 2.0**-24  # unit roundoff of float32
SHARES = (0.0, 0.2, 0.3, 0.5, 0.8, 1.0)
#: Floor area a robot (0.3 m) and a puck (0.08 m) take in validation's fit rule (m^2, with
#: the 5-cm clearance); at most half the floor may be taken.
ROBOT_FOOTPRINT = math.pi * (0.15 + 0.05) ** 2
PUCK_FOOTPRINT = math.pi * (0.04 + 0.05) ** 2


def fits(n: int, footprint: float, area: float) -> bool:
    """Validation's rule: ``n`` bodies take at most half the floor."""
    return n * footprint <= 0.5 * area


@st.composite
def scenarios(draw, driver: str) -> tuple[Scenario, list[tuple[int, int]]]:
    """A random valid small scenario for ``driver`` and its (puck, robot) history pairs."""
    sc = Scenario.paper()
    n = draw(st.integers(2, 30))
    p = draw(st.integers(5, 80))
    # from crowded (a robot per 0.3 m^2 of floor: near validation's limit) to roomy
    per_robot = math.exp(draw(st.floats(math.log(0.3), math.log(15.0))))
    area = max(n * per_robot, 4.0)
    sc.robots.count, sc.pucks.count, sc.arena.area = n, p, area
    r = sc.arena.radius
    sc.pucks.wall_clearance = min(1.3, draw(st.sampled_from([0.0, 0.2, 0.45])) * r)
    # pucks fit on the floor inside their wall clearance (validation's rule)
    most = int(0.5 * math.pi * (r - max(0.04, sc.pucks.wall_clearance)) ** 2 / PUCK_FOOTPRINT)
    sc.pucks.count = p = min(p, most)
    f = draw(st.sampled_from(SHARES))
    sc.robots.initial_fractions = [f, 1.0 - f]
    g = draw(st.sampled_from(SHARES[1:-1]))
    sc.tasks.initial_puck_fractions = [g, 1.0 - g]
    sc.run.duration = float(draw(st.sampled_from([100, 150, 200, 250, 300])))
    sc.run.runs = draw(st.integers(1, 3))
    sc.run.seed = draw(st.integers(0, 2**32 - 1))
    sc.run.driver = driver
    sc.run.threads = 2  # the suite's (conftest): another count restarts Taichi's program
    slots = st.sampled_from([t + 5.0 for t in range(0, int(sc.run.duration) - 5, 10)])
    times = sorted(draw(st.sets(slots, max_size=4)))
    events = []
    for t in times:
        sc.schedule.events = events
        lo, hi, used = swarm_bounds(sc)[-1]
        kind = draw(st.sampled_from(["shares", "fail", "add", "pucks"]))
        task = draw(st.sampled_from([None, "red", "green"]))
        if kind == "shares":
            x = draw(st.sampled_from(SHARES[1:-1]))
            events.append(ProportionChange(t, [x, 1.0 - x]))
        elif kind == "fail" and lo >= 1:
            mode = draw(st.sampled_from(["stop", "remove"]))
            if draw(st.booleans()):
                frac = draw(st.sampled_from([0.1, 0.25, 0.5, 1.0]))
                events.append(FailRobots(t, fraction=frac, task=task, mode=mode))
            else:
                events.append(FailRobots(t, count=draw(st.integers(1, lo)), task=task,
                                         mode=mode))
        elif kind == "add" and fits(used + 1, ROBOT_FOOTPRINT, area):
            room = int(0.5 * area / ROBOT_FOOTPRINT) - used
            events.append(AddRobots(t, draw(st.integers(1, max(1, min(5, room)))),
                                    task or "random"))
        elif kind == "pucks":
            events.append(SetPuckCount(t, draw(st.integers(min(5, most), min(80, most)))))
    sc.schedule.events = events
    pairs = draw(st.lists(st.tuples(st.integers(1, 40), st.integers(1, 40)), min_size=1,
                          max_size=2, unique=True))
    sc.controller.puck_history, sc.controller.robot_history = pairs[0]
    return validate(sc), pairs


class Inspector:
    """A SimPy process body that checks the world every ``every`` seconds, and what it saw."""

    def __init__(self, sc: Scenario, pairs: list[tuple[int, int]], every: float = 10.0):
        self.sc, self.every, self.checks = sc, every, 0
        self.hp = np.repeat([h for h, _ in pairs], sc.run.runs)
        self.hr = np.repeat([h for _, h in pairs], sc.run.runs)
        self.shares = shares_in_force(sc)
        self.bounds = swarm_bounds(sc)
        r, rr = sc.arena.radius, sc.robots.diameter / 2
        self.wall = r - rr + 8 * U * r
        self.contact = 2 * rr - 16 * U * (r + 2 * rr)

    def __call__(self, tl):
        while True:
            yield tl.env.timeout(self.every)
            self.check(tl.world, tl.env.now, tl.tick)

    def expected(self, t: float) -> tuple[np.ndarray, tuple[int, int, int]]:
        """Puck counts per type and swarm bounds in force at time ``t`` (no event at t)."""
        done = [ev for ev in self.sc.schedule.events if ev.time < t]
        pucks = self.sc.pucks.count
        for ev in done:
            if isinstance(ev, SetPuckCount):
                pucks = ev.count
        k = len(done)
        return target_counts(pucks, self.shares[k]), self.bounds[k]

    def check(self, world, t: float, tick: int) -> None:
        sc = self.sc
        assert tick == round(t / sc.run.dt)
        st_, h = world.state(), world.histories()
        counts, (lo, hi, slots) = self.expected(t)
        K = sc.n_tasks
        for e in range(world.E):
            status = st_["alive"][e]
            present = status != GONE
            x = st_["rx"][e, present].astype(np.float64)
            y = st_["ry"][e, present].astype(np.float64)
            # inside the wall
            assert np.all(np.hypot(x, y) <= self.wall), (t, e, np.hypot(x, y).max())
            # no overlap
            d = np.hypot(x[:, None] - x[None, :], y[:, None] - y[None, :])
            d[np.diag_indices_from(d)] = np.inf
            assert d.min(initial=np.inf) >= self.contact, (t, e, d.min())
            # alive counts within the schedule's bounds
            active = int(np.sum(status == ACTIVE))
            assert lo <= active <= hi and int(present.sum()) <= slots, (t, e, active)
            assert np.all(st_["task"][e, present] >= 0) and np.all(st_["task"][e] < K)
            # puck counts per type as the schedule sets them
            types = st_["ptype"][e]
            assert np.all(types >= -1) and np.all(types < K)
            have = np.bincount(types[types >= 0], minlength=K)
            assert np.array_equal(have, counts), (t, e, have, counts)
            # histories within capacity, counts matching the entries
            for buf, length, cnt, cap in (("ph_buf", "ph_len", "ph_cnt", self.hp[e]),
                                          ("rh_buf", "rh_len", "rh_cnt", self.hr[e])):
                n = h[length][e]
                assert np.all((n >= 0) & (n <= cap)), (t, e, length, n.max(), cap)
                for i in np.flatnonzero(n):
                    entries = h[buf][e, i, :n[i]].astype(np.int64)
                    assert np.array_equal(np.bincount(entries, minlength=K), h[cnt][e, i])
                assert np.all(h[cnt][e].sum(-1) == n)
            # switching probabilities from the histories in [0, 1]
            task = np.clip(st_["task"][e], 0, K - 1)
            own_r = np.take_along_axis(h["rh_cnt"][e], task[:, None], 1)[:, 0]
            own_p = np.take_along_axis(h["ph_cnt"][e], task[:, None], 1)[:, 0]
            prob = switch_probability_counts(own_r, h["rh_len"][e], own_p, h["ph_len"][e])
            assert np.all((prob >= 0) & (prob <= 1))
        self.checks += 1


def check_scenario(sc: Scenario, pairs: list[tuple[int, int]]) -> None:
    """Simulate ``sc`` for ``pairs`` with the :class:`Inspector` watching; then check the
    Result's shares and sampled alive counts."""
    spy = Inspector(sc, pairs)
    results = simulate_batch(sc, pairs, progress=False, processes=[spy])
    # every 10 s up to the end (the check at the very end may come after the last tick)
    assert spy.checks >= int(sc.run.duration // spy.every) - 1
    for res in results:
        for a in (res.robot_fraction, res.puck_fraction):
            assert np.all((a >= 0) & (a <= 1))
        sums = res.robot_fraction.sum(-1)
        assert np.allclose(sums[res.alive > 0], 1.0)
        # alive robots at every sample (multiples of 10 s: never an event time) in bounds
        for s, t in enumerate(res.times):
            _, (lo, hi, _) = spy.expected(t)
            assert np.all((res.alive[:, s] >= lo) & (res.alive[:, s] <= hi)), (t, lo, hi)


def most_accepted(sc: Scenario, section: str) -> int:
    """The largest ``<section>.count`` validation accepts for ``sc`` (bisection)."""
    lo, hi = 1, 10**6
    while hi - lo > 1:
        mid = (lo + hi) // 2
        getattr(sc, section).count = mid
        try:
            validate(sc)
            lo = mid
        except ScenarioError:
            hi = mid
    return lo


@settings(max_examples=40, deadline=None, derandomize=True, database=None)
@given(st.floats(4.0, 200.0), st.sampled_from([0.3, 0.8, 1.0]),
       st.sampled_from([0.3, 0.8, 1.0]), st.sampled_from([0.0, 0.25, 0.49]),
       st.integers(0, 2**32 - 1))
def test_what_validation_accepts_can_be_placed(area, robots, pucks, clearance, seed):
    """Regression (pucks were checked against the whole floor, not the disc inside their wall
    clearance, so a valid scenario could fail at reset with "could not place"): scenarios at
    and below validation's limits (robots and pucks: 30, 80 or 100 % of the most it accepts)
    place their robots and pucks as :meth:`World.reset` does."""
    from lmms.kernels import placement

    sc = Scenario.paper()
    sc.arena.area = area
    r = sc.arena.radius
    sc.pucks.wall_clearance = clearance * r
    sc.pucks.count = 1
    sc.robots.count = max(1, int(robots * most_accepted(sc, "robots")))
    sc.pucks.count = max(1, int(pucks * most_accepted(sc, "pucks")))
    validate(sc)
    rr, pr = sc.robots.diameter / 2, sc.pucks.diameter / 2
    g = placement.placement_rng(seed, 0, placement.ROBOTS)
    x, y = placement.place_discs(g, sc.robots.count, r - rr, rr)
    gp = placement.placement_rng(seed, 0, placement.PUCKS)
    qx, _ = placement.place_free(gp, sc.pucks.count, r - max(pr, sc.pucks.wall_clearance), x, y,
                                 rr + pr, 2 * pr)
    assert len(x) == sc.robots.count and len(qx) == sc.pucks.count


#: Each example builds and compiles a world of its own (a few seconds: the scenario's numbers
#: are compile-time constants of the kernels), so there are few; one test per driver lets
#: ``pytest -n 2`` run them side by side. ``LMMS_INVARIANT_EXAMPLES=200`` hunts longer.
INVARIANTS = settings(max_examples=int(os.environ.get("LMMS_INVARIANT_EXAMPLES", "5")),
                      deadline=None, derandomize=True, database=None,
                      suppress_health_check=[HealthCheck.too_slow,
                                             HealthCheck.function_scoped_fixture])


@INVARIANTS
@given(scenarios("env"))
def test_env_driver_keeps_the_invariants(ti_runtime, drawn):
    check_scenario(*drawn)


@INVARIANTS
@given(scenarios("robot"))
def test_robot_driver_keeps_the_invariants(ti_runtime, drawn):
    check_scenario(*drawn)

"""Schedule events and noisy sensing at the two well-mixed levels (lmms.models.des, .ode).

- results of scenarios whose events are all ``puck_fractions`` and whose sensors are the
  defaults are pinned to the values of the code before swarm events and noise existed;
- the DES and the ODE accept the same events, and their alive counts follow the schedule
  (DES: the integers of the embodied rule, :meth:`FailRobots.how_many`; ODE: the expected
  count);
- a failure restricted to one task takes robots of that task only; added robots start with
  empty histories (DES: the robot processes' state; ODE: the mass of the new cohort);
- the observation model is rescaled by density after swarm events, and detection and
  misclassification act as the theory says (statistical; tolerances from the standard error,
  fixed seeds).
"""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest
import simpy

from lmms.models import des, ode
from lmms.models.common import (
    ObservationModel,
    density_scaled,
    event_apply_time,
    observed_share,
)
from lmms.models.ode.chain import SlotChain
from lmms.models.ode.events import apply_event
from lmms.scenario import (
    AddRobots,
    FailRobots,
    ModelConfig,
    ProportionChange,
    Scenario,
    ScenarioError,
    SetPuckCount,
    validate,
)
from lmms.studies import calibrate as cal_


def _short(history: int, duration: float, runs: int = 3, seed: int = 5) -> Scenario:
    sc = Scenario.paper(history)
    sc.run.duration = duration
    sc.run.runs = runs
    sc.run.seed = seed
    sc.schedule.events = [ProportionChange(duration / 3, [0.8, 0.2]),
                          ProportionChange(2 * duration / 3, [0.5, 0.5])]
    return sc


def _digest(res, fmt: str) -> str:
    """sha256 of a Result's arrays, each number written with ``fmt``."""
    h = hashlib.sha256()
    for a in (res.times, res.robot_fraction, res.puck_fraction, res.alive, res.switches,
              res.observations, res.pucks_seen, res.robots_seen):
        h.update(" ".join(repr(float(x)) if fmt == "r" else format(float(x), fmt)
                          for x in np.asarray(a).ravel()).encode())
        h.update(str(np.asarray(a).dtype.kind).encode())
    return h.hexdigest()


# --------------------------------------------------------------------------------------------
# pins: puck_fractions-only schedules and default sensors give today's numbers


def _des_periodic() -> Scenario:
    """Periodic observations (CV 0, every 5 s): observations fall exactly on the event
    times, so the order of events at one instant matters."""
    sc = _short(30, 2000.0, runs=2, seed=11)
    sc.model = ModelConfig(interval_mean=5.0, interval_cv=0.0, pucks_mean=1.5, robots_mean=0.6)
    return sc


#: Computed with the code before swarm events and noisy sensing (commit 0683ca5): the DES
#: exactly (every float's repr), the rate equation to 10 significant digits (checked exact on
#: the dev machine); the mean-field chain in :data:`ODE_PINS`.
PINS = {
    "des_h10": (lambda: des.simulate_des(_short(10, 3000.0)), "r",
                "a0c81fe9034ff3d8af5b9b0817da84c6a521ec8aa72538e9010e1b520d61e4fd"),
    "des_periodic_h30": (lambda: des.simulate_des(_des_periodic()), "r",
                         "2804a4a3d226f9fd1d9aed28c007544c9866cf4e8c0170a46d2e8906c6fa57dc"),
    "ode_rate_h10": (lambda: ode.simulate_ode(_short(10, 3000.0), method="rate"), ".10g",
                     "1e38b3da6a4238e54b741576652b970158ca9c11cd1db50494165e5fb40926ac"),
}


#: The mean-field chain (slot closure) with a fixed total of the others and with the
#: linear-noise spread (at H = 50, plain model, that estimate is above binomial, 1.16, and the
#: chain keeps the fixed total), computed with the code before swarm events and noisy
#: sensing: the red share at the end of each phase and the expected switches. Known answers
#: rather than digests since the chain was rebuilt for speed (its sums run in another order:
#: the last digits move) and may fast-forward a settled phase (within 1e-4 of stepping).
ODE_PINS = {
    "ode_slots_h10": (10, 6000.0, "fixed", (0.3576758, 0.7369252, 0.5000588), 413.46042),
    "ode_slots_h50": (50, 3000.0, "fixed", (0.3243912, 0.7694594, 0.4811393), 85.37121),
    "ode_lna_h10": (10, 6000.0, None, (0.3570933, 0.7388398, 0.5000677), 438.13581),
    "ode_lna_h50": (50, 3000.0, None, (0.3243912, 0.7694594, 0.4811393), 85.37121),
}


@pytest.mark.parametrize("name", sorted(PINS))
def test_puck_fraction_schedules_give_todays_results(name: str) -> None:
    make, fmt, want = PINS[name]
    assert _digest(make(), fmt) == want


@pytest.mark.parametrize("name", sorted(ODE_PINS))
def test_puck_fraction_schedules_give_todays_ode_results(name: str) -> None:
    h, duration, coupling, reds, switches = ODE_PINS[name]
    r = ode.simulate_ode(_short(h, duration), coupling=coupling)
    ends = [duration / 3, 2 * duration / 3, duration]
    got = np.interp(ends, r.times, r.robot_fraction[0, :, 0])
    np.testing.assert_allclose(got, reds, atol=1e-4)
    assert float(r.switches.sum()) == pytest.approx(switches, rel=1e-4)


def test_default_sensors_are_the_perfect_ones() -> None:
    """The noise fields at their defaults change nothing (same numbers as leaving them out),
    and other values are checked."""
    sc = _short(10, 1500.0, runs=2)
    ref = des.simulate_des(sc)
    sc.sensors.camera_detect_probability = 1.0
    sc.sensors.camera_misclassify_probability = 0.0
    assert _digest(des.simulate_des(sc), "r") == _digest(ref, "r")
    assert _digest(ode.simulate_ode(sc), "r") == _digest(ode.simulate_ode(_short(10, 1500.0)),
                                                         "r")
    for name, bad in (("camera_detect_probability", 1.5),
                      ("camera_misclassify_probability", -0.1)):
        bad_sc = _short(10, 1500.0)
        setattr(bad_sc.sensors, name, bad)
        with pytest.raises(ScenarioError, match=f"sensors.{name} must be in"):
            validate(bad_sc)


# --------------------------------------------------------------------------------------------
# the same events at both levels; alive counts


def _swarm(duration: float = 6000.0, n: int = 20) -> Scenario:
    """Every kind of event: a puck-share change, failures of all and of one task, by fraction
    and by count, additions on a named and on random tasks, a new puck count."""
    sc = Scenario.paper(10)
    sc.robots.count = n
    sc.run.duration = duration
    sc.schedule.events = [
        FailRobots(1000.0, fraction=0.25),                 # 20 -> 15
        ProportionChange(1500.0, [0.6, 0.4]),
        FailRobots(2000.0, count=3, task="red", mode="remove"),
        AddRobots(2500.0, 6, task="green"),
        SetPuckCount(3000.0, 20),
        FailRobots(3503.0, fraction=0.5, task="green"),    # not on a tick of a sample
        AddRobots(4000.0, 5),
        FailRobots(5000.0, fraction=0.5),
    ]
    return validate(sc)


def _embodied_alive_rule(sc: Scenario, alive_before: np.ndarray, eligible: np.ndarray,
                         ev) -> np.ndarray:
    if isinstance(ev, FailRobots):
        return alive_before - np.array([ev.how_many(int(e)) for e in eligible])
    if isinstance(ev, AddRobots):
        return alive_before + ev.count
    return alive_before


def test_des_alive_follows_the_embodied_rule() -> None:
    """Sample by sample: the alive count changes only at the first sample after an event's
    tick, by ``how_many`` of the robots eligible then (all alive, or those on the task, read
    from the sample at the event's tick: no robot switches between it and the event)."""
    sc = _swarm()
    r = des.simulate_des(sc, runs=4, seed=3)
    assert r.alive.dtype.kind == "i"
    times = r.times
    expect = np.full(r.runs, sc.robots.count)
    j_prev = 0
    for ev in sc.schedule.events:
        t_apply = event_apply_time(sc, ev.time)
        j = int(np.searchsorted(times, t_apply, side="right"))     # first sample after it
        assert (r.alive[:, j_prev:j] == expect[:, None]).all(), ev
        alive = r.alive[:, j - 1]
        if isinstance(ev, FailRobots) and ev.task is not None:
            k = sc.tasks.names.index(ev.task)
            # the sample just before: at the event's tick when it falls on one, else the
            # last sample before it (robots may switch in between: then only bounds hold)
            on_red = np.rint(r.robot_fraction[:, j - 1, k] * alive).astype(int)
            if times[j - 1] == t_apply:
                expect = _embodied_alive_rule(sc, alive, on_red, ev)
            else:
                lost = alive - r.alive[:, j]
                assert ((lost >= 0) & (lost <= alive)).all()
                expect = r.alive[:, j]
        else:
            expect = _embodied_alive_rule(sc, alive, alive, ev)
        assert (r.alive[:, j] == expect).all(), (ev, r.alive[:, j], expect)
        j_prev = j
    assert (r.alive[:, j_prev:] == expect[:, None]).all()
    # shares are over the alive robots
    np.testing.assert_allclose(r.robot_fraction.sum(axis=2), 1.0)


def test_ode_alive_is_the_expected_count() -> None:
    """ODE: a failure of a fraction of all robots takes ``how_many(alive)`` (the count is
    certain until a task-restricted failure); of one task with fraction 1, the expected mass
    on that task; additions add their count. Same events, same sample grid as the DES."""
    sc = validate(Scenario.paper(10))
    sc.run.duration = 4000.0
    sc.schedule.events = [FailRobots(1000.0, fraction=0.3), AddRobots(2000.0, 4),
                          FailRobots(3000.0, fraction=1.0, task="red")]
    validate(sc)
    r = ode.simulate_ode(sc)
    t = r.times
    j1, j2, j3 = (int(np.searchsorted(t, x, side="right")) for x in (1000.0, 2000.0, 3000.0))
    a = r.alive[0]
    assert (a[:j1] == 20).all() and (a[j1:j2] == 14).all() and (a[j2:j3] == 18).all()
    red_before = r.robot_fraction[0, j3 - 1, 0]
    # no step between the last sample (at the event) and the event: the red mass is gone
    assert a[j3] == pytest.approx(18 * (1.0 - red_before), rel=1e-9)
    assert (a[j3:] == a[j3]).all()
    assert r.robot_fraction[0, j3, 0] < 0.05      # one observation since: a few switched
    # the DES on the same events: integer counts, equal where the schedule makes them certain
    d = des.simulate_des(sc, runs=3, seed=1)
    assert (d.alive[:, :j3] == a[:j3].astype(int)).all()


def test_both_levels_accept_every_event_and_agree() -> None:
    """The DES and the ODE run the same scenario with every kind of event; their mean red
    shares agree (RMS within the DES mean's noise plus the model's known few hundredths) and
    the ODE's expected alive count is the DES's mean within its standard error."""
    sc = _swarm()
    d = des.simulate_des(sc, runs=16, seed=8)
    o = ode.simulate_ode(sc)
    diff = d.robot_fraction[:, :, 0].mean(axis=0) - o.robot_fraction[0, :, 0]
    se = d.robot_fraction[:, :, 0].std(axis=0, ddof=1) / math.sqrt(d.runs)
    rms_noise = math.sqrt(float(np.mean(se**2)))
    assert math.sqrt(float(np.mean(diff**2))) < 0.04 + 2 * rms_noise
    a_se = d.alive.std(axis=0, ddof=1) / math.sqrt(d.runs)
    assert (np.abs(d.alive.mean(axis=0) - o.alive[0]) <= 4 * a_se + 0.05 + 1e-9).all()


def test_failure_of_a_task_takes_only_that_task() -> None:
    """Without robot sightings no robot ever switches (an empty robot history: the rule does
    not switch), so the red and green counts change only by events: a failure of red robots
    takes red ones only, additions land on their task, and the ODE's shares follow the same
    arithmetic."""
    sc = validate(Scenario.paper(10))
    sc.run.duration = 3000.0
    sc.model = ModelConfig(robots_mean=0.0)
    sc.schedule.events = [FailRobots(1000.0, count=4, task="red"),
                          AddRobots(1500.0, 5, task="green"),
                          FailRobots(2000.0, fraction=0.5, task="green")]
    validate(sc)
    d = des.simulate_des(sc, runs=3, seed=2)
    red = np.rint(d.robot_fraction[:, :, 0] * d.alive).astype(int)
    green = d.alive - red
    t = d.times
    j1, j2, j3 = (int(np.searchsorted(t, x, side="right")) for x in (1000.0, 1500.0, 2000.0))
    n_red0 = round(0.5 * 20)
    assert (red[:, :j1] == n_red0).all() and (green[:, :j1] == 10).all()
    assert (red[:, j1:] == n_red0 - 4).all()                      # only red ones failed
    assert (green[:, j1:j2] == 10).all() and (green[:, j2:j3] == 15).all()
    assert (green[:, j3:] == 15 - 8).all()                         # how_many(15) = 8
    # ODE: the expected numbers. The mean-field closure takes the robots on a task as
    # Binomial(alive, share): ``count = 4`` of the red ones takes E[min(4, X)] (a hair under
    # 4), half of the green ones E[round(X / 2)] (X around 15)
    o = ode.simulate_ode(sc)
    o_red = o.robot_fraction[0][:, 0] * o.alive[0]
    o_green = o.alive[0] - o_red
    lost = ode.expected_failures(sc.schedule.events[0], 20, 0.5)
    assert 3.99 < lost < 4.0
    np.testing.assert_allclose(o_red[j1:], 10 - lost, rtol=1e-9)   # red: only the event
    np.testing.assert_allclose(o_green[j1:j2], 10.0, rtol=1e-9)
    np.testing.assert_allclose(o_green[j2:j3], 15.0, rtol=1e-9)
    lost_g = ode.expected_failures(sc.schedule.events[2], float(o.alive[0][j3 - 1]),
                                   float(o_green[j3 - 1] / o.alive[0][j3 - 1]))
    np.testing.assert_allclose(o_green[j3:], 15.0 - lost_g, rtol=1e-9)
    np.testing.assert_allclose(o_red[j3:], 10 - lost, rtol=1e-9)


def test_des_added_robots_start_with_empty_histories() -> None:
    """The state of the robot processes just after an addition: the new robots' histories
    are empty (no entries, no red ones), the old robots' full."""
    sc = validate(Scenario.paper(10))
    sc.run.duration = 2000.0
    sc.schedule.events = [AddRobots(1000.0, 5, task="red")]
    validate(sc)
    om = ObservationModel.from_scenario(sc)
    env = simpy.Environment()
    rng = np.random.default_rng([1, 0])
    table = des._RuleTable(10, 10)
    swarm = des._Swarm(env, sc, om, rng, table, 40, seed=1, run=0)
    starts, fracs = des.schedule_phases(sc)
    env.process(swarm.schedule(starts, fracs, sc.run.duration))
    for i in range(20):
        swarm.start_robot(1 if i < 10 else 0)
    env.run(until=1000.001)   # just after the event: a first observation is seconds away
    assert swarm.alive == 25 and swarm.red == sum(swarm.task) and len(swarm.procs) == 25
    state = [p._generator.gi_frame.f_locals for p in swarm.procs]
    for loc in state[20:]:
        assert (loc["lp"], loc["lr"], loc["ph"], loc["rh"]) == (0, 0, 0, 0)
        assert loc["s"] == 1
    assert all(loc["lp"] == 10 for loc in state[:20])


def test_ode_added_robots_enter_in_the_empty_state() -> None:
    """ODE: an addition opens a cohort with all its mass at ``k_p = k_r = 0`` (empty
    histories) and its expected size; its histories then fill at the entry rates while the
    old cohort's stay full."""
    sc = validate(Scenario.paper(10))
    sc.run.duration = 2000.0
    ev = AddRobots(1000.0, 5)
    om = ObservationModel.from_scenario(sc)
    chain = SlotChain(sc, om)
    j0 = int(1000.0 / chain.tau)
    for j in range(1, j0 + 1):
        chain.step(j)
    red_before = float(chain.n_red[0])
    apply_event(chain, ev, j0)
    assert len(chain.cohorts) == 2 and chain.n == 25
    new = chain.cohorts[1]
    assert new.weight == 5 and (new.lo, new.hi) == (0, 1)
    np.testing.assert_allclose(new.w.ravel(), [0.5, 0.5])        # random task: 1/2 each
    assert float(chain.n_red[0]) == pytest.approx((20 * red_before + 5 * 0.5) / 25)
    assert (new.lp, new.lr) == (0, 0) and chain.cohorts[0].lp == 10
    chain.step(j0 + 1)
    assert new.lp == round(chain.mu_p) and new.lr == round(chain.mu_r)
    assert new.w.sum() == pytest.approx(1.0)


def test_expected_failures() -> None:
    f = ode.expected_failures
    assert f(FailRobots(1.0, fraction=0.5), 20, 0.3) == 10
    assert f(FailRobots(1.0, fraction=0.25), 10, 0.3) == 3      # 2.5 rounds half up
    assert f(FailRobots(1.0, fraction=1.0, task="red"), 20, 0.3) == pytest.approx(6.0)
    # count on a task: E[min(c, X)], X ~ Binomial(alive, share)
    k = np.arange(11)
    pmf = np.array([math.comb(10, i) * 0.3**i * 0.7 ** (10 - i) for i in k])
    assert f(FailRobots(1.0, count=2, task="red"), 10, 0.3) == pytest.approx(
        float(np.dot(pmf, np.minimum(k, 2))))
    # a non-integer expected count interpolates between its neighbours
    assert f(FailRobots(1.0, count=2), 10.25, 0.3) == pytest.approx(2.0)


def test_everyone_failing_leaves_zero_shares() -> None:
    sc = validate(Scenario.paper(10))
    sc.run.duration = 2000.0
    sc.schedule.events = [FailRobots(1000.0, fraction=1.0), AddRobots(1500.0, 3, task="red")]
    validate(sc)
    for r in (des.simulate_des(sc, runs=2, seed=1), ode.simulate_ode(sc)):
        j1, j2 = (int(np.searchsorted(r.times, x, side="right")) for x in (1000.0, 1500.0))
        assert (r.alive[:, j1:j2] == 0).all() and (r.robot_fraction[:, j1:j2] == 0).all()
        assert (r.alive[:, j2:] == 3).all()
        np.testing.assert_allclose(r.robot_fraction[:, j2:].sum(axis=2), 1.0)


def test_rate_method_refuses_swarm_events() -> None:
    sc = _swarm()
    with pytest.raises(ValueError, match=r"schedule.events\[0\] \(fail at t = 1000.0 s\)"):
        ode.simulate_ode(sc, method="rate")


# --------------------------------------------------------------------------------------------
# densities and noisy sensing


def test_density_scaling() -> None:
    sc = validate(Scenario.paper(10))
    om = ObservationModel.from_scenario(sc)
    assert density_scaled(om, sc, 20, 50) is om
    half = density_scaled(om, sc, 10, 25)
    assert half.pucks_mean == pytest.approx(om.pucks_mean / 2)
    assert half.robots_mean == pytest.approx(om.robots_mean * 9 / 19)    # others seen
    assert half.interval_mean == om.interval_mean
    assert density_scaled(om, sc, 1, 50).robots_mean == 0.0
    lone = validate(Scenario.paper(10))
    lone.robots.count = 1
    lone.schedule.events = []
    om1 = ObservationModel.from_scenario(lone)
    geo = ObservationModel.from_scenario(sc, use_model=False)
    assert density_scaled(om1, lone, 20, 50).robots_mean == pytest.approx(geo.robots_mean)


def test_des_sightings_follow_the_densities() -> None:
    """Total pucks and robots seen by the DES after a failure and a new puck count: the
    ODE's expected totals (the rescaled means times the expected observations), within 4
    standard errors (Poisson counts, observations per stretch ~ alive x time / interval)."""
    sc = validate(Scenario.paper(10))
    sc.run.duration = 3000.0
    sc.schedule.events = [FailRobots(1000.0, fraction=0.5), SetPuckCount(2000.0, 100)]
    validate(sc)
    d = des.simulate_des(sc, runs=4, seed=6)
    o = ode.simulate_ode(sc)
    for name in ("observations", "pucks_seen", "robots_seen"):
        got = getattr(d, name).astype(float)
        want = float(getattr(o, name)[0])
        se = math.sqrt(want / d.runs) * 1.5   # Poisson, inflated for the interval jitter
        assert abs(got.mean() - want) < 4 * se, (name, got.mean(), want)
    # the rescaling did something: pucks seen per observation went up after the puck event
    assert d.pucks_seen.sum() / d.observations.sum() > 1.2 * o.meta["observation_model"][
        "pucks_mean"]


def test_detection_thins_geometric_counts_not_calibrated_ones() -> None:
    sc = validate(Scenario.paper(10))
    geo = ObservationModel.from_scenario(sc)
    sc.sensors.camera_detect_probability = 0.4
    noisy = ObservationModel.from_scenario(sc)
    assert noisy.pucks_mean == pytest.approx(0.4 * geo.pucks_mean)
    assert noisy.robots_mean == pytest.approx(0.4 * geo.robots_mean)
    assert noisy.interval_mean == geo.interval_mean
    sc.model = ModelConfig(pucks_mean=2.0)
    part = ObservationModel.from_scenario(sc)
    assert part.pucks_mean == 2.0                                 # measured: as is
    assert part.robots_mean == pytest.approx(0.4 * geo.robots_mean)
    # in the DES: pucks seen per observation, Poisson(0.4 mu), within 4 SE
    sc.model = ModelConfig()
    sc.run.duration = 2000.0
    r = des.simulate_des(sc, runs=2, seed=4)
    obs = r.observations.sum()
    mu = noisy.pucks_mean
    assert abs(r.pucks_seen.sum() / obs - mu) < 4 * math.sqrt(mu / obs)


@pytest.mark.parametrize("which", ["pucks", "robots"])
def test_misclassification_turns_q_into_the_recorded_share(monkeypatch: pytest.MonkeyPatch,
                                                            which: str) -> None:
    """Every colour pushed into a history, counted: with misreporting probability m the red
    share recorded is q (1 - m) + (1 - q) m, within 4 binomial standard errors. Pucks: 30 %
    red throughout. Robots: no pucks seen, so no robot ever switches and the others' red
    share is fixed (6 of 20 red: 5/19 for a red robot, 6/19 for a green one; 0.3 on average
    over the observations, all robots observing alike)."""
    m = 0.2
    sc = validate(Scenario.paper(10))
    sc.run.duration = 2000.0
    sc.schedule.events = []
    sc.tasks.initial_puck_fractions = [0.3, 0.7]
    sc.robots.initial_fractions = [0.3, 0.7]
    sc.sensors.camera_misclassify_probability = m
    sc.model = (ModelConfig(robots_mean=0.0, pucks_mean=2.0) if which == "pucks" else
                ModelConfig(pucks_mean=0.0, robots_mean=2.0))
    counts = [0, 0]
    real = des.push_bits

    def counting(hist: int, length: int, h: int, n: int, code: int) -> tuple[int, int]:
        k = min(n, h)
        counts[0] += k
        counts[1] += (code & ((1 << k) - 1)).bit_count()
        return real(hist, length, h, n, code)

    monkeypatch.setattr(des, "push_bits", counting)
    des.simulate_des(sc, runs=2, seed=9)
    q = 0.3
    p = observed_share(q, m)
    assert p == pytest.approx(q * (1 - m) + (1 - q) * m)
    share = counts[1] / counts[0]
    assert abs(share - p) < 4 * math.sqrt(p * (1 - p) / counts[0]), (share, p)
    assert abs(share - q) > 0.05          # and the effect is there


@pytest.mark.slow
def test_misclassification_moves_the_fixed_point_as_the_mean_field_says() -> None:
    """H = 1 (the mean-field model is exact up to O(1/N)): with colours misreported w.p. 0.15
    the DES's steady red share is the ODE's within 4 SE (+0.002), and it has moved toward an
    even split from the noise-free one."""
    sc = Scenario.paper(1)
    om = ObservationModel.from_scenario(sc)
    sc.robots.count = 300
    sc.schedule.events = []
    sc.tasks.initial_puck_fractions = [0.3, 0.7]
    sc.run.duration = 3000.0
    clean = ode.simulate_ode(sc, obs_model=om).robot_fraction[0, -1, 0]
    sc.sensors.camera_misclassify_probability = 0.15
    r = des.simulate_des(sc, runs=4, seed=12, obs_model=om)
    half = r.times >= r.times[-1] / 2
    share = r.robot_fraction[:, half, 0].mean(axis=1)
    se = share.std(ddof=1) / math.sqrt(len(share))
    fixed = ode.simulate_ode(sc, obs_model=om).robot_fraction[0, -1, 0]
    assert abs(share.mean() - fixed) < 4 * se + 0.002
    assert abs(fixed - 0.5) < abs(clean - 0.5) - 0.01


# --------------------------------------------------------------------------------------------
# calibration measures the initial swarm


def test_calibration_drops_swarm_events() -> None:
    sc = validate(Scenario.paper(10))
    sc.run.duration = 6000.0
    sc.schedule.events = [ProportionChange(500.0, [0.6, 0.4]), FailRobots(800.0, fraction=0.5),
                          AddRobots(900.0, 3), SetPuckCount(1000.0, 30),
                          ProportionChange(3000.0, [0.5, 0.5])]
    validate(sc)
    cal = cal_.calibration_scenario(sc, 2, 2000.0, 1)
    assert [type(e) for e in cal.schedule.events] == [ProportionChange]
    assert cal.schedule.events[0].time == 500.0



# -- odometry noise in the geometric observation interval ------------------------------------


def test_odometry_factors_match_a_monte_carlo_of_the_kernels_draw():
    from lmms.models.common import odometry_factors

    s = 0.3
    z = np.random.default_rng(12).uniform(-np.sqrt(3), np.sqrt(3), 400_000)
    f = 1.0 / (1.0 + s * z)
    m1, m2 = odometry_factors(s)
    se1 = f.std() / np.sqrt(f.size)
    se2 = (f * f).std() / np.sqrt(f.size)
    assert abs(f.mean() - m1) < 5 * se1
    assert abs((f * f).mean() - m2) < 5 * se2
    assert odometry_factors(0.0) == (1.0, 1.0)


def test_geometric_interval_follows_odometry_noise_and_calibration_wins():
    from lmms.models.common import DEFAULT_INTERVAL_CV, ObservationModel, odometry_factors

    sc = Scenario.paper(10)
    base = ObservationModel.from_scenario(sc)
    sc.sensors.odometry_noise = 0.3
    noisy = ObservationModel.from_scenario(sc)
    m1, m2 = odometry_factors(0.3)
    assert noisy.interval_mean == pytest.approx(base.interval_mean * m1, rel=1e-12)
    cv2 = (1 + DEFAULT_INTERVAL_CV ** 2) * m2 / m1 ** 2 - 1
    assert noisy.interval_cv == pytest.approx(np.sqrt(cv2), rel=1e-12)
    assert noisy.interval_cv > base.interval_cv
    sc.model.interval_mean, sc.model.interval_cv = 8.0, 0.35  # measured with the noise
    cal = ObservationModel.from_scenario(sc)
    assert (cal.interval_mean, cal.interval_cv) == (8.0, 0.35)

"""Stochastic model (lmms.models.des): determinism, shapes, observation statistics, the
bit-packed ring buffers, the rule's use, and agreement with the mean-field fixed point."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import lmms.rule
from lmms.models import des, ode
from lmms.models.common import ObservationModel
from lmms.scenario import ProportionChange, Scenario


def _short(history: int = 10, duration: float = 3000.0, robots: int = 20) -> Scenario:
    sc = Scenario.paper(history)
    sc.robots.count = robots
    sc.run.duration = duration
    sc.schedule.events = [ProportionChange(1000.0, [0.8, 0.2]),
                          ProportionChange(2000.0, [0.5, 0.5])]
    return sc


def _arrays(r) -> list[np.ndarray]:
    return [r.times, r.robot_fraction, r.puck_fraction, r.alive, r.collected, r.window_starts,
            r.switches, r.observations, r.pucks_seen, r.robots_seen]


def test_same_seed_same_result_other_seed_other_result() -> None:
    sc = _short()
    a = des.simulate_des(sc, runs=2, seed=5)
    b = des.simulate_des(sc, runs=2, seed=5)
    for x, y in zip(_arrays(a), _arrays(b), strict=True):
        np.testing.assert_array_equal(x, y)
    c = des.simulate_des(sc, runs=2, seed=6)
    assert not np.array_equal(a.robot_fraction, c.robot_fraction)
    assert not np.array_equal(a.switches, c.switches)
    # runs of one call differ from each other, and run r does not depend on how many runs
    assert not np.array_equal(a.robot_fraction[0], a.robot_fraction[1])
    d = des.simulate_des(sc, runs=1, seed=5)
    np.testing.assert_array_equal(d.robot_fraction[0], a.robot_fraction[0])


def test_shapes_and_invariants() -> None:
    sc = _short()
    r = des.simulate_des(sc, runs=3, seed=1)
    s = len(r.times)
    assert r.times[0] == 0 and r.times[-1] == sc.run.duration and s == 301
    np.testing.assert_allclose(np.diff(r.times), sc.run.sample_interval)
    assert r.robot_fraction.shape == r.puck_fraction.shape == r.collected.shape == (3, s, 2)
    assert r.alive.shape == (3, s) and np.all(r.alive == 20)
    assert not r.collected.any()
    assert r.window_starts.shape == (60,) and r.window_starts[-1] == 2950.0
    assert r.switches.shape == (3, 60) and r.switches.dtype.kind == "i"
    assert r.observations.shape == r.pucks_seen.shape == r.robots_seen.shape == (3,)
    np.testing.assert_allclose(r.robot_fraction.sum(axis=2), 1.0)
    # shares are multiples of 1/N; the start is round(0.5 N) on red
    np.testing.assert_allclose((r.robot_fraction[..., 0] * 20) % 1, 0, atol=1e-9)
    assert np.all(r.robot_fraction[:, 0, 0] == 0.5)
    assert np.all(r.puck_fraction[:, 99, 0] == 0.3) and np.all(r.puck_fraction[:, 100, 0] == 0.8)
    assert np.all(r.puck_fraction[:, 300, 0] == 0.5)
    # switches change the red count by one each: a window's net change is bounded by its count
    # and has its parity (exact, no tolerance: the windows [50 w, 50 w + 50) start and end on
    # samples, and the gamma-distributed observation times never coincide with a sample's)
    red = np.rint(r.robot_fraction[..., 0] * 20).astype(int)
    per = int(sc.run.switch_window / sc.run.sample_interval)
    net = red[:, per::per] - red[:, :-1:per]              # window w: samples per w .. per (w + 1)
    assert net.shape == r.switches.shape
    assert np.all(np.abs(net) <= r.switches)
    assert np.all((r.switches - net) % 2 == 0)
    assert np.count_nonzero(net) > 50 and r.switches.sum() > np.abs(net).sum()   # not vacuous
    assert r.meta["level"] == "des" and r.meta["seed"] == 1 and r.meta["wall_seconds"] > 0


def test_observation_statistics_match_the_model() -> None:
    sc = _short(duration=5000.0)
    om = ObservationModel(interval_mean=5.0, interval_cv=0.3, pucks_mean=1.5, robots_mean=0.7)
    r = des.simulate_des(sc, runs=2, seed=2, obs_model=om)
    n_obs = r.observations.sum()
    # a renewal process: about N * T / mean observations (minus < 1 per robot at the end)
    expect = 2 * 20 * sc.run.duration / om.interval_mean
    assert abs(n_obs - expect) < 5 * np.sqrt(expect * om.interval_cv**2) + 2 * 20
    # Poisson counts: mean within 5 standard errors
    for seen, mu in ((r.pucks_seen.sum(), om.pucks_mean), (r.robots_seen.sum(), om.robots_mean)):
        assert abs(seen / n_obs - mu) < 5 * np.sqrt(mu / n_obs)
    # the overrides replace the means
    r2 = des.simulate_des(sc, runs=1, seed=2, obs_model=om, pucks_per_obs=3.0, robots_per_obs=0.0)
    assert r2.robots_seen[0] == 0 and r2.switches.sum() == 0
    assert abs(r2.pucks_seen[0] / r2.observations[0] - 3.0) < 5 * np.sqrt(3.0 / r2.observations[0])


def test_default_observation_model_is_near_the_paper() -> None:
    om = ObservationModel.from_scenario(Scenario.paper())
    assert om.interval_mean == pytest.approx(2.0 / 0.3)
    assert 1.4 < om.pucks_mean < 1.8 and 0.5 < om.robots_mean < 0.7     # paper: "2 in all"
    with pytest.raises(ValueError, match="interval_mean"):
        ObservationModel(interval_mean=0.0, interval_cv=0.2, pucks_mean=1, robots_mean=1)


def test_the_rule_comes_from_lmms_rule(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(lmms.rule, "switch_probability",
                        lambda r, p: np.zeros(np.broadcast(np.asarray(r), np.asarray(p)).shape))
    r = des.simulate_des(_short(), runs=2, seed=3)
    assert r.switches.sum() == 0
    assert np.all(r.robot_fraction[..., 0] == 0.5)


def test_a_lone_robot_sees_no_robots_and_never_switches() -> None:
    r = des.simulate_des(_short(robots=1), runs=1, seed=0)
    assert r.robots_seen[0] == 0 and r.switches.sum() == 0 and r.observations[0] > 0


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="runs"):
        des.simulate_des(_short(), runs=0)
    with pytest.raises(ValueError, match="seed"):
        des.simulate_des(_short(), runs=1, seed=-1)
    sc = _short()
    sc.controller.puck_history = 0
    with pytest.raises(ValueError, match="puck_history"):
        des.simulate_des(sc, runs=1)


# --------------------------------------------------------------------------------------------
# ring buffers


@settings(max_examples=200, deadline=None)
@given(h=st.integers(1, 80),
       pushes=st.lists(st.lists(st.integers(0, 1), max_size=90), max_size=30))
def test_bit_packed_history_is_a_deque(h: int, pushes: list[list[int]]) -> None:
    """push_bits (through which the DES's robots push) against collections.deque(maxlen) +
    running count."""
    ref: deque[int] = deque(maxlen=h)
    hist, length = 0, 0
    for colours in pushes:
        ref.extend(colours)
        kept = colours[-h:] if colours else []
        code = sum(c << i for i, c in enumerate(reversed(kept)))   # newest at bit 0
        hist, length = des.push_bits(hist, length, h, len(colours), code)
        assert length == len(ref)
        assert hist.bit_count() == sum(ref)
        assert [(hist >> i) & 1 for i in range(length)] == list(reversed(ref))


def _deque_push(hist: int, length: int, h: int, m: int, code: int) -> tuple[int, int]:
    """push_bits's contract written with a deque: unpack, push the ``m`` colours, pack."""
    ref = deque([(hist >> i) & 1 for i in reversed(range(length))], maxlen=h)  # oldest first
    k = min(m, h)
    ref.extend([0] * (m - k) + [(code >> i) & 1 for i in reversed(range(k))])  # older drop out
    return sum(c << i for i, c in enumerate(reversed(ref))), len(ref)


@pytest.mark.parametrize("hp, hr, pucks, robots", [(10, 7, None, None), (100, 64, 70.0, 12.0)])
def test_the_robots_push_through_push_bits(monkeypatch: pytest.MonkeyPatch, hp: int, hr: int,
                                           pucks: float | None, robots: float | None) -> None:
    """The DES's histories are push_bits's, not a copy of it: with push_bits replaced by a deque
    reference the results are identical, and every puck and robot seen went through it (the
    second case: many entries per push, packed segments over 62 bits, block-drawn robot
    colours)."""
    sc = _short(duration=1000.0, robots=30)
    sc.controller.puck_history, sc.controller.robot_history = hp, hr
    kw = {"runs": 1, "seed": 4, "pucks_per_obs": pucks, "robots_per_obs": robots}
    fast = des.simulate_des(sc, **kw)
    pushed = {hp: 0, hr: 0}

    def reference(hist: int, length: int, h: int, m: int, code: int) -> tuple[int, int]:
        pushed[h] += m
        return _deque_push(hist, length, h, m, code)

    monkeypatch.setattr(des, "push_bits", reference)
    ref = des.simulate_des(sc, **kw)
    for x, y in zip(_arrays(fast), _arrays(ref), strict=True):
        np.testing.assert_array_equal(x, y)
    assert pushed[hp] == ref.pucks_seen.sum() > 0
    assert pushed[hr] == ref.robots_seen.sum() > 0
    assert fast.switches.sum() > 0


def test_pack_bits() -> None:
    rng = np.random.default_rng(0)
    k = np.array([0, 1, 3, 0, 62, 63, 100, 5])
    bits = rng.random(int(k.sum())) < 0.4
    codes = des._pack_bits(bits, k)
    o = 0
    for j, kk in enumerate(k):
        assert codes[j] == sum(1 << i for i in range(kk) if bits[o + i])
        o += kk


# --------------------------------------------------------------------------------------------
# agreement with the mean-field model (statistical; tolerances from the standard error)


def _constant(history: int, p: float, robots: int, duration: float) -> tuple[Scenario,
                                                                            ObservationModel]:
    sc = Scenario.paper(history)
    om = ObservationModel.from_scenario(sc)      # the paper's sightings per observation
    sc.robots.count = robots
    sc.schedule.events = []
    sc.tasks.initial_puck_fractions = [p, 1.0 - p]
    sc.run.duration = duration
    return sc, om


def _second_half_mean(r) -> np.ndarray:
    half = r.times >= r.times[-1] / 2
    return r.robot_fraction[:, half, 0].mean(axis=1)


@pytest.mark.slow
def test_history_one_agrees_with_the_exact_mean_field() -> None:
    """With H = 1 the urn of the mean-field model is the ring buffer, so the master equation is
    exact up to the O(1/N) mean-field closure: fixed point and switch rate within 4 SE."""
    sc, om = _constant(1, 0.3, 300, 3000.0)
    r = des.simulate_des(sc, runs=4, seed=10, obs_model=om)
    m = ode.simulate_ode(sc, obs_model=om)
    share = _second_half_mean(r)
    se = share.std(ddof=1) / np.sqrt(len(share))
    fixed = m.robot_fraction[0, -1, 0]
    assert abs(share.mean() - fixed) < 4 * se + 0.002
    w = r.window_starts >= sc.run.duration / 2
    rate = r.switches[:, w].sum(axis=1)
    se_rate = rate.std(ddof=1) / np.sqrt(len(rate))
    assert abs(rate.mean() - m.switches[0, w].sum()) < 4 * se_rate + 0.01 * rate.mean()


@pytest.mark.slow
def test_constant_shares_settle_at_the_mean_field_fixed_point() -> None:
    """500 robots, H = 10, 30 % red pucks throughout: the mean red share over the second half
    lies within 4 standard errors (across runs) of the mean-field fixed point, plus 0.01 for the
    model's known bias (the urn approximation of the ring buffer: measured 0.003-0.007 for
    H = 10..30)."""
    sc, om = _constant(10, 0.3, 500, 3000.0)
    r = des.simulate_des(sc, runs=4, seed=11, obs_model=om)
    share = _second_half_mean(r)
    se = share.std(ddof=1) / np.sqrt(len(share))
    fixed = ode.simulate_ode(sc, obs_model=om).robot_fraction[0, -1, 0]
    assert abs(share.mean() - fixed) < 4 * se + 0.01
    # and it is the robots' mechanism, not the start, that sets it: settled a few hundredths
    # toward an even split (DESIGN.md's modelling notes)
    assert 0.31 < share.mean() < 0.36


# -- task-conditional observation model (issue 11) ----------------------------------------


def _conditional(sc: Scenario, alpha: float, beta: float, bias: float, c_p: float = 0.0,
                 c_r: float = 0.0) -> ObservationModel:
    om = ObservationModel.from_scenario(sc)
    return ObservationModel(om.interval_mean, om.interval_cv, om.pucks_mean, om.robots_mean,
                            pucks_other_rate=alpha, pucks_own_extra=beta,
                            robots_own_bias=bias, pucks_repeat=c_p, robots_repeat=c_r)


def _steady(res) -> np.ndarray:
    """Per-run mean red share over the second half of the run."""
    half = res.times >= res.times[-1] / 2
    return res.robot_fraction[:, half, 0].mean(axis=1)


def _short_paper(h: int = 10, duration: float = 4000.0) -> Scenario:
    sc = Scenario.paper(h)
    sc.run.duration = duration
    sc.schedule.events = []
    return sc


def test_neutral_conditional_model_matches_the_plain_one() -> None:
    # alpha = pucks_mean, no servo extra, no bias, no repeats: the same model, other draws
    sc = _short_paper()
    neutral = _conditional(sc, ObservationModel.from_scenario(sc).pucks_mean, 0.0, 1.0)
    a = _steady(des.simulate_des(sc, runs=20, seed=3))
    b = _steady(des.simulate_des(sc, runs=20, seed=3, obs_model=neutral))
    se = np.hypot(a.std(ddof=1), b.std(ddof=1)) / np.sqrt(20)
    assert abs(a.mean() - b.mean()) < 3 * se
    # the plain model is untouched by the conditional code (same seed, same numbers)
    again = des.simulate_des(sc, runs=2, seed=3)
    assert np.array_equal(again.robot_fraction, des.simulate_des(sc, runs=2, seed=3)
                          .robot_fraction)


def test_own_colour_bias_makes_robots_keep_their_task() -> None:
    # robots that see more of their own colour find their histories backing their task, so
    # they switch less (per-run switch totals; 3 standard errors of the difference)
    sc = _short_paper()
    mu = ObservationModel.from_scenario(sc).pucks_mean
    plain = des.simulate_des(sc, runs=20, seed=4).switches.sum(axis=1)
    biased = des.simulate_des(sc, runs=20, seed=4, obs_model=_conditional(sc, mu, 1.5, 1.0)
                              ).switches.sum(axis=1)
    se = np.hypot(plain.std(ddof=1), biased.std(ddof=1)) / np.sqrt(20)
    assert plain.mean() - biased.mean() > 3 * se


def test_sticky_code_repeats_the_entry_before_with_probability_c() -> None:
    import simpy

    sc = _short_paper()
    om = _conditional(sc, 2.0, 0.5, 1.0, 0.3, 0.0)
    rng = np.random.default_rng(8)
    sw = des._Swarm(simpy.Environment(), sc, om, rng, des._RuleTable(10, 10), 1)
    c, q, k, n = 0.3, 0.4, 20, 4000
    codes = [sw.sticky_code(k, q, -1, c) for _ in range(n)]
    bits = np.array([[(code >> j) & 1 for j in range(k)] for code in codes])
    same = (bits[:, 1:] == bits[:, :-1]).mean()
    expect = c + (1 - c) * (q * q + (1 - q) ** 2)
    # pairs along a chain are correlated: a generous 4 binomial standard errors of n chains
    assert same == pytest.approx(expect, abs=4 * np.sqrt(expect * (1 - expect) / n))
    assert bits.mean() == pytest.approx(q, abs=4 * np.sqrt(q * (1 - q) / n * 2))


def test_conditional_model_with_three_tasks_runs_and_biases() -> None:
    sc = _short_paper(duration=3000.0)
    sc.tasks.names = ["red", "green", "blue"]
    sc.tasks.initial_puck_fractions = [0.2, 0.3, 0.5]
    sc.robots.initial_fractions = [1 / 3, 1 / 3, 1 / 3]
    mu = ObservationModel.from_scenario(sc).pucks_mean
    res = des.simulate_des(sc, runs=4, seed=1, obs_model=_conditional(sc, mu, 1.0, 1.1, 0.2,
                                                                      0.1))
    assert res.robot_fraction.shape[2] == 3
    assert np.allclose(res.robot_fraction.sum(axis=2), 1.0)
    assert res.meta["observation_model"]["pucks_repeat"] == 0.2

"""Macroscopic models (lmms.models.ode): shapes, invariants, fixed points, the rule's use, and
the mean-field machinery (push matrices, the slot closure, windowing, the dense and the
tridiagonal step, the steady fast-forward, copies stepped together)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import brentq
from scipy.stats import binom

import lmms.rule
from lmms.models import ode
from lmms.models.common import ObservationModel
from lmms.models.ode import lna, slots, urn
from lmms.models.ode import run as ode_run
from lmms.models.ode.chain import SlotChain
from lmms.models.ode.run import run_chain
from lmms.models.ode.tables import poisson_weights
from lmms.scenario import ProportionChange, Scenario


def _short(history: int = 10, duration: float = 3000.0) -> Scenario:
    sc = Scenario.paper(history)
    sc.run.duration = duration
    sc.schedule.events = [ProportionChange(1000.0, [0.8, 0.2]),
                          ProportionChange(2000.0, [0.5, 0.5])]
    return sc


def _constant(history: int, p: float, duration: float) -> Scenario:
    sc = Scenario.paper(history)
    sc.schedule.events = []
    sc.tasks.initial_puck_fractions = [p, 1.0 - p]
    sc.run.duration = duration
    return sc


@pytest.mark.parametrize("method", ode.METHODS)
def test_shapes_and_invariants(method: str) -> None:
    sc = _short()
    r = ode.simulate_ode(sc, method=method)
    s = len(r.times)
    assert r.times[0] == 0 and r.times[-1] == sc.run.duration and s == 301
    assert r.robot_fraction.shape == (1, s, 2)
    assert r.puck_fraction.shape == (1, s, 2)
    assert r.alive.shape == (1, s) and np.all(r.alive == sc.robots.count)
    assert r.collected.shape == (1, s, 2) and not r.collected.any()
    assert r.window_starts.shape == (60,) and r.window_starts[-1] == 2950.0
    assert r.switches.shape == (1, 60)
    assert r.observations.shape == r.pucks_seen.shape == r.robots_seen.shape == (1,)
    f = r.robot_fraction
    assert np.all((f >= 0) & (f <= 1))
    np.testing.assert_allclose(f.sum(axis=2), 1.0, atol=1e-12)
    np.testing.assert_allclose(r.puck_fraction.sum(axis=2), 1.0, atol=1e-12)
    # every switch moves one robot: the expected switches of a window bound the expected net
    # change of the red count over it, N |n(end) - n(start)| (both methods: the switch flux is
    # N eps (out + back) against dn/dt = eps (out - back); 1e-6 for the integrator's error)
    per = int(sc.run.switch_window / sc.run.sample_interval)
    net = sc.robots.count * np.abs(f[0, per::per, 0] - f[0, :-1:per, 0])
    assert net.shape == r.switches[0].shape and net.max() > 1
    assert np.all(r.switches[0] >= net - 1e-6)
    assert r.robot_fraction[0, 0, 0] == 0.5
    # the puck shares follow the schedule
    assert r.puck_fraction[0, 50, 0] == 0.3 and r.puck_fraction[0, 100, 0] == 0.8
    assert r.puck_fraction[0, 250, 0] == 0.5
    # the division of labour follows the pucks (loosely: within 0.1 at the end of each phase)
    for i, target in ((99, 0.3), (199, 0.8), (300, 0.5)):
        assert abs(f[0, i, 0] - target) < 0.1
    assert r.meta["level"] == "ode" and r.meta["method"] == method


def _rate_equation_root(sc: Scenario, om: ObservationModel, p: float) -> float:
    """The steady state of the rate equation, computed independently: full histories of H
    entries, binomial contents, robots seen with self-exclusion."""
    n_rob = sc.robots.count
    hp, hr = sc.controller.puck_history, sc.controller.robot_history
    kp = np.arange(hp + 1)
    kr = np.arange(hr + 1)[:, None]
    leave_red = lmms.rule.switch_probability_counts(kr, hr, kp, hp)
    leave_green = lmms.rule.switch_probability_counts(hr - kr, hr, hp - kp, hp)
    pp = binom.pmf(kp, hp, p)

    def g(n: float) -> float:
        q_red = min(max((n_rob * n - 1) / (n_rob - 1), 0.0), 1.0)
        q_green = min(max(n_rob * n / (n_rob - 1), 0.0), 1.0)
        f_rg = binom.pmf(kr[:, 0], hr, q_red) @ leave_red @ pp
        f_gr = binom.pmf(kr[:, 0], hr, q_green) @ leave_green @ pp
        return (1 - n) * f_gr - n * f_rg

    return brentq(g, 0.0, 1.0, xtol=1e-12)


@pytest.mark.parametrize("p", [0.3, 0.8])
def test_rate_fixed_point_is_the_root_of_the_rate_equation(p: float) -> None:
    sc = _constant(10, p, 8000.0)
    om = ObservationModel.from_scenario(sc)
    r = ode.simulate_ode(sc, obs_model=om, method="rate")
    root = _rate_equation_root(sc, om, p)
    assert abs(r.robot_fraction[0, -1, 0] - root) < 1e-5
    assert abs(r.robot_fraction[0, -200, 0] - root) < 1e-5     # settled, not passing through


def test_mean_field_settles_under_constant_shares() -> None:
    r = ode.simulate_ode(_constant(10, 0.3, 8000.0))
    f = r.robot_fraction[0, :, 0]
    assert abs(f[-1] - f[-200]) < 1e-5     # the slot profiles' slowest mode: ~1e-6 / 2000 s
    assert 0.3 < f[-1] < 0.36          # a few hundredths off the target, toward an even split


@pytest.mark.parametrize("method", ode.METHODS)
def test_the_rule_comes_from_lmms_rule(monkeypatch: pytest.MonkeyPatch, method: str) -> None:
    monkeypatch.setattr(lmms.rule, "switch_probability",
                        lambda r, p: np.zeros(np.broadcast(np.asarray(r), np.asarray(p)).shape))
    r = ode.simulate_ode(_short(), method=method)
    assert r.switches.sum() == 0
    np.testing.assert_allclose(r.robot_fraction[0, :, 0], 0.5, atol=1e-12)


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="method"):
        ode.simulate_ode(_short(), method="euler")
    sc = _short()
    sc.tasks.names = ["a", "b", "c"]
    with pytest.raises(ValueError, match="tasks.names"):
        ode.simulate_ode(sc)


def test_expected_observation_totals() -> None:
    sc = _short()
    om = ObservationModel.from_scenario(sc)
    r = ode.simulate_ode(sc, obs_model=om)
    n_obs = sc.robots.count * sc.run.duration / om.interval_mean
    np.testing.assert_allclose(r.observations, n_obs)
    np.testing.assert_allclose(r.pucks_seen / r.observations, om.pucks_mean)
    np.testing.assert_allclose(r.robots_seen / r.observations, om.robots_mean)


# --------------------------------------------------------------------------------------------
# mean-field machinery


@pytest.mark.parametrize("h, mu, q", [(10, 1.6, 0.3), (30, 0.6, 0.8), (5, 3.0, 0.5)])
def test_urn_push_is_stochastic_and_keeps_the_binomial(h: int, mu: float, q: float) -> None:
    """Poisson pushes of i.i.d. colours into a full history: columns sum to 1, and the content
    of i.i.d. entries, Bin(h, q), is stationary."""
    c = urn.push_poly(h, mu)
    m = np.tensordot(q ** np.arange(len(c)), c, 1)
    np.testing.assert_allclose(m.sum(axis=0), 1.0, atol=1e-12)
    assert m.min() > -1e-12
    pmf = binom.pmf(np.arange(h + 1), h, q)
    np.testing.assert_allclose(m @ pmf, pmf, atol=1e-12)
    # the polynomial form equals the direct sum of matrix powers
    a0, a1 = urn.urn_push(h)
    a = a0 + q * a1
    w = poisson_weights(mu)
    direct = sum(wm * np.linalg.matrix_power(a, i) for i, wm in enumerate(w))
    np.testing.assert_allclose(m, direct, atol=1e-10)


def test_window_margin_is_enough() -> None:
    sc = _short(30, 4000.0)
    om = ObservationModel.from_scenario(sc)
    _, n_a, c_a, _, _ = run_chain(sc, om)
    _, n_b, c_b, _, _ = run_chain(sc, om, margin=100)
    assert np.abs(n_a - n_b).max() < 1e-9
    assert abs(c_a[-1] - c_b[-1]) < 1e-6


def test_no_robots_seen_means_no_switching() -> None:
    sc = _short()
    om = ObservationModel.from_scenario(sc).with_overrides(robots=0.0)
    for method in ode.METHODS:
        r = ode.simulate_ode(sc, obs_model=om, method=method)
        assert r.switches.sum() == 0


def test_float32_path_matches_float64() -> None:
    sc = _short(40, 3000.0)
    om = ObservationModel.from_scenario(sc)
    _, n32, c32, _, _ = run_chain(sc, om, precise=False)
    _, n64, c64, _, _ = run_chain(sc, om, precise=True)
    assert np.abs(n32 - n64).max() < 1e-5
    assert abs(c32[-1] / c64[-1] - 1) < 1e-5


# -- task-conditional observation model (issue 11) ----------------------------------------


def _conditional(sc: Scenario, alpha: float, beta: float, bias: float, c_p: float = 0.0,
                 c_r: float = 0.0) -> ObservationModel:
    om = ObservationModel.from_scenario(sc)
    return ObservationModel(om.interval_mean, om.interval_cv, om.pucks_mean, om.robots_mean,
                            pucks_other_rate=alpha, pucks_own_extra=beta,
                            robots_own_bias=bias, pucks_repeat=c_p, robots_repeat=c_r)


@pytest.mark.parametrize("k", [2, 3])
def test_neutral_conditional_model_reproduces_the_plain_chain(k: int) -> None:
    sc = Scenario.paper(10)
    sc.run.duration = 6000.0
    sc.schedule.events = [ProportionChange(time=3000.0, puck_fractions=(
        [0.8, 0.2] if k == 2 else [0.5, 0.3, 0.2]))]
    if k == 3:
        sc.tasks.names = ["red", "green", "blue"]
        sc.tasks.initial_puck_fractions = [0.2, 0.3, 0.5]
        sc.robots.initial_fractions = [1 / 3, 1 / 3, 1 / 3]
    mu = ObservationModel.from_scenario(sc).pucks_mean
    plain = ode.simulate_ode(sc)
    neutral = ode.simulate_ode(sc, obs_model=_conditional(sc, mu, 0.0, 1.0))
    assert np.allclose(neutral.robot_fraction, plain.robot_fraction, atol=1e-6)
    assert np.allclose(neutral.switches, plain.switches, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("h", [10, 30, 100])
@pytest.mark.parametrize("c", [0.1, 0.2, 0.4])
def test_clumped_urn_spreads_like_the_repeat_chain(h: int, c: float) -> None:
    from lmms.studies.calibrate import repeat_inflation

    got = ode.urn_inflation(h, 2.4, ode.urn_repeat(c))
    assert got == pytest.approx(repeat_inflation(c, h), rel=0.03)
    assert ode.urn_inflation(h, 2.4, 0.0) == pytest.approx(1.0, rel=1e-9)


def test_conditional_ode_agrees_with_the_conditional_des() -> None:
    from lmms.models.des import simulate_des

    sc = Scenario.paper(10)
    sc.run.duration = 6000.0
    sc.schedule.events = [ProportionChange(time=3000.0, puck_fractions=[0.8, 0.2])]
    om = _conditional(sc, 2.0, 0.7, 1.03, 0.2, 0.05)
    d = simulate_des(sc, runs=20, seed=2, obs_model=om)
    o = ode.simulate_ode(sc, obs_model=om)
    for t0, t1 in ((1500.0, 3000.0), (4500.0, 6000.0)):
        m = (d.times >= t0) & (d.times <= t1)
        runs = d.robot_fraction[:, m, 0].mean(axis=1)
        se = runs.std(ddof=1) / np.sqrt(len(runs))
        # 3 standard errors of the DES mean plus the closure's known few thousandths
        assert abs(runs.mean() - o.robot_fraction[0, m, 0].mean()) < 3 * se + 0.01


# -- the slot closure (issue 11: the ODE's switching rate) ----------------------------------


def _one_history(h: int, q: float) -> np.ndarray:
    """The slot block (:mod:`lmms.models.ode.slots`) of one full history of ``h`` entries:
    Bin(h, q) content, a flat slot profile, one row."""
    k = np.arange(h + 1)
    m = binom.pmf(k, h, q)
    z = np.empty((1, h + 1, h + 1))
    z[0, :, :h] = (m * k / h)[:, None]
    z[0, :, h] = m
    return z


def _poisson_observation(z: np.ndarray, h: int, q: float, mu: float) -> np.ndarray:
    """The reference for the sub-steps: a Poisson(``mu``) number of successive pushes
    (tail below 1e-10 cut), mixed with the Poisson weights."""
    b = slots.Bounds(0, z.shape[1], np.array([h]), z.dtype)
    qq = np.array([[q]])
    pis = poisson_weights(mu)
    acc = pis[0] * z
    for pi in pis[1:]:
        z = slots.push(z, b, qq, None)[0]
        acc = acc + pi * z
    return acc


@pytest.mark.parametrize("exact", [True, False])
def test_slot_profile_mean_follows_the_ring_buffer(exact: bool) -> None:
    """Without decisions the slot profile's totals are expectations: after the share
    of new entries jumps from 0.3 to 0.8 the mean content is that of a ring buffer, 0.8 per
    entry pushed since and 0.3 per older one (a boxcar: all new after ``h`` pushes), for
    the Poisson count (``exact``) and for the sub-steps' count. The urn's mean
    relaxes exponentially and is still short of the ring buffer's there."""
    from scipy.stats import poisson

    h, mu, q0, q1 = 12, 1.7, 0.3, 0.8
    z = _one_history(h, q0)
    pu = z[0, :, h].copy()
    k = np.arange(h + 1)
    # the sub-steps' count per observation: K sub-steps of 0, 1 or 2 pushes
    lam = mu / slots.substeps(mu)
    step = np.array([np.exp(-lam), 0.0, lam - 1.0 + np.exp(-lam)])
    step[1] = 1.0 - step[0] - step[2]
    obs = np.ones(1)
    for _ in range(slots.substeps(mu)):
        obs = np.convolve(obs, step)
    count = np.ones(1)
    for j in range(1, 16):
        z = _poisson_observation(z, h, q1, mu) if exact else \
            slots.observe(z, 0, h, np.array([q1]), np.array([mu]))
        count = np.convolve(count, obs)
        pmf = poisson(j * mu).pmf(np.arange(200)) if exact else count
        e_new = float(np.minimum(np.arange(len(pmf)), h) @ pmf)
        want = q1 * e_new + q0 * (h - e_new)
        # exact but for the clipping of d (below: a few 1e-4 of an entry)
        assert float(z[0, :, h] @ k) == pytest.approx(want, abs=1e-3)
        # the slots add up to the content of each cell (to the clipping of d near the
        # all-red and all-green cells, where the closure's slot means leave [0, 1]: < 1e-3
        # of the cell's content)
        np.testing.assert_allclose(z[0, :, :h].sum(axis=1), k * z[0, :, h], rtol=2e-3,
                                   atol=1e-5)
    assert z[0, :, h].sum() == pytest.approx(1.0, abs=1e-9)
    c = urn.push_poly(h, mu)
    m_urn = np.tensordot(q1 ** np.arange(len(c)), c, 1)
    for _ in range(15):
        pu = m_urn @ pu
    assert float(pu @ k) < want - 0.3


@pytest.mark.parametrize("h", [10, 30])
def test_slot_pushes_keep_the_binomial(h: int) -> None:
    """Steady shares: Bin(h, q) with a flat profile is stationary (as for the urn and the
    ring buffer), in both push counts."""
    for exact in (True, False):
        z = _one_history(h, 0.35)
        z0 = z.copy()
        for _ in range(50):
            z = _poisson_observation(z, h, 0.35, 2.4) if exact else \
                slots.observe(z, 0, h, np.array([0.35]), np.array([2.4]))
        np.testing.assert_allclose(z[0, :, h], z0[0, :, h], atol=1e-10)


def test_dense_and_tridiagonal_steps_agree(monkeypatch: pytest.MonkeyPatch) -> None:
    """The chain moves the joint mass with dense step operators on small windows and with
    tridiagonal sweeps on large ones (:data:`slots.DENSE_MAX`): the same numbers."""
    sc = _short(10, 2000.0)
    om = ObservationModel.from_scenario(sc)
    a = run_chain(sc, om, fast_forward=False)
    monkeypatch.setattr(slots, "DENSE_MAX", 0)
    b = run_chain(sc, om, fast_forward=False)
    np.testing.assert_allclose(a[1], b[1], atol=1e-12)
    np.testing.assert_allclose(a[2], b[2], rtol=1e-10)


def test_copies_step_as_the_single_chain() -> None:
    """Copies stepped together (the linear-noise runs) are the single chain, copy by copy,
    and the conditioned copy's share moves back toward the reference."""
    sc = _short(10, 400.0)
    om = ObservationModel.from_scenario(sc)
    one = SlotChain(sc, om, precise=True)
    for j in range(1, one.steps + 1):
        one.step(j)
    three = lna._copies(one, sc, om, 3, 3)
    for _ in range(1, 30):
        one.step(one.steps)
        three.step(three.steps)
        np.testing.assert_allclose(three.n_red, one.n_red[0], atol=1e-13)
        for e in range(3):
            np.testing.assert_allclose(three.cohorts[0].w[2 * e:2 * e + 2],
                                       one.cohorts[0].w, atol=1e-13)


def test_steady_fast_forward_is_stepping_on() -> None:
    """Where the chain has settled, repeating its fixed point up to the next change gives
    the shares within 1e-3 and the switches within 1 % of stepping every observation
    (twice the tolerances of :data:`lmms.models.ode.run.FF_SHARE`, ``FF_RATE``), with fewer
    steps."""
    sc = _short(10, 9000.0)
    om = ObservationModel.from_scenario(sc)
    counted = []
    orig = SlotChain.step

    def step(self: SlotChain, j: int) -> None:
        counted.append(j)
        orig(self, j)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(SlotChain, "step", step)
        _, n_ff, c_ff, _, _ = run_chain(sc, om, coupling="fixed")
        n_steps = len(counted)
        _, n_all, c_all, _, _ = run_chain(sc, om, coupling="fixed", fast_forward=False)
    assert n_steps < 0.6 * (len(counted) - n_steps)
    assert np.abs(n_ff - n_all).max() < 2 * ode_run.FF_SHARE
    assert abs(c_ff[-1] / c_all[-1] - 1) < 2 * ode_run.FF_RATE


def test_main_run_resumes_from_the_settle_run(monkeypatch: pytest.MonkeyPatch) -> None:
    """Where the linear-noise spread is above binomial (the fixed total is kept), the main
    run takes the settle run's state instead of stepping its first observations again: the
    same numbers as the fixed total from the start (all steps taken), with fewer steps."""
    sc = _short(10, 3000.0)
    sc.schedule.events = [ProportionChange(2000.0, [0.8, 0.2])]
    om = ObservationModel.from_scenario(sc)
    monkeypatch.setattr(lna, "lna_ratio", lambda chi, rho: 2.0)   # "above binomial"
    counted: list[int] = []
    orig = SlotChain.step

    def step(self: SlotChain, j: int) -> None:
        if self.copies == 1 and self.steps == 450:    # the main run's steps only
            counted.append(j)
        orig(self, j)

    monkeypatch.setattr(SlotChain, "step", step)
    t, n_res, c_res, _, kappa = run_chain(sc, om, coupling="lna", fast_forward=False)
    resumed = len(counted)
    _, n_all, c_all, _, _ = run_chain(sc, om, coupling="fixed", fast_forward=False)
    assert kappa[:2] == (0.0, 2.0)
    assert len(counted) - resumed == 450
    settle = int(lna.LNA_SETTLE * (10 / om.robots_mean + 10 / om.pucks_mean))
    assert resumed <= 450 - settle + 1
    np.testing.assert_allclose(n_res, n_all, atol=1e-12)
    np.testing.assert_allclose(c_res, c_all, rtol=1e-10, atol=1e-12)


def test_unequal_histories() -> None:
    """A robot history twice as long as the puck history (one block of both, the shorter
    one's slots masked): the share follows the puck share's changes as in the DES, within 4
    standard errors plus 0.03 at every phase's end, and the chain stays normalised."""
    from lmms.models.des import simulate_des

    sc = _short(10, 4500.0)
    sc.controller.robot_history = 20
    sc.schedule.events = [ProportionChange(1500.0, [0.8, 0.2]),
                          ProportionChange(3000.0, [0.5, 0.5])]
    om = ObservationModel.from_scenario(sc)
    o = ode.simulate_ode(sc, obs_model=om)
    d = simulate_des(sc, runs=12, seed=4, obs_model=om)
    f = o.robot_fraction[0, :, 0]
    assert np.all((f >= 0) & (f <= 1))
    for t_end in (1500.0, 3000.0, 4500.0):
        sel = (d.times > t_end - 500.0) & (d.times <= t_end)
        per_run = d.robot_fraction[:, sel, 0].mean(axis=1)
        se = per_run.std(ddof=1) / np.sqrt(len(per_run))
        assert abs(f[sel].mean() - per_run.mean()) < 4 * se + 0.03


def test_slot_closure_switches_like_the_ring_buffers_of_the_des() -> None:
    """The point of the slot closure: the DES's ring buffers flush an entry exactly ``H``
    pushes after it came in, the urn keeps it a geometric time, so the urn chain switches
    ~20 % less than the DES. With 100 robots (finite-swarm effects small) at constant shares
    the slot closure's switching rate is within 5 % (its measured closure error is 2-3 %)
    plus 3 standard errors of the DES's."""
    from lmms.models.des import simulate_des

    sc = Scenario.paper(10)
    sc.schedule.events = []
    sc.run.duration = 8000.0
    om = ObservationModel.from_scenario(sc)
    sc.robots.count = 100
    d = simulate_des(sc, runs=4, seed=5, obs_model=om)
    sel = d.window_starts >= 2000.0
    hours = (sc.run.duration - 2000.0) / 3600.0
    per_run = d.switches[:, sel].sum(axis=1) / sc.robots.count / hours
    des_rate = per_run.mean()
    se = per_run.std(ddof=1) / np.sqrt(len(per_run))
    o = ode.simulate_ode(sc, obs_model=om)
    rate = o.switches[0, sel].sum() / sc.robots.count / hours
    assert abs(rate - des_rate) < 0.05 * des_rate + 3 * se


def test_slot_closure_keeps_working_with_swarm_events() -> None:
    """Failures (of all and of one task), an addition and a puck-count change: the slot
    profiles move with the mass, so the chain stays normalised, and its shares follow the
    DES's (the same events) to an RMS of 0.05 over the run."""
    from lmms.models.des import simulate_des
    from lmms.scenario import AddRobots, FailRobots, SetPuckCount

    sc = _short(10, 4000.0)
    sc.schedule.events = [ProportionChange(1000.0, [0.8, 0.2]),
                          FailRobots(1500.0, fraction=0.25),
                          FailRobots(2000.0, fraction=0.5, task="red"),
                          AddRobots(2500.0, count=6, task="random"),
                          SetPuckCount(3000.0, count=30)]
    a = ode.simulate_ode(sc)
    d = simulate_des(sc, runs=12, seed=2)
    f = a.robot_fraction[0, :, 0]
    assert np.all((f >= 0) & (f <= 1))
    np.testing.assert_allclose(a.alive[0], d.alive.mean(axis=0), rtol=0.1)
    rms = float(np.sqrt(np.mean((f - d.robot_fraction[:, :, 0].mean(axis=0)) ** 2)))
    assert rms < 0.05
    assert a.switches.sum() > 0


# -- the others' red count given the observer's task (issue 11: approximation (b)) ----------


def test_lna_ratio_is_the_variance_of_the_filtered_process() -> None:
    """``lna_ratio`` against a closed form: an AR(1) task process (``rho_k = a^k``) fed back
    through ``chi_1 = -b`` is the AR(2) ``(1 - a L)(1 + b L) y = e``, whose variance over the
    AR(1)'s is known; no response leaves the variance binomial (1)."""
    a, b, m = 0.9, 0.5, 400
    rho = a ** np.arange(1, m + 1)
    chi = np.zeros(m)
    chi[0] = -b
    p1, p2 = a - b, a * b
    want = (1 - p2) / ((1 + p2) * ((1 - p2) ** 2 - p1 ** 2)) * (1 - a * a)
    assert lna.lna_ratio(chi, rho) == pytest.approx(want, rel=1e-6)
    assert lna.lna_ratio(np.zeros(m), rho) == pytest.approx(1.0, rel=1e-9)


def test_lna_kappa_is_the_spread_of_the_des_red_count() -> None:
    """The linear-noise ``kappa`` against the DES: the variance over time of the red count
    of 20 robots at constant shares (H = 10), over the binomial's, per run; within 3 standard
    errors of the runs' mean plus 0.05 (the linear-noise approximation: measured 0.59
    against 0.54). Both limits the chain could take instead, a fixed total (0) and
    independent robots (1), are far outside."""
    from lmms.models.des import simulate_des

    sc = _constant(10, 0.3, 8000.0)
    om = ObservationModel.from_scenario(sc)
    d = simulate_des(sc, runs=16, seed=3, obs_model=om)
    n = sc.robots.count
    red = d.robot_fraction[:, d.times >= 2000.0, 0] * n
    share = red.mean() / n
    per_run = red.var(axis=1) / (n * share * (1 - share))
    se = per_run.std(ddof=1) / np.sqrt(len(per_run))
    kappa = ode.lna_kappa(sc, om)
    assert abs(kappa - per_run.mean()) < 3 * se + 0.05
    assert per_run.mean() - 6 * se > 0.0 and per_run.mean() + 6 * se < 1.0


def test_coupling_fixed_is_the_fixed_total_and_lna_switches_more() -> None:
    """``coupling="fixed"`` is the chain with ``kappa = 0`` (a red observer sees ``N n - 1``
    red others); the default (``"lna"``) takes ``kappa`` from :func:`ode.lna_kappa`, records
    it in ``meta``, and gives the robots' own task less weight, so they switch more (each
    task is less sticky); a bad coupling is refused."""
    sc = _short(10, 3000.0)
    om = ObservationModel.from_scenario(sc)
    fixed = ode.simulate_ode(sc, obs_model=om, coupling="fixed")
    lna = ode.simulate_ode(sc, obs_model=om)
    kappa = ode.lna_kappa(sc, om)
    assert fixed.meta["others_kappa"] == 0.0 and fixed.meta["others_kappa_lna"] is None
    assert lna.meta["others_kappa"] == lna.meta["others_kappa_lna"] == kappa
    assert 0.2 < kappa < 1.0
    assert fixed.meta["others_drift_inflation"] == 1.0
    assert lna.meta["others_drift_inflation"] > 1.0
    assert lna.switches.sum() > 1.03 * fixed.switches.sum()
    chain = SlotChain(sc, om)
    assert chain.seen(0.4) == pytest.approx(((20 * 0.4 - 1) / 19, 20 * 0.4 / 19))
    chain.kappa = 1.0   # independent robots: every observer sees the mean share
    assert chain.seen(0.4) == pytest.approx((0.4, 0.4))
    with pytest.raises(ValueError, match="coupling"):
        ode.simulate_ode(sc, coupling="pairs")


@pytest.mark.parametrize("k", [2, 3])
def test_invalid_options_are_refused_at_every_k(k: int) -> None:
    """Every option is checked before anything runs, at any number of tasks: one line
    naming the option, the value and what is allowed."""
    sc = _short(10, 500.0)
    if k == 3:
        sc.tasks.names = ["a", "b", "c"]
        sc.robots.initial_fractions = [0.4, 0.3, 0.3]
        sc.tasks.initial_puck_fractions = [0.3, 0.3, 0.4]
        sc.schedule.events = []
    for kw, word in (({"method": "euler"}, "method"), ({"closure": "typo"}, "closure"),
                     ({"coupling": "pairs"}, "coupling"), ({"closure": 3}, "closure"),
                     ({"method": "rate", "closure": "slots"}, "closure"),
                     ({"method": "rate", "coupling": "lna"}, "coupling")):
        with pytest.raises(ValueError, match=word) as err:
            ode.simulate_ode(sc, **kw)
        assert "\n" not in str(err.value)
    # what the chain for the number of tasks has, and nothing else
    if k == 2:
        with pytest.raises(ValueError, match="for 2 tasks has closure 'slots' only"):
            ode.simulate_ode(sc, closure="urn")
    else:
        with pytest.raises(ValueError, match="urn own-count chain for 3 tasks has coupling"):
            ode.simulate_ode(sc, closure="urn", coupling="lna")
    r = ode.simulate_ode(sc)
    assert r.meta["closure"] == "slots" and r.meta["coupling"] == "lna"


def test_an_amplified_red_count_keeps_the_fixed_total() -> None:
    """Where the linear-noise spread is above binomial (the plain model at H = 50: the
    red count's collective mode is amplified, kappa 1.16) the chain keeps the fixed total:
    the default is then the ``coupling="fixed"`` chain, number for number (its first
    observations resumed from the settle run, stepped at the main run's precision)."""
    sc = _short(50, 3000.0)
    om = ObservationModel.from_scenario(sc)
    a = ode.simulate_ode(sc, obs_model=om)
    b = ode.simulate_ode(sc, obs_model=om, coupling="fixed")
    assert a.meta["others_kappa_lna"] > 1.0 and a.meta["others_kappa"] == 0.0
    np.testing.assert_array_equal(a.robot_fraction, b.robot_fraction)
    np.testing.assert_array_equal(a.switches, b.switches)


def test_drift_inflation_is_the_spread_of_correlated_entries() -> None:
    """A red count that never decorrelates (``acf`` flat at ``kappa``) makes every pair of
    the ``h`` entries correlated ``kappa N / (N - 1)^2``: the spread grows by ``1 + (h - 1)``
    times that; no covariance (or a history of one entry) leaves it binomial; and it falls
    as ``1/N`` with the swarm's size."""
    est = lna.Lna(0.5, np.full(50, 0.5))
    n, h = 20, 10
    assert est.drift_inflation(n, h, 0.75) == pytest.approx(1 + (h - 1) * 0.5 * n / (n - 1) ** 2)
    assert lna.Lna(0.5, np.zeros(50)).drift_inflation(n, h, 0.75) == 1.0
    assert est.drift_inflation(n, 1, 0.75) == 1.0
    big = est.drift_inflation(200, h, 0.75) - 1.0
    small = est.drift_inflation(n, h, 0.75) - 1.0
    assert big == pytest.approx(small * (200 / 199 ** 2) / (n / (n - 1) ** 2))

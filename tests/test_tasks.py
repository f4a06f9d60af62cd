"""Issue 10: K >= 2 tasks, task weights and pluggable decision functions (lmms.rule), at the
well-mixed levels and in the spec layer. The embodied checks are in tests/test_kernels_tasks.py.

Statistical tolerances: the DES mean over R runs of a steady share has a standard error of
about sd / sqrt(R * n_eff) with a per-run last-quarter sd of ~0.05-0.08 (measured for these
scenarios); the bounds below are at least 3 SE wide plus the model gap documented where the
closure is an approximation.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from lmms import metrics, rule
from lmms.models.common import ObservationModel
from lmms.models.des import simulate_des
from lmms.models.ode import simulate_ode
from lmms.models.ode.rate import rate as _rate
from lmms.models.ode.rate import rate_k as _rate_k
from lmms.scenario import ProportionChange, Scenario, ScenarioError, validate


def three_tasks(h: int = 10, duration: float = 6000.0) -> Scenario:
    """The issue's three-task world (30 robots, 1.5 x the area, 75 pucks), no schedule."""
    sc = Scenario.paper(h)
    sc.arena.area = 315.0 * 1.5
    sc.robots.count = 30
    sc.pucks.count = 75
    sc.tasks.names = ["red", "green", "blue"]
    sc.tasks.initial_puck_fractions = [0.2, 0.3, 0.5]
    sc.robots.initial_fractions = [1 / 3, 1 / 3, 1 / 3]
    sc.schedule.events = []
    sc.run.duration = duration
    return validate(sc)


def last_quarter(res) -> np.ndarray:
    m = res.times >= 0.75 * res.times[-1]
    return np.asarray(res.robot_fraction)[:, m, :].mean(axis=(0, 1))


# -- the rule ---------------------------------------------------------------------------------


def test_jones2003_is_eq_1_2() -> None:
    r = np.linspace(0, 1, 11)[:, None]
    p = np.linspace(0, 1, 11)[None, :]
    want = np.where(r > p, (r - p) * (1 - p), 0.0)
    assert np.array_equal(rule.jones2003(r, p), want)
    assert np.array_equal(rule.switch_probability(r, p), want)


@pytest.mark.parametrize("name", rule.BUILTIN_RULES)
def test_builtins_are_probabilities_with_fixed_point_at_target(name: str) -> None:
    x = np.linspace(0, 1, 101)
    f = rule.get_rule(name)
    grid = f(x[:, None], x[None, :])
    assert grid.min() >= 0.0 and grid.max() <= 1.0
    assert np.all(f(x, x) == 0.0)                 # no surplus, no leaving
    assert np.all(grid[np.triu_indices(101)] == 0.0)   # R <= T: stay


def test_threshold_is_steep() -> None:
    f = rule.threshold
    assert f(0.35, 0.3) < 0.1 < 0.9 < f(0.5, 0.3)
    assert f(0.3 + rule.THRESHOLD_SURPLUS, 0.3) == pytest.approx(0.5)


def test_equal_weights_give_the_puck_shares_exactly() -> None:
    c = np.arange(11)
    assert np.array_equal(rule.own_target_share(c, 10), c / 10)
    assert np.array_equal(rule.switch_probability_counts(c[:, None], 10, c[None, :], 10,
                                                         own_weight=2.0, other_weight=2.0),
                          rule.switch_probability_counts(c[:, None], 10, c[None, :], 10))
    assert rule.target_division([0.3, 0.7]) == [0.3, 0.7]


def test_target_division_weights() -> None:
    t = rule.target_division([0.3, 0.7], [2.0, 1.0])
    assert t == pytest.approx([0.6 / 1.3, 0.7 / 1.3])
    assert sum(rule.target_division([0.2, 0.3, 0.5], [1.0, 2.0, 3.0])) == pytest.approx(1.0)


def test_destination_in_proportion_to_deficits() -> None:
    d = rule.destination_probabilities([0.5, 0.1, 0.4], [0.2, 0.3, 0.5], 0)
    assert d == pytest.approx([0.0, 0.2 / 0.3, 0.1 / 0.3])
    # none in deficit: uniform over the others
    d = rule.destination_probabilities([0.2, 0.3, 0.5], [0.2, 0.3, 0.5], 1)
    assert d == pytest.approx([0.5, 0.0, 0.5])
    # K = 2: always the other task
    assert rule.destination_probabilities([0.8, 0.2], [0.3, 0.7], 0).tolist() == [0.0, 1.0]


def test_decision_reduces_to_eq_1_2_for_two_tasks() -> None:
    p, dest = rule.decision([7, 3], [2, 8], 0)
    assert p == pytest.approx((0.7 - 0.2) * (1 - 0.2))
    assert dest.tolist() == [0.0, 1.0]
    assert rule.decision([0, 0], [2, 8], 0) == (0.0, None)     # empty robot history


def test_share_grid_and_table_are_exact() -> None:
    values, index = rule.share_grid(12)
    for ln in range(1, 13):
        for k in range(ln + 1):
            assert values[index[ln, k]] == k / ln
    assert len(values) == len(set(values.tolist()))
    tab = rule.rule_table("threshold", 12, 7)
    _, ip = rule.share_grid(7)
    for lr in range(1, 13):
        for kr in range(lr + 1):
            for lp in range(1, 8):
                for kp in range(lp + 1):
                    assert tab[0, index[lr, kr], ip[lp, kp]] == float(
                        rule.threshold(kr / lr, kp / lp))


def test_weighted_table_two_rows() -> None:
    tab = rule.rule_table("jones2003", 10, 10, [2.0, 1.0])
    values, index = rule.share_grid(10)
    # row 0 (own task red, weight 2): target share 2c / (2c + (L - c))
    got = tab[0, index[10, 8], index[10, 3]]
    t = 6 / (6 + 7)
    assert got == pytest.approx((0.8 - t) * (1 - t), abs=1e-12)
    with pytest.raises(ValueError, match="K = 2"):
        rule.rule_table("linear", 10, 10, [1.0, 2.0, 3.0])


def test_register_rule() -> None:
    name = rule.register_rule("test-half", lambda r, t: 0.5 * rule.linear(r, t))
    try:
        sc = Scenario.paper()
        sc.controller.rule = name
        validate(sc)
        with pytest.raises(ValueError, match="built in"):
            rule.register_rule("jones2003", rule.linear)
        bad = rule.register_rule("test-bad", lambda r, t: 2.0 + 0 * r)
        with pytest.raises(ValueError, match="probabilities"):
            rule.rule_table(bad, 5, 5)
    finally:
        rule.RULES.pop("test-half", None)
        rule.RULES.pop("test-bad", None)
    with pytest.raises(ScenarioError, match="controller.rule"):
        validate(sc)


def test_phases_target_the_weighted_division() -> None:
    sc = Scenario.paper()
    sc.tasks.weights = [2.0, 1.0]
    targets = [tg for _, _, tg in metrics.phases(sc)]
    for tg, p in zip(targets, (0.3, 0.8, 0.5), strict=True):
        assert tg[0] == pytest.approx(2 * p / (2 * p + 1 - p))
    assert [tg for _, _, tg in metrics.phases(Scenario.paper())][1] == [0.8, 0.2]


# -- well-mixed levels ------------------------------------------------------------------------


def test_rate_equation_for_k_tasks_is_the_two_task_one_at_k2() -> None:
    """The K-task marginal rate equation is exact bookkeeping at K = 2: it must reproduce
    the K = 2 rate equation (up to the integrator's tolerance)."""
    sc = Scenario.paper(10)
    sc.run.duration = 6000.0
    sc.schedule.events = [ProportionChange(3000.0, [0.8, 0.2])]
    om = ObservationModel.from_scenario(sc)
    t2, n2, c2 = _rate(sc, om)
    tk, xk, ck = _rate_k(sc, om)
    grid = np.linspace(0, 6000, 601)
    assert np.max(np.abs(np.interp(grid, t2, n2) - np.interp(grid, tk, xk[:, 0]))) < 2e-4
    assert np.allclose(xk.sum(axis=1), 1.0, atol=1e-6)
    assert ck[-1] == pytest.approx(c2[-1], rel=1e-3)


def test_three_tasks_des_and_ode_settle_near_targets() -> None:
    sc = three_tasks(10, 6000.0)
    des = simulate_des(sc, runs=6, seed=3)
    ode = simulate_ode(sc)
    assert des.robot_fraction.shape[2] == 3 and ode.robot_fraction.shape == (1, len(ode.times), 3)
    assert np.allclose(des.robot_fraction.sum(axis=2), 1.0)
    d, o = last_quarter(des), last_quarter(ode)
    assert np.all(np.abs(d - [0.2, 0.3, 0.5]) < 0.06), d
    # the closure's steady state: within 0.03 of the DES (6 runs: SE ~0.008)
    assert np.all(np.abs(d - o) < 0.03), (d, o)
    assert ode.meta["method"] == "mean-field-own"
    rate = simulate_ode(sc, method="rate")
    assert rate.meta["method"] == "rate-marginal"
    assert np.all(np.abs(last_quarter(rate) - d) < 0.03)


#: The K = 2 mean-field chain with the urn closure (the chain before the slot closure, which
#: replaced it at K = 2; commit 8f0a8be): the paper's scenario, H = 10, constant shares,
#: 4000 s: the red share at 100, 300, 1000 and 4000 s and the expected switches.
URN_K2 = ((100.0, 0.325059), (300.0, 0.342029), (1000.0, 0.343083), (4000.0, 0.343083))
URN_K2_SWITCHES = 227.934


def test_own_count_chain_is_the_two_task_chain_at_k2() -> None:
    """At K = 2 the K-task chain's split is exact (b = L - a): it is the K = 2 mean-field
    chain with the urn closure and without its FIFO-aware drift, so the two agree closely
    (measured: 0.009 at most, H = 10, while the histories fill and the robot shares move;
    switch totals within 0.1 %); the urn chain's values are pinned (:data:`URN_K2`)."""
    from lmms.models.ode.tasks import MeanFieldK

    sc = Scenario.paper(10)
    sc.run.duration, sc.schedule.events = 4000.0, []
    om = ObservationModel.from_scenario(sc)
    t2, x2, c2 = MeanFieldK(sc, om).run()
    for t, want in URN_K2:
        assert float(np.interp(t, t2, x2[:, 0])) == pytest.approx(want, abs=0.015)
    assert np.allclose(x2.sum(axis=1), 1.0)
    assert c2[-1] == pytest.approx(URN_K2_SWITCHES, rel=0.01)


def test_three_tasks_des_follows_a_change_and_swarm_events() -> None:
    from lmms.scenario import AddRobots, FailRobots

    sc = three_tasks(10, 9000.0)
    sc.schedule.events = [ProportionChange(3000.0, [0.6, 0.2, 0.2]),
                          FailRobots(4500.0, fraction=0.5, task="red"),
                          AddRobots(6000.0, count=6, task="blue")]
    validate(sc)
    des = simulate_des(sc, runs=4, seed=1)
    st = metrics.phase_stats(des)
    assert st[1]["robot_fraction_mean"]["red"] > 0.45
    assert des.alive[:, -1].tolist() == [int(x) for x in des.alive[:, -1]]
    at = {t: int(np.searchsorted(des.times, t)) for t in (5000.0, 9000.0)}
    assert (des.alive[:, 0] == 30).all() and (des.alive[:, at[5000.0]] < 30).all()
    assert (des.alive[:, at[9000.0]] == des.alive[:, at[5000.0]] + 6).all()
    ode = simulate_ode(sc)      # the K-task slot chain takes swarm events too
    assert ode.alive[0, 0] == 30 and ode.alive[0, -1] == pytest.approx(
        des.alive[:, -1].mean(), abs=2.5)
    with pytest.raises(ValueError, match="closure='urn' for 3 tasks"):
        simulate_ode(sc, closure="urn")


def test_weights_move_the_fixed_point_to_the_target() -> None:
    """Weights (2, 1) on the paper's shares: the ODE's fixed point lands near T_red =
    2P / (2P + 1 - P), and within 0.03 of its own DES (8 runs)."""
    sc = Scenario.paper(10)
    sc.tasks.weights = [2.0, 1.0]
    sc.run.duration = 9000.0
    sc.schedule.events = [ProportionChange(4500.0, [0.5, 0.5])]
    ode = simulate_ode(sc)
    des = simulate_des(sc, runs=8, seed=2)
    for k, p in enumerate((0.3, 0.5)):
        s_o = metrics.phase_stats(ode)[k]
        s_d = metrics.phase_stats(des)[k]
        target = 2 * p / (2 * p + 1 - p)
        assert s_o["target"]["red"] == pytest.approx(target)
        assert abs(s_o["robot_fraction_mean"]["red"] - target) < 0.05
        assert abs(s_o["robot_fraction_mean"]["red"] - s_d["robot_fraction_mean"]["red"]) < 0.03
    # and it really moved: the unweighted fixed point is ~0.34, the weighted target 0.46
    plain = simulate_ode(Scenario.paper(10).with_run(None, None, None))
    assert metrics.phase_stats(plain)[0]["robot_fraction_mean"]["red"] < 0.38


def test_custom_rule_at_the_well_mixed_levels() -> None:
    name = rule.register_rule("test-linear-half", lambda r, t: 0.5 * np.clip(
        np.asarray(r, float) - np.asarray(t, float), 0.0, 1.0))
    try:
        sc = Scenario.paper(10)
        sc.controller.rule = name
        sc.run.duration = 6000.0
        sc.schedule.events = []
        des = simulate_des(sc, runs=6, seed=4)
        ode = simulate_ode(sc)
        d, o = last_quarter(des)[0], last_quarter(ode)[0]
        assert abs(d - o) < 0.03 and abs(d - 0.3) < 0.08
        # fewer switches than the paper's rule (it halves the linear response)
        base = simulate_des(Scenario.paper(10).with_run(6, 4, None), runs=6, seed=4)
        assert des.switches.sum() < base.switches[:, :120].sum()
        k3 = three_tasks(10, 4000.0)
        k3.controller.rule = name
        assert np.all(np.abs(last_quarter(simulate_des(k3, runs=3, seed=1))
                             - last_quarter(simulate_ode(k3))) < 0.05)
    finally:
        rule.RULES.pop(name, None)


def test_ode_tables_unchanged_for_the_default_rule() -> None:
    """Equal weights that are not 1 and the explicit default: the same numbers as no
    weights (the rule sees the same shares)."""
    sc = Scenario.paper(10)
    sc.run.duration = 3000.0
    sc.schedule.events = []
    a = simulate_ode(sc)
    sc.tasks.weights = [3.0, 3.0]
    b = simulate_ode(sc)
    assert np.array_equal(a.robot_fraction, b.robot_fraction)
    assert math.isfinite(float(a.switches.sum()))


def test_figures_and_compare_for_three_tasks(tmp_path) -> None:
    """Fig. 1 draws one target and one robot line per task in the task's colour; the compare
    plot is written; the RMS over every task's share is the documented formula, and at K = 2
    it is the red share's."""
    from matplotlib.colors import to_rgba

    from lmms import plots
    from lmms.studies import compare as cmp_

    sc = three_tasks(10, 1500.0)
    sc.tasks.colours = ["#aa0000", "#00aa00", "#0000aa"]
    des = simulate_des(sc, runs=2, seed=1)
    ode = simulate_ode(sc)
    fig = plots.build_fig1([des])
    ax = fig.axes[0]
    colours = {to_rgba(c) for c in sc.tasks.colours}
    assert {to_rgba(line.get_color()) for line in ax.get_lines()} >= colours
    assert len([x for x in ax.get_legend().get_texts() if "target" in x.get_text()]) == 3
    path = cmp_.plot_compare({"des": des, "ode": ode}, tmp_path / "compare.png")
    assert path.stat().st_size > 1000
    d = des.robot_fraction.mean(axis=0) - ode.robot_fraction[0]
    assert cmp_.rms_difference(des, ode) == pytest.approx(float(np.sqrt(np.mean(d * d))))
    s2 = Scenario.paper(10)
    s2.run.duration, s2.schedule.events = 1500.0, []
    a, b = simulate_des(s2, runs=2, seed=1), simulate_ode(s2)
    d2 = a.robot_fraction.mean(axis=0) - b.robot_fraction[0]
    assert cmp_.rms_difference(a, b) == pytest.approx(float(np.sqrt(np.mean(d2 * d2))))
    summary = metrics.phase_stats(des)[0]
    assert set(summary["robot_fraction_mean"]) == {"red", "green", "blue"}

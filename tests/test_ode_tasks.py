"""The mean-field chain for K > 2 tasks under the slot closure (lmms.models.ode.chain_k):
at K = 2 it is the two-task chain; at K = 3 it switches and divides like the DES, with and
without swarm events (fixed seeds; tolerances from the DES's standard errors)."""

from __future__ import annotations

import numpy as np
import pytest

from lmms.models.common import ObservationModel
from lmms.models.des import simulate_des
from lmms.models.ode import simulate_ode
from lmms.models.ode.chain_k import SlotChainK, run_chain_k
from lmms.models.ode.run import FF_RATE, FF_SHARE, run_chain
from lmms.scenario import AddRobots, FailRobots, ProportionChange, Scenario


def _three(h: int = 10, duration: float = 6000.0) -> Scenario:
    """examples/three_tasks.toml at a shorter run: 30 robots, 75 pucks in 472.5 m^2."""
    sc = Scenario.paper(h)
    sc.tasks.names = ["red", "green", "blue"]
    sc.robots.count, sc.pucks.count, sc.arena.area = 30, 75, 472.5
    sc.robots.initial_fractions = [1 / 3, 1 / 3, 1 / 3]
    sc.tasks.initial_puck_fractions = [0.2, 0.3, 0.5]
    sc.schedule.events = [ProportionChange(duration / 2, [0.5, 0.2, 0.3])]
    sc.run.duration = duration
    return sc


def _per_hour(r, hours: float) -> np.ndarray:
    """Switches per robot-hour per run."""
    return r.switches.sum(axis=1) / np.asarray(r.alive, dtype=float).mean(axis=1) / hours


def test_at_two_tasks_it_is_the_two_task_chain() -> None:
    """At K = 2 the split is exact (the other colour's count is ``L - a``): the K-task chain
    is the two-task chain with ``coupling="fixed"`` (on the full grid, where the two-task
    chain's window drops mass it pushes past its margin: ~1e-5)."""
    sc = Scenario.paper(10)
    sc.run.duration = 3000.0
    sc.schedule.events = [ProportionChange(1000.0, [0.8, 0.2]),
                          ProportionChange(2000.0, [0.5, 0.5])]
    om = ObservationModel.from_scenario(sc)
    _, n2, c2, _, _ = run_chain(sc, om, coupling="fixed", fast_forward=False)
    _, xk, ck, _, spread = run_chain_k(sc, om, coupling="fixed", fast_forward=False)
    assert spread == ([0.0, 0.0], [1.0, 1.0])
    assert np.abs(n2 - xk[:, 0]).max() < 1e-4
    assert ck[-1] == pytest.approx(c2[-1], rel=2e-4)
    np.testing.assert_allclose(xk.sum(axis=1), 1.0, atol=1e-12)


def test_three_tasks_fast_forward_is_stepping_on(monkeypatch: pytest.MonkeyPatch) -> None:
    """Where the K-task chain has settled, repeating its fixed point up to the next change
    gives every task's share within 1e-3 and the switches within 1 % of stepping every
    observation (twice :data:`~lmms.models.ode.run.FF_SHARE`, ``FF_RATE``), in fewer than
    half the steps."""
    sc = _three(10, 4000.0)
    om = ObservationModel.from_scenario(sc)
    counted: list[int] = []
    orig = SlotChainK.step

    def step(self: SlotChainK, j: int) -> None:
        counted.append(j)
        orig(self, j)

    monkeypatch.setattr(SlotChainK, "step", step)
    _, x_ff, c_ff, _, _ = run_chain_k(sc, om, coupling="fixed")
    n_ff = len(counted)
    _, x_all, c_all, _, _ = run_chain_k(sc, om, coupling="fixed", fast_forward=False)
    assert len(counted) - n_ff == len(x_all) - 1
    assert n_ff < 0.5 * (len(x_all) - 1)
    assert x_ff.shape == x_all.shape
    assert np.abs(x_ff - x_all).max() < 2 * FF_SHARE
    assert abs(c_ff[-1] / c_all[-1] - 1) < 2 * FF_RATE


def test_three_tasks_switch_and_divide_like_the_des() -> None:
    """Three tasks, one change of the puck shares: the slot chain's switching rate within
    8 % plus 3 standard errors of the DES's, and the mean shares within an RMS of 0.03; with
    a total fixed at ``N x_s`` (no spread of the others) it switches less, the urn
    own-count chain (``closure="urn"``) less still."""
    sc = _three()
    hours = sc.run.duration / 3600.0
    d = simulate_des(sc, runs=6, seed=2)
    per = _per_hour(d, hours)
    se = per.std(ddof=1) / np.sqrt(len(per))
    o = simulate_ode(sc)
    fixed = simulate_ode(sc, coupling="fixed")
    u = simulate_ode(sc, closure="urn")
    rate = float(_per_hour(o, hours)[0])
    assert abs(rate - per.mean()) < 0.08 * per.mean() + 3 * se
    assert all(0.0 < x < 1.0 for x in o.meta["others_kappa"])      # regulated counts
    assert float(_per_hour(u, hours)[0]) < float(_per_hour(fixed, hours)[0]) < rate
    rms = float(np.sqrt(np.mean((o.robot_fraction[0] - d.robot_fraction.mean(axis=0)) ** 2)))
    assert rms < 0.03
    np.testing.assert_allclose(o.robot_fraction[0].sum(axis=1), 1.0, atol=1e-9)


def test_three_tasks_take_failures_and_additions() -> None:
    """A failure of one task and an addition on random tasks at K = 3: the expected alive
    count follows the DES's mean, the shares stay a distribution, and they follow the DES's
    to an RMS of 0.04."""
    sc = _three()
    sc.schedule.events = sorted(sc.schedule.events + [
        FailRobots(1500.0, fraction=0.3, task="blue"),
        AddRobots(4500.0, count=8, task="random")], key=lambda e: e.time)
    d = simulate_des(sc, runs=6, seed=4)
    o = simulate_ode(sc)
    np.testing.assert_allclose(o.alive[0], d.alive.mean(axis=0), atol=1.5)
    f = o.robot_fraction[0]
    assert np.all(f >= 0) and np.allclose(f.sum(axis=1), 1.0, atol=1e-9)
    rms = float(np.sqrt(np.mean((f - d.robot_fraction.mean(axis=0)) ** 2)))
    assert rms < 0.04

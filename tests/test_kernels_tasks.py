"""Issue 10 in the kernels: the generalised decision (K tasks, weights, tabulated rules) draw
for draw against lmms.rule and the counter-based draws of lmms.kernels.rng, on hand-placed
worlds; and the three-task swarm settling near its targets (statistical).

Each environment is one case: robot 0 observes a cone of known puck and robot colours (its
histories, 30 wide, are empty before), then decides. The tick is chosen so that the leave draw
``u = uniform_np(seed, run, 0, t, OBSERVE_SWITCH)`` lies clearly below (or above) the leave
probability and, for K > 2, the destination draw ``OBSERVE_TARGET`` lies clearly inside one
deficit's slice of ``[0, total deficit)``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from lmms import rule
from lmms.scenario import Scenario

F = np.float32


def _scenario(k: int, weights=None, rule_name: str = "jones2003") -> Scenario:
    sc = Scenario.paper(30)
    sc.robots.count = 22
    sc.pucks.count = 40
    sc.schedule.events = []
    sc.run.duration = 100.0
    if k > 2:
        sc.tasks.names = [f"t{i}" for i in range(k)]
        sc.tasks.initial_puck_fractions = [1.0 / k] * (k - 1) + [1.0 - (k - 1) / k]
        sc.robots.initial_fractions = list(sc.tasks.initial_puck_fractions)
    if weights is not None:
        sc.tasks.weights = list(weights)
    sc.controller.rule = rule_name
    return sc


def _spots(n: int, r0: float, angle0: float):
    out = []
    for j in range(n):
        a = math.radians(angle0 + 48.0 * ((j * 0.618 + 0.3) % 1.0) - 24.0)
        r = r0 + 2.8 * (j + 0.5) / max(n, 1)
        out.append((r * math.cos(a), r * math.sin(a)))
    return out


def _blank(w) -> dict:
    st = w.state()
    st.pop("heading")
    st["alive"][:] = 0
    st["ptype"][:] = -1
    for key in ("px", "py", "rx", "ry", "hs", "odo", "wrate"):
        st[key][:] = 0.0
    st["hc"][:] = 1.0
    for key in ("tick", "avoid_dir", "wphase", "task"):
        st[key][:] = 0
    st["wtimer"][:] = 100.0
    st["last_obs"][:] = -1
    return st


def _expected(task, pc, rc, weights, rule_name, k):
    """(leave probability, deficits) as the kernel computes them (float32)."""
    pc, rc = np.asarray(pc), np.asarray(rc)
    lp, lr = int(pc.sum()), int(rc.sum())
    w = [F(x) for x in (weights or [1.0] * k)]
    uniform = rule.is_uniform(weights)
    if uniform:
        t = [F(pc[j]) / F(lp) for j in range(k)]
    else:
        tot = F(0.0)
        for j in range(k):
            tot = F(tot + w[j] * F(pc[j]))
        t = [F(w[j] * F(pc[j])) / tot for j in range(k)]
    r_own = F(rc[task]) / F(lr)
    if rule_name == rule.DEFAULT_RULE:
        p_own = t[task]
        prob = (r_own - p_own) * (F(1.0) - p_own) if r_own > p_own else F(0.0)
    else:
        values, _ = rule.share_grid(30)
        tab = rule.rule_table(rule_name, 30, 30, None if uniform else weights)
        _, idx = rule.share_grid(30)
        prob = F(tab[task if not uniform else 0, idx[lr, rc[task]], idx[lp, pc[task]]])
    inv = F(1.0) / F(lr)
    d = [F(0.0) if j == task else max(F(t[j] - F(rc[j]) * inv), F(0.0)) for j in range(k)]
    return prob, d


def _choose(u2, d, task, k):
    tot = F(0.0)
    for j in range(k):
        if j != task:
            tot = F(tot + d[j])
    if tot <= 0:
        m = min(k - 2, int(F(u2) * F(k - 1)))
        return (task + 1 + m) % k, True
    x = F(F(u2) * tot)
    acc = F(0.0)
    for j in range(k):
        if j != task and d[j] > 0:
            lo = acc
            acc = F(acc + d[j])
            if x < acc:
                clear = (x - lo) > 1e-4 and (acc - x) > 1e-4
                return j, clear
    return None, False


#: (task, puck counts per type, robot counts per type) per case, K = 3 and 4.
CASES = {
    3: [(0, (2, 5, 6), (6, 2, 1)), (1, (4, 1, 8), (1, 5, 2)), (2, (6, 6, 1), (0, 1, 4)),
        (0, (1, 1, 1), (3, 0, 0)), (1, (3, 0, 9), (2, 6, 1)), (2, (5, 4, 3), (2, 2, 7))],
    4: [(0, (1, 3, 4, 2), (5, 1, 1, 1)), (3, (2, 2, 2, 2), (0, 1, 0, 6)),
        (2, (4, 0, 1, 5), (1, 2, 6, 0))],
}


def _run_cases(k, weights, rule_name, want_switch=True):
    from lmms.kernels import rng
    from lmms.kernels.world import World

    cases = CASES[k]
    sc = _scenario(k, weights, rule_name)
    w = World(sc, len(cases), seed=11)
    try:
        st = _blank(w)
        expect, n_sw = [], 0
        t_all = np.arange(4000)
        for e, (task, pc, rc) in enumerate(cases):
            st["alive"][e, 0], st["task"][e, 0], st["odo"][e, 0] = 1, task, 2.5
            ptypes = [j for j in range(k) for _ in range(pc[j])]
            rtasks = [j for j in range(k) for _ in range(rc[j])]
            for p, (x, y) in enumerate(_spots(len(ptypes), 0.8, 3.0)):
                st["px"][e, p], st["py"][e, p], st["ptype"][e, p] = x, y, ptypes[p]
            for i, (x, y) in enumerate(_spots(len(rtasks), 1.6, -3.0)):
                st["alive"][e, 1 + i], st["task"][e, 1 + i] = 1, rtasks[i]
                st["rx"][e, 1 + i], st["ry"][e, 1 + i] = x, y
            prob, d = _expected(task, pc, rc, weights, rule_name, k)
            ref, _ = rule.decision(rc, pc, task, rule=rule_name, weights=weights)
            assert float(prob) == pytest.approx(ref, abs=1e-6)
            u1 = rng.uniform_np(11, e, 0, t_all, rng.OBSERVE_SWITCH)
            u2 = rng.uniform_np(11, e, 0, t_all, rng.OBSERVE_TARGET)
            tick = None
            for t in t_all:
                if want_switch and prob > 0 and u1[t] < prob - 1e-4:
                    j, clear = _choose(u2[t], d, task, k)
                    if clear and j not in [x for x, _ in expect[-1:]]:
                        tick, dest = int(t), j
                        break
                if not want_switch and u1[t] > prob + 1e-4:
                    tick, dest = int(t), task
                    break
            assert tick is not None
            st["tick"][e] = tick
            expect.append((dest, tick))
            n_sw += dest != task
        w.load_state(st)
        w.clear()
        w.advance(1)
        h = w.histories()
        for e, (_task, pc, rc) in enumerate(cases):
            assert h["ph_cnt"][e, 0].tolist() == list(pc)
            assert h["rh_cnt"][e, 0].tolist() == list(rc)
        assert w.state()["task"][:, 0].tolist() == [d for d, _ in expect]
        assert int(w.metrics()["switches"].sum()) == n_sw
        return [d for d, _ in expect]
    finally:
        w.close()


@pytest.mark.parametrize("k,weights,rule_name", [
    (3, None, "jones2003"), (4, None, "jones2003"), (3, [2.0, 1.0, 0.5], "jones2003"),
    (3, None, "linear"), (3, None, "threshold")])
def test_k_task_decision_draw_for_draw(ti_runtime, k, weights, rule_name) -> None:
    dest = _run_cases(k, weights, rule_name)
    tasks = [c[0] for c in CASES[k]]
    assert all(d != t for d, t in zip(dest, tasks, strict=True))


def test_k_task_stay_draw_for_draw(ti_runtime) -> None:
    dest = _run_cases(3, None, "jones2003", want_switch=False)
    assert dest == [c[0] for c in CASES[3]]


def test_tabulated_two_task_weighted_rule_draw_for_draw(ti_runtime) -> None:
    """K = 2, unequal weights, a tabulated rule: one table row per own task."""
    from lmms.kernels import rng
    from lmms.kernels.world import World

    sc = _scenario(2, [2.0, 1.0], "linear")
    cases = [(0, (3, 9), (8, 2)), (1, (8, 2), (3, 9))]
    w = World(sc, len(cases), seed=3)
    try:
        st = _blank(w)
        expect = []
        for e, (task, pc, rc) in enumerate(cases):
            st["alive"][e, 0], st["task"][e, 0], st["odo"][e, 0] = 1, task, 2.5
            for p, (x, y) in enumerate(_spots(sum(pc), 0.8, 3.0)):
                st["px"][e, p], st["py"][e, p] = x, y
                st["ptype"][e, p] = 0 if p < pc[0] else 1
            for i, (x, y) in enumerate(_spots(sum(rc), 1.6, -3.0)):
                st["alive"][e, 1 + i], st["task"][e, 1 + i] = 1, 0 if i < rc[0] else 1
                st["rx"][e, 1 + i], st["ry"][e, 1 + i] = x, y
            ref, _ = rule.decision(rc, pc, task, rule="linear", weights=[2.0, 1.0])
            assert ref > 0.05
            u1 = rng.uniform_np(3, e, 0, np.arange(2000), rng.OBSERVE_SWITCH)
            tick = int(np.flatnonzero(u1 < ref - 1e-4)[0])
            st["tick"][e] = tick
            expect.append(1 - task)
        w.load_state(st)
        w.clear()
        w.advance(1)
        assert w.state()["task"][:, 0].tolist() == expect
    finally:
        w.close()


def test_unsupported_tabulated_weighted_k3_is_refused(ti_runtime) -> None:
    from lmms.kernels.world import World

    with pytest.raises(ValueError, match="K = 2"):
        World(_scenario(3, [2.0, 1.0, 1.0], "linear"), 1)


def test_three_tasks_embodied_settles_near_targets(ti_runtime) -> None:
    """The three-task swarm (shares 0.2 / 0.3 / 0.5, H = 10, 6 runs x 4000 s): every task's
    last-quarter share within 0.07 of its target (measured gap ~0.03 toward the even split;
    SE of 6 runs ~0.01), and the shares of every sample sum to 1."""
    from lmms.runner import simulate

    sc = _scenario(3)
    sc.controller.puck_history = sc.controller.robot_history = 10
    sc.arena.area = 315.0 * 1.5
    sc.robots.count, sc.pucks.count = 30, 75
    sc.tasks.initial_puck_fractions = [0.2, 0.3, 0.5]
    sc.robots.initial_fractions = [1 / 3, 1 / 3, 1 / 3]
    sc.run.duration, sc.run.runs = 4000.0, 6
    # 201 samples and 40 switch windows: the small worlds' 256 and 64 slots, so this runs on
    # the engine of the K = 3 draw-for-draw test (the defaults, 401 and 80, would need a
    # larger size class: an engine of its own)
    sc.run.sample_interval, sc.run.switch_window = 20.0, 100.0
    res = simulate(sc, progress=False)
    rf = np.asarray(res.robot_fraction)
    assert np.allclose(rf.sum(axis=2), 1.0)
    m = res.times >= 3000.0
    got = rf[:, m, :].mean(axis=(0, 1))
    assert np.all(np.abs(got - [0.2, 0.3, 0.5]) < 0.07), got
    assert res.switches.sum() > 0


def test_custom_rule_runs_in_the_kernels_and_matches_the_des(ti_runtime, monkeypatch) -> None:
    """A rule registered in this process runs at the embodied level (tabulated; spawned
    workers get the table) and settles where the DES puts it (4 + 8 runs x 4000 s, H = 10:
    SE of the difference ~0.015; the levels' gap ~0.02)."""
    from lmms import runner
    from lmms.models.des import simulate_des
    from lmms.runner import simulate

    monkeypatch.setattr(runner, "SPLIT_MIN_ENV_TICKS", 0)   # two spawned workers
    name = rule.register_rule("test-kernel-sqrt", lambda r, t: np.where(
        np.asarray(r) > np.asarray(t),
        np.sqrt(np.clip(np.asarray(r, float) - t, 0, 1)) * (1.0 - np.asarray(t, float)), 0.0))
    try:
        sc = Scenario.paper(10)
        sc.controller.rule = name
        sc.schedule.events = []
        sc.run.duration, sc.run.runs, sc.run.threads = 4000.0, 4, 2
        emb = simulate(sc, progress=False)
        des = simulate_des(sc, runs=8, seed=9)
        m = emb.times >= 3000.0
        e_red = float(np.asarray(emb.robot_fraction)[:, m, 0].mean())
        d_red = float(np.asarray(des.robot_fraction)[:, m, 0].mean())
        assert abs(e_red - d_red) < 0.06, (e_red, d_red)
        assert abs(e_red - 0.3) < 0.1
    finally:
        rule.RULES.pop(name, None)

"""World-side perturbations (robot failures and additions, puck count changes): hand-placed
checks of what a stopped, removed or added robot is to the others, counts and legality after
each operation, and both drivers bit-identical through a perturbed run."""

import numpy as np
import pytest

from lmms.scenario import Scenario


def small_scenario(robots=3, pucks=4) -> Scenario:
    sc = Scenario.paper(history=5)
    sc.robots.count = robots
    sc.pucks.count = pucks
    sc.run.duration = 200.0
    sc.schedule.events = []
    return sc


@pytest.fixture
def probe(ti_runtime):
    """4 environments, 3 robots and 4 puck slots, for hand-placed cases."""
    from lmms.kernels.world import World

    w = World(small_scenario(), 4, seed=3)
    w.reset()
    yield w
    w.close()


def blank(w):
    st = w.state()
    st["alive"][:] = 0
    st["ptype"][:] = -1
    st["odo"][:] = 0.0
    st["tick"][:] = 0
    st["avoid_dir"][:] = 0
    st["wphase"][:] = 0
    st["wtimer"][:] = 100.0  # wandering goes straight ahead
    st["wrate"][:] = 0.0
    st["last_obs"][:] = -1
    st["rx"][:] = np.array([-5.0, 5.0, 0.0])
    st["ry"][:] = -5.0
    st["hc"][:] = 1.0
    st["hs"][:] = 0.0
    st["task"][:] = 0
    st.pop("heading")
    return st


def test_stopped_robot_is_an_echo_but_no_beacon(probe):
    """Robot 0 observes with robot 1 0.8 m ahead: ACTIVE, robot 1 enters its robot history
    and its sonar echoes (Avoiding); STOPPED, the sonar still echoes, the camera sees
    nothing, and robot 1 does not move; removed (GONE), neither."""
    from lmms.kernels.world import ACTIVE, AVOIDING, GONE, STOPPED

    w = probe
    st = blank(w)
    for e, status in enumerate([ACTIVE, STOPPED, GONE]):
        st["alive"][e, 0] = ACTIVE
        st["rx"][e, 0], st["ry"][e, 0] = 0.0, 0.0
        st["odo"][e, 0] = 2.5  # observes in the next tick
        st["alive"][e, 1] = status
        st["rx"][e, 1], st["ry"][e, 1] = 0.8 + 2 * w.RR, 0.0
        st["hc"][e, 1], st["hs"][e, 1] = 0.0, 1.0  # facing away from robot 0's path
    w.load_state(st)
    w.clear()
    before = w.state()
    w.advance(1)
    after = w.state()
    h = w.histories()
    assert h["rh_len"][0, 0] == 1 and h["rh_len"][1, 0] == 0 and h["rh_len"][2, 0] == 0
    assert after["beh"][0, 0] == AVOIDING and after["beh"][1, 0] == AVOIDING
    assert after["beh"][2, 0] != AVOIDING
    assert after["rx"][1, 1] == before["rx"][1, 1] and after["ry"][1, 1] == before["ry"][1, 1]
    assert after["hc"][0, 1] != before["hc"][0, 1]  # the active one acted (turned away)
    assert after["hc"][1, 1] == before["hc"][1, 1]  # the stopped one did not
    m = w.metrics()
    assert list(m["alive"][:3, 0]) == [2, 1, 1]  # counts are over ACTIVE robots


def test_stopped_robot_blocks_removed_robot_does_not(probe):
    """A robot heading at a STOPPED robot just ahead hears it and stays put (avoids); a
    removed one is not there: it drives on through the spot."""
    from lmms.kernels.world import ACTIVE, GONE, STOPPED

    w = probe
    st = blank(w)
    for e, status in enumerate([STOPPED, GONE]):
        st["alive"][e, 0] = ACTIVE
        st["rx"][e, 0], st["ry"][e, 0] = 0.0, 0.0
        st["alive"][e, 1] = status
        st["rx"][e, 1], st["ry"][e, 1] = 2 * w.RR + 0.01, 0.0
    w.load_state(st)
    w.clear()
    w.advance(30)
    st2 = w.state()
    # with the robot in its way, robot 0 turns in place (or stalls) and does not advance
    assert st2["rx"][0, 0] < 0.02
    assert st2["rx"][1, 0] > 0.5  # nothing there: it wanders straight on


def test_fail_add_and_puck_count_keep_the_world_legal(ti_runtime):
    """After failures, additions and puck count changes, under both drivers: the counts are
    as asked, new robots have empty histories and sit clear of every body and puck, pucks
    keep the wall clearance and their type shares, and both drivers stay bit-identical."""
    from lmms.kernels.world import ACTIVE, GONE, STOPPED, World

    sc = small_scenario(robots=20, pucks=50)
    out = {}
    for driver in ("env", "robot"):
        w = World(sc, 2, seed=5, driver=driver, robot_capacity=30, puck_capacity=90)
        try:
            w.reset()
            st0 = w.state()
            assert (st0["alive"] == ACTIVE).sum(1).tolist() == [20, 20]
            assert (st0["alive"][:, 20:] == GONE).all() and (st0["ptype"][:, 50:] == -1).all()
            w.advance(300)
            g = np.random.default_rng(11)
            w.fail_robots(0, [1, 2, 3, 4], "stop")
            w.fail_robots(1, [5, 6], "remove")
            with pytest.raises(ValueError, match="only active"):
                w.fail_robots(1, [5], "stop")
            new = w.add_robots(0, [0] * 6 + [1] * 4, g)
            assert list(new) == list(range(20, 30))
            with pytest.raises(ValueError, match="no room"):
                w.add_robots(0, [0], g)
            w.set_puck_count(0, 80, g)
            w.set_puck_count(1, 20, g)
            st = w.state()
            h = w.histories()
            assert (h["ph_len"][0, new] == 0).all() and (h["rh_len"][0, new] == 0).all()
            assert (st["alive"] == ACTIVE).sum(1).tolist() == [26, 18]
            assert (st["alive"] == STOPPED).sum(1).tolist() == [4, 0]
            types = st["ptype"]
            assert (types[0] >= 0).sum() == 80 and (types[1] >= 0).sum() == 20
            # 30 % red kept: 24 of 80, 6 of 20
            assert (types[0] == 0).sum() == 24 and (types[1] == 0).sum() == 6
            lim = w.puck_lim + 1e-5
            for e in range(2):
                body = st["alive"][e] != GONE
                bx, by = st["rx"][e, body], st["ry"][e, body]
                d = np.hypot(bx[:, None] - bx[None, :], by[:, None] - by[None, :])
                np.fill_diagonal(d, np.inf)
                assert d.min() >= 2 * w.RR - 1e-5
                keep = types[e] >= 0
                qx, qy = st["px"][e, keep], st["py"][e, keep]
                assert (np.hypot(qx, qy) <= lim).all()
                dq = np.hypot(qx[:, None] - bx[None, :], qy[:, None] - by[None, :])
                assert dq.min() >= w.RR + w.PR - 1e-5
            w.advance(700)
            m = w.metrics()
            out[driver] = (w.state(), w.histories(), m)
            assert m["alive"][0, 10] == 26 and m["alive"][1, 10] == 18
            assert m["pucks"][0, 10].sum() == 80 and m["pucks"][1, 10].sum() == 20
        finally:
            w.close()
    a, b = out["env"], out["robot"]
    for part in range(3):
        for k in a[part]:
            np.testing.assert_array_equal(a[part][k], b[part][k], err_msg=k)


def test_robots_added_together_do_not_overlap_each_other(ti_runtime):
    """Regression (found by tests/test_invariants.py): the new robots were placed clear of
    the robots already there but not of each other; in a crowded arena some overlapped."""
    from lmms.kernels.world import GONE, World

    sc = small_scenario(robots=5, pucks=10)
    sc.arena.area = 12.0
    sc.pucks.wall_clearance = 0.0
    w = World(sc, 1, seed=3, robot_capacity=40)
    try:
        w.reset()
        w.add_robots(0, [0] * 35, np.random.default_rng(1))
        st = w.state()
        body = st["alive"][0] != GONE
        x, y = st["rx"][0, body].astype(float), st["ry"][0, body].astype(float)
        d = np.hypot(x[:, None] - x[None, :], y[:, None] - y[None, :])
        np.fill_diagonal(d, np.inf)
        assert body.sum() == 40 and d.min() >= 2 * w.RR - 1e-5
    finally:
        w.close()


def test_default_capacity_is_the_scenario_count(ti_runtime):
    from lmms.kernels.world import World

    sc = small_scenario(robots=7, pucks=9)
    w = World(sc, 1, robot_capacity=3, puck_capacity=2)
    try:
        assert (w.N, w.P) == (7, 9)
    finally:
        w.close()

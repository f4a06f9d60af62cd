"""The robot-parallel driver (grids, one tick per launch, robots re-sorted in memory) gives
bit-identical results to the env-parallel driver (brute force, many ticks per launch)."""

import numpy as np
import pytest

from lmms.scenario import ProportionChange, Scenario


def crowded(n_robots: int, area: float, seed_events=True) -> Scenario:
    sc = Scenario.paper(history=7)
    sc.robots.count = n_robots
    sc.pucks.count = int(2.5 * n_robots)
    sc.arena.area = area
    sc.controller.robot_history = 4  # different lengths exercise both rings separately
    sc.run.duration = 200.0
    sc.schedule.events = [ProportionChange(100.0, [0.8, 0.2])] if seed_events else []
    return sc


def both_drivers(sc, seed: int, grid_serial: bool) -> dict:
    """Two-environment worlds of each driver; the robot driver in the mode asked for."""
    from lmms.kernels.world import World

    env, robot = World.side_by_side(dict(sc=sc, n_envs=2, seed=seed, driver="env"),
                                    dict(sc=sc, n_envs=2, seed=seed, driver="robot",
                                         grid_serial=grid_serial))
    return {"env": env, "robot": robot}


def assert_same(a: dict, b: dict, *where) -> None:
    """Every array of ``a`` equals the one of ``b`` under its key, bit for bit (``where``
    labels a failure, with the key)."""
    for k in a:
        assert np.array_equal(a[k], b[k]), (*where, k)


@pytest.mark.parametrize("grid_serial", [False, True])
@pytest.mark.parametrize("n_robots,area,seed", [(20, 315.0, 3), (60, 315.0, 8)])
def test_env_and_robot_drivers_identical(ti_runtime, n_robots, area, seed, grid_serial):
    """Both modes of the robot driver (parallel per tick; grid-serial, many ticks per launch)
    give the env driver's state, histories and metrics bit for bit."""
    from lmms.runner import recolour

    sc = crowded(n_robots, area)
    worlds = both_drivers(sc, seed, grid_serial)
    assert worlds["robot"].grid_serial is grid_serial
    try:
        for w in worlds.values():
            w.reset()
        for chunk in range(4):
            for w in worlds.values():
                w.advance(250)  # crosses several spatial re-sorts of the robot driver
                if chunk == 1:
                    recolour(w, [0.8, 0.2], event_index=0)
            a, b = worlds["env"].state(), worlds["robot"].state()
            assert_same(a, b, chunk)
        ha, hb = worlds["env"].histories(), worlds["robot"].histories()
        assert_same(ha, hb)
        ma, mb = worlds["env"].metrics(), worlds["robot"].metrics()
        assert_same(ma, mb)
        assert ma["obs"].sum() > 0 and ma["collected"].sum() > 0 and ma["switches"].sum() > 0
    finally:
        for w in worlds.values():
            w.close()


def test_robot_driver_parallel_grid_scan_identical(ti_runtime, monkeypatch):
    """The robot grid's parallel prefix sum (grids of more than ``serial_scan_max_cells``
    cells: 10^4 robots and up; its scatter counts each cell back down to zero) gives the env
    driver's results bit for bit; forced here on a small world."""
    from lmms.kernels.world import World

    monkeypatch.setattr(World, "serial_scan_max_cells", 0)
    sc = crowded(60, 315.0)
    worlds = both_drivers(sc, 8, False)
    try:
        assert not worlds["robot"].serial_scan
        for w in worlds.values():
            w.reset()
        for chunk in range(3):
            for w in worlds.values():
                w.advance(250)
            a, b = worlds["env"].state(), worlds["robot"].state()
            assert_same(a, b, chunk)
        ma, mb = worlds["env"].metrics(), worlds["robot"].metrics()
        assert_same(ma, mb)
        assert ma["collected"].sum() > 0
    finally:
        for w in worlds.values():
            w.close()


def test_robot_driver_collisions_identical(ti_runtime):
    """With a sonar too short to avoid anything, robots drive into each other and resolve
    refuses many moves; the robot driver's broad phase (``move_free``: no grid scan for a
    robot with no body within ``free_r``) still gives the env driver's results bit for bit."""
    sc = crowded(60, 200.0)
    sc.sensors.sonar_range = 0.02
    worlds = both_drivers(sc, 4, False)
    try:
        refused = 0
        for w in worlds.values():
            w.reset()
        for chunk in range(4):
            for w in worlds.values():
                w.advance(100)
            a, b = worlds["env"].state(), worlds["robot"].state()
            assert_same(a, b, chunk)
            refused += int((a["accept"] == 0).sum())
        assert refused > 20
    finally:
        for w in worlds.values():
            w.close()


@pytest.mark.parametrize("cap", [1, 3])
def test_robot_driver_crowded_observation_ranking_identical(ti_runtime, monkeypatch, cap):
    """An observation with more sightings than ``OBS_CAP`` ranks them by a second pass over
    the candidates instead of in registers; both give the env driver's histories bit for bit
    (cap 1: every observation of two or more objects takes the second pass; cap 3: both
    paths, in one world)."""
    from lmms.kernels.world import World

    monkeypatch.setattr(World, "OBS_CAP", cap)
    sc = crowded(60, 315.0)
    worlds = both_drivers(sc, 5, False)
    try:
        for w in worlds.values():
            w.reset()
        for chunk in range(2):
            for w in worlds.values():
                w.advance(250)
            ha, hb = worlds["env"].histories(), worlds["robot"].histories()
            assert_same(ha, hb, chunk)
        ma = worlds["env"].metrics()
        # crowded enough that many observations hold more sightings than the cap
        assert ma["pseen"].sum() > 3 * ma["obs"].sum()
        assert ma["rseen"].sum() > 1.5 * ma["obs"].sum()
    finally:
        for w in worlds.values():
            w.close()


@pytest.mark.parametrize("grid_serial", [False, True])
def test_robot_driver_overflow_full_sorts_identical(ti_runtime, monkeypatch, grid_serial):
    """With an overflow list of a few pucks the robot driver re-sorts its puck grid inside the
    tick again and again (whenever the list runs full) and still gives the env driver's
    results bit for bit, across spatial re-sorts, a recolouring and a checkpoint-style
    restore in the middle."""
    from lmms.kernels.world import World
    from lmms.runner import recolour

    monkeypatch.setattr(World, "overflow_min", 2)
    sc = crowded(60, 315.0)
    worlds = both_drivers(sc, 5, grid_serial)
    try:
        rw = worlds["robot"]
        assert rw.OL == 4  # max(2, 150 // 32)
        for w in worlds.values():
            w.reset()
        for chunk in range(4):
            for w in worlds.values():
                w.advance(137)
                if chunk == 1:
                    recolour(w, [0.8, 0.2], event_index=0)
            if chunk == 2:
                rw.restore(rw.snapshot())
            a, b = worlds["env"].state(), rw.state()
            assert_same(a, b, chunk)
        ma, mb = worlds["env"].metrics(), rw.metrics()
        assert_same(ma, mb)
        # many more pucks moved than the list holds: the list ran full and was sorted in
        assert ma["collected"].sum(axis=(1, 2)).min() > 3 * rw.OL
        assert (rw.logical(rw.o_n) <= rw.OL).all()
    finally:
        for w in worlds.values():
            w.close()

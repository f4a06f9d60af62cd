"""Whole-world tests of the embodied model: invariants, determinism, schedule, statistics."""

import math

import numpy as np
import pytest

from lmms.scenario import ProportionChange, Scenario


def short_paper(duration=3000.0, history=10) -> Scenario:
    sc = Scenario.paper(history=history)
    sc.run.duration = duration
    sc.schedule.events = [ProportionChange(duration / 2, [0.8, 0.2])]
    return sc


@pytest.fixture
def paper_world(ti_runtime):
    from lmms.kernels.world import World

    w = World(short_paper(), 4, seed=11)
    w.reset()
    yield w
    w.close()


def test_invariants_over_many_ticks(paper_world):
    """Inside the arena, no robot overlaps, constant puck counts per type, alive constant."""
    w = paper_world
    types0 = [np.bincount(t, minlength=2) for t in w.state()["ptype"]]
    for _ in range(30):
        w.advance(100)
        st = w.state()
        r = np.hypot(st["rx"], st["ry"])
        assert (r <= w.R - w.RR + 1e-4).all()
        pr = np.hypot(st["px"], st["py"])
        assert (pr <= w.R - w.PR + 1e-4).all()
        dx = st["rx"][:, :, None] - st["rx"][:, None, :]
        dy = st["ry"][:, :, None] - st["ry"][:, None, :]
        d = np.hypot(dx, dy)
        d[:, np.arange(w.N), np.arange(w.N)] = np.inf
        assert d.min() >= 2 * w.RR - 1e-4
        for e, t in enumerate(st["ptype"]):
            assert (np.bincount(t, minlength=2) == types0[e]).all()
        assert (st["alive"] == 1).all()
        np.testing.assert_allclose(np.hypot(st["hc"], st["hs"]), 1.0, atol=1e-5)
    m = w.metrics()
    assert m["respawn_fail"].sum() == 0
    s = m["robots"][:, :31].sum(-1)
    assert (s == w.N).all()


def test_same_seed_identical_and_seed_matters(ti_runtime):
    from lmms import simulate

    sc = short_paper(duration=1000.0)
    a = simulate(sc, runs=2, seed=5)
    b = simulate(sc, runs=2, seed=5)
    c = simulate(sc, runs=2, seed=6)
    for name in ("robot_fraction", "puck_fraction", "collected", "switches", "observations",
                 "pucks_seen", "robots_seen"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert not np.array_equal(a.collected, c.collected)
    # runs are independent streams: run 0 and run 1 differ
    assert not np.array_equal(a.collected[0], a.collected[1])


def test_schedule_recolours_fewest_pucks(ti_runtime):
    from lmms import simulate

    sc = short_paper(duration=1000.0)
    res = simulate(sc, runs=2, seed=1)
    t = res.times
    # the sample at t = 500 s is the state just before the change scheduled at 500 s
    before = res.puck_fraction[:, t <= 500.0, 0]
    after = res.puck_fraction[:, t > 500.0, 0]
    assert np.allclose(before, 0.3) and np.allclose(after, 0.8)


def test_recolour_plan_changes_the_minimum():
    from lmms.schedule import recolour_plan

    g = np.random.default_rng(0)
    types = np.array([0] * 15 + [1] * 35)
    new = recolour_plan(types, [0.8, 0.2], g)
    assert (new == 0).sum() == 40 and (new != types).sum() == 25
    assert ((types == 0) <= (new == 0)).all()  # no red puck turned green
    new2 = recolour_plan(new, [0.8, 0.2], g)
    assert (new2 == new).all()


def test_user_process_runs_between_chunks(ti_runtime):
    """A SimPy process sees the world at its own times and can change it."""
    from lmms import simulate

    seen = []

    def census(tl):
        while True:
            yield tl.env.timeout(250.0)
            assert tl.tick == round(tl.env.now / tl.scenario.run.dt)
            seen.append((tl.env.now, int(tl.world.state()["tick"][0])))

    sc = short_paper(duration=1000.0)
    simulate(sc, runs=1, seed=2, processes=[census])
    assert seen == [(250.0, 2500), (500.0, 5000), (750.0, 7500), (1000.0, 10000)]


def test_red_share_of_robots_approaches_red_share_of_pucks(ti_runtime):
    """Statistical: with 30 % red pucks the red share of robots, started at 50 %, settles near
    30 %, on the even split's side: the mechanism's known bias (DESIGN.md, modelling notes)
    points toward 0.5, so the band is one-sided. Below the target only 3 standard errors
    across runs are allowed; above it 0.05 for the bias (a few hundredths; measured 0.05-0.06
    over seeds 21-23) plus 3 standard errors."""
    from lmms import simulate

    sc = short_paper(duration=3000.0)
    sc.schedule.events = []
    res = simulate(sc, runs=8, seed=21)
    late = res.times >= 1500.0
    per_run = res.robot_fraction[:, late, 0].mean(axis=1)
    mean = per_run.mean()
    se = per_run.std(ddof=1) / math.sqrt(len(per_run))
    assert 0.3 - 3 * se <= mean <= 0.3 + 0.05 + 3 * se, (mean, se)
    assert mean < 0.5 - 3 * se  # it moved away from the even start toward the target


def test_robot_driver_runs_split_over_worker_processes_identically(ti_runtime, monkeypatch):
    """Several runs of the robot-parallel driver are split over spawned single-threaded
    workers too, with the same result as one process; a single run is never split."""
    from lmms import runner

    sc = short_paper(duration=300.0)
    sc.run.driver = "robot"
    # one process first (too few robot-ticks to split), at the suite's 2 threads (a run at
    # 1 would restart this worker's Taichi program), then split at any size
    b = runner.simulate(sc, runs=3, seed=5, threads=2)
    monkeypatch.setattr(runner, "SPLIT_MIN_ROBOT_TICKS", 0)
    a = runner.simulate(sc, runs=3, seed=5, threads=2)
    assert a.meta["driver"] == b.meta["driver"] == "robot"
    assert a.meta["processes"] == 2 and b.meta["processes"] == 1
    for name in ("robot_fraction", "puck_fraction", "collected", "switches", "observations",
                 "pucks_seen", "robots_seen"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.meta["observation_interval_cv"] == b.meta["observation_interval_cv"]
    assert runner.split_workers(sc.with_run(runs=1), 1, "robot", 2, ()) == 1


def test_split_thresholds_count_the_work_of_each_driver():
    """The env driver's bound counts env-ticks of 20 robots (a larger swarm's tick counts
    N / 20 times), the robot driver's robot-ticks."""
    from lmms import runner

    sc = Scenario.paper()              # 20 robots
    sc.run.duration = 15000.0          # 150 000 ticks x 20 envs = 3e6 env-ticks: split
    assert runner.split_workers(sc, 20, "env", 2, ()) == 2
    assert runner.split_workers(sc, 19, "env", 2, ()) == 1
    sc.robots.count = 2000
    sc.run.duration = 2000.0           # 20 000 ticks x 2 envs x 2 000 robots = 8e7
    assert runner.split_workers(sc, 2, "robot", 2, ()) == 2
    assert runner.split_workers(sc, 2, "env", 2, ()) == 2            # 8e7 / 20 env-ticks
    sc.run.duration = 150.0            # 6e6 robot-ticks: above the robot bound (5e6)
    assert runner.split_workers(sc, 2, "robot", 2, ()) == 2
    assert runner.split_workers(sc, 2, "env", 2, ()) == 1            # 3e5 env-ticks
    sc.run.duration = 100.0            # 4e6 robot-ticks: not worth two start-ups
    assert runner.split_workers(sc, 2, "robot", 2, ()) == 1
    sc.run.duration = 30000.0
    assert runner.split_workers(sc, 4, "robot", 2, ()) == 2          # capped at threads
    assert runner.split_workers(sc, 4, "robot", 1, ()) == 1          # one thread: no split
    assert runner.split_workers(sc, 1, "robot", 2, ()) == 1          # one run: Taichi threads
    assert runner.split_workers(sc, 2, "robot", 2, (lambda tl: iter(()),)) == 1  # processes


def test_split_over_worker_processes_is_identical(ti_runtime, monkeypatch):
    """Environments split over spawned worker processes give the same result as one
    process (every draw is keyed by seed and run id, not by position in a batch)."""
    from lmms import runner

    sc = short_paper(duration=600.0)
    b = runner.simulate(sc, runs=3, seed=4, threads=2)  # too few env-ticks to split
    monkeypatch.setattr(runner, "SPLIT_MIN_ENV_TICKS", 0)
    a = runner.simulate(sc, runs=3, seed=4, threads=2)
    assert a.meta["processes"] == 2 and b.meta["processes"] == 1
    for name in ("robot_fraction", "puck_fraction", "collected", "switches", "observations",
                 "pucks_seen", "robots_seen"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.meta["observation_interval_cv"] == b.meta["observation_interval_cv"]

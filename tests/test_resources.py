"""The resource guard (:mod:`lmms.resources`): exact field bytes, the refusal line, and its
use by every path that builds a world (runner, reproduce, scale, the CLI)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from lmms import resources
from lmms.scenario import (
    AddRobots,
    FailRobots,
    Scenario,
    ScenarioError,
    SetPuckCount,
    puck_capacity,
    robot_capacity,
    validate,
)


def _scenarios() -> list[tuple[str, Scenario]]:
    paper = Scenario.paper()
    crowded = Scenario.paper(30)
    crowded.arena.area = 40.0
    crowded.robots.count = 60
    crowded.pucks.count = 7
    crowded.sensors.camera_range = 2.0
    crowded.run.duration = 990.0
    crowded.run.sample_interval = 3.0
    crowded.run.switch_window = 9.0
    crowded.schedule.events = []
    events = Scenario.paper(17)
    events.controller.robot_history = 5
    events.run.duration = 3000.0
    events.run.dt = 0.05
    events.schedule.events = [FailRobots(500.0, fraction=0.5, mode="remove"),
                              AddRobots(1000.0, 13), SetPuckCount(1500.0, 120)]
    big = Scenario.paper(100)
    big.robots.count = 700
    big.pucks.count = 1750
    big.arena.area = 315.0 * 35
    big.run.duration = 100.0
    big.schedule.events = []
    return [("paper", validate(paper)), ("crowded", validate(crowded)),
            ("events", validate(events)), ("big", validate(big))]


@pytest.mark.parametrize("driver", ["env", "robot"])
@pytest.mark.parametrize("name,sc", _scenarios())
def test_world_bytes_equal_the_fields_the_world_allocates(ti_runtime, name, sc, driver):
    from lmms.kernels.world import World

    E = 3
    hp = np.array([sc.controller.puck_history, 2, 7])
    hr = np.array([sc.controller.robot_history, 3, 1])
    for caps in ((None, None), (robot_capacity(sc), puck_capacity(sc)),
                 (sc.robots.count + 9, sc.pucks.count + 4)):
        w = World(sc, E, puck_histories=hp, robot_histories=hr, driver=driver,
                  robot_capacity=caps[0], puck_capacity=caps[1])
        try:
            expect = w.nbytes()
            fields = {f.name: f for f in resources.world_fields(
                sc, E, int(hp.max()), int(hr.max()), driver, caps[0], caps[1])}
            for f in fields.values():  # and field by field, with the same shapes
                assert tuple(getattr(w, f.name).shape) == f.shape, (name, f.name)
        finally:
            w.close()
        got = resources.world_bytes(sc, E, int(hp.max()), int(hr.max()), driver, *caps)
        assert got == expect, (name, driver, caps)


def test_footprint_counts_the_schedule_capacity_and_every_history_pair():
    sc = _scenarios()[2][1]
    fp = resources.footprint(sc, [(17, 5), (40, 2)], driver="env")
    assert fp.world == resources.world_bytes(sc, 2 * sc.run.runs, 40, 5, "env",
                                             robot_capacity(sc), puck_capacity(sc))
    assert fp.host == resources.host_bytes(sc, 2 * sc.run.runs)
    auto = resources.footprint(sc, [(17, 5), (40, 2)])
    assert auto.world == max(resources.footprint(sc, [(17, 5), (40, 2)], d).world
                             for d in ("env", "robot"))


def test_check_fits_passes_the_paper_and_names_the_fields_to_reduce():
    sc = Scenario.paper()
    assert resources.check_fits(sc, limit=2**30).total < 2**30
    need = resources.footprint(sc, driver="env").total
    with pytest.raises(ScenarioError) as err:
        resources.check_fits(sc, driver="env", limit=need // 3)
    msg = str(err.value)
    assert "\n" not in msg and "30 runs x 20 robots x history 10" in msg
    assert "the limit is" in msg and "run.runs to at most" in msg
    # the value offered fits, one more does not
    runs = int(msg.split("run.runs to at most ")[1].split()[0])
    assert resources.footprint(sc.with_run(runs), driver="env").fits(need // 3)
    assert not resources.footprint(sc.with_run(runs + 1), driver="env").fits(need // 3)


def test_index_limit_is_refused_whatever_the_memory():
    from lmms.kernels.shapes import history_class, size_class

    # the fields hold the size classes' capacities: 30 runs -> 64 environment slots, 20
    # robots -> 64 robot slots, and a history of H entries -> history_class(H) bytes each
    E, N = size_class(30, 1), size_class(20)
    sc = Scenario.paper(600_000)  # 64 x 64 x 600 000 = 2.46e9 > 2**31 - 1
    with pytest.raises(ScenarioError, match=rf"ph_buf {E}x{N}x600000 .*32-bit index") as err:
        resources.check_fits(sc, driver="env", limit=0)
    h = int(str(err.value).split("robot_history to at most ")[1].split()[0])
    assert E * N * history_class(h) <= resources.TAICHI_MAX_ELEMENTS
    assert E * N * history_class(h + 1) > resources.TAICHI_MAX_ELEMENTS
    resources.check_fits(Scenario.paper(500_000), driver="env", limit=0)


def test_simulate_refuses_before_allocating():
    from lmms.runner import simulate

    with pytest.raises(ScenarioError, match="32-bit index"):
        simulate(Scenario.paper(100_000_000), runs=30)


def test_cli_run_with_an_absurd_history_exits_2_with_one_line(tmp_path):
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "lmms.cli", "run", "--history", "100000000",
                        "--quiet", "--out", str(out)], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    assert "controller.puck_history" in p.stderr and "to at most" in p.stderr
    assert not out.exists()


def test_reproduce_and_scale_plan_with_the_same_bytes():
    from lmms.studies import common, reproduce, scale

    sc = common.study_scenario()
    assert reproduce.batch_bytes(sc, [10, 100]) == resources.footprint(
        sc, [(10, 10), (100, 100)], driver="env").total
    with pytest.raises(ScenarioError, match=r"^--robots 20000 \(constant-density\): needs "):
        scale.plan_study([20, 20000], memory_limit=10**7)
    big = scale.scale_scenario(20000)
    need = resources.footprint(big, driver="robot").total
    with pytest.raises(ScenarioError, match=r"--robots 20000 .*run.runs to at most 1\b"):
        scale.plan_study([20, 20000], memory_limit=need - 1)
    assert scale.world_bytes(big, "robot") == resources.footprint(big, driver="robot").world

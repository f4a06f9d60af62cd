"""Schedule events beyond puck shares (issue 9): robot failures, new robots, puck counts.

The spec side (parsing, validation, the bounds on the alive count) and the embodied side (the
runner applies each event to every run with keyed random choices). The well-mixed levels'
handling of the same events is tested with them (test_des.py, test_ode.py).
"""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lmms import runner
from lmms.kernels.status import ACTIVE, GONE, STOPPED
from lmms.runner import apply_event, simulate
from lmms.scenario import (
    AddRobots,
    FailRobots,
    ProportionChange,
    Scenario,
    ScenarioError,
    SetPuckCount,
    dumps_toml,
    from_dict,
    load_scenario,
    loads_toml,
    puck_capacity,
    robot_capacity,
    swarm_bounds,
    to_dict,
    validate,
)
from lmms.schedule import shares_in_force

ROOT = Path(__file__).resolve().parents[1]


def short(duration: float = 1500.0, history: int = 10) -> Scenario:
    sc = Scenario.paper(history)
    sc.run.duration = duration
    sc.schedule.events = []
    return sc


# -- the spec: parsing, writing, bounds ------------------------------------------------------


def test_example_file_parses_to_the_issue_events():
    sc = load_scenario(ROOT / "examples" / "failure.toml")
    assert sc.schedule.events == [
        FailRobots(5000.0, fraction=0.5),
        FailRobots(10000.0, fraction=1.0, task="red"),
        AddRobots(15000.0, 10),
    ]
    assert sc.controller.puck_history == sc.controller.robot_history == 30
    assert sc.run.duration == 20000.0


def test_every_event_kind_round_trips_through_toml_and_dicts():
    sc = short(3000.0)
    sc.schedule.events = [
        ProportionChange(100.0, [0.6, 0.4]),
        FailRobots(200.0, count=3, task="green", mode="remove"),
        FailRobots(300.0, fraction=0.25),
        AddRobots(400.0, 5, task="red"),
        AddRobots(500.0, 2),
        SetPuckCount(600.0, 30),
    ]
    validate(sc)
    text = dumps_toml(sc)
    assert 'fail = { count = 3, task = "green", mode = "remove" }' in text
    assert "pucks = { count = 30 }" in text
    assert loads_toml(text) == sc
    assert from_dict(to_dict(sc)) == sc


def test_puck_fraction_events_are_written_as_before():
    text = dumps_toml(Scenario.paper())
    assert "[[schedule.events]]\ntime = 10000.0\npuck_fractions = [0.8, 0.2]\n" in text


def test_swarm_bounds_follow_the_schedule():
    sc = load_scenario(ROOT / "examples" / "failure.toml")
    # 20; half fail (exactly 10); every red one fails (0 to 10 left); 10 join
    assert swarm_bounds(sc) == [(20, 20, 20), (10, 10, 20), (0, 10, 20), (10, 20, 30)]
    assert robot_capacity(sc) == 30  # stopped robots keep their slots
    sc.schedule.events = [FailRobots(100.0, count=5, mode="remove"), AddRobots(200.0, 5),
                          SetPuckCount(300.0, 80), SetPuckCount(400.0, 10)]
    assert swarm_bounds(sc) == [(20, 20, 20), (15, 15, 15), (20, 20, 20), (20, 20, 20),
                                (20, 20, 20)]
    assert robot_capacity(sc) == 20  # removed robots free their slots for the new ones
    assert puck_capacity(sc) == 80
    assert shares_in_force(sc) == [[0.3, 0.7]] * 5


def test_fraction_rounds_half_up():
    assert FailRobots(1.0, fraction=0.5).how_many(7) == 4
    assert FailRobots(1.0, fraction=0.5).how_many(6) == 3
    assert FailRobots(1.0, fraction=0.01).how_many(20) == 0
    assert FailRobots(1.0, fraction=1.0).how_many(13) == 13
    assert FailRobots(1.0, count=5).how_many(3) == 3  # fewer on the task than asked


def events_dict(*events):
    return {"run": {"duration": 20000.0}, "schedule": {"events": list(events)}}


BAD = [
    ("no action", {"time": 5000.0}, "schedule.events[0]", "no action"),
    ("two actions", {"time": 5000.0, "fail": {"count": 1}, "add": {"count": 1}},
     "schedule.events[0]", "2 actions"),
    ("fraction 0", {"time": 5000.0, "fail": {"fraction": 0.0}}, "fail.fraction", "(0, 1]"),
    ("fraction > 1", {"time": 5000.0, "fail": {"fraction": 1.5}}, "fail.fraction", "(0, 1]"),
    ("both", {"time": 5000.0, "fail": {"fraction": 0.5, "count": 2}}, "fail", "both"),
    ("neither", {"time": 5000.0, "fail": {"task": "red"}}, "fail", "neither"),
    ("count > alive", {"time": 5000.0, "fail": {"count": 21}}, "fail.count", "alive then (20)"),
    ("count 0", {"time": 5000.0, "fail": {"count": 0}}, "fail.count", ">= 1"),
    ("unknown task", {"time": 5000.0, "fail": {"count": 1, "task": "blue"}}, "fail.task",
     "'blue'"),
    ("unknown mode", {"time": 5000.0, "fail": {"count": 1, "mode": "explode"}}, "fail.mode",
     "'explode'"),
    ("unknown key", {"time": 5000.0, "fail": {"cont": 1}}, "fail.cont", "did you mean"),
    ("fail not a table", {"time": 5000.0, "fail": 3}, "fail", "table"),
    ("add 0", {"time": 5000.0, "add": {"count": 0}}, "add.count", ">= 1"),
    ("add task", {"time": 5000.0, "add": {"count": 2, "task": "rde"}}, "add.task",
     "did you mean 'red'"),
    ("add missing count", {"time": 5000.0, "add": {"task": "red"}}, "add", "'count'"),
    ("add too many", {"time": 5000.0, "add": {"count": 5000}}, "add.count", "do not fit"),
    ("pucks 0", {"time": 5000.0, "pucks": {"count": 0}}, "pucks.count", ">= 1"),
    ("pucks too many", {"time": 5000.0, "pucks": {"count": 10**6}}, "pucks.count",
     "do not fit"),
    ("past duration", {"time": 25000.0, "add": {"count": 1}}, "schedule.events[0].time",
     "run.duration"),
]


@pytest.mark.parametrize("label,event,field,words", BAD, ids=[b[0] for b in BAD])
def test_bad_events_name_the_event_the_field_and_the_time(label, event, field, words):
    with pytest.raises(ScenarioError) as err:
        from_dict(events_dict(event))
    msg = str(err.value)
    assert field in msg and words in msg, msg
    assert "schedule.events[0]" in msg
    if label != "past duration":
        assert "t = 5000.0 s" in msg, msg


def test_a_count_is_checked_against_the_robots_left_by_earlier_failures():
    ok = events_dict({"time": 100.0, "fail": {"fraction": 0.5}},
                     {"time": 200.0, "fail": {"count": 10}})
    from_dict(ok)
    bad = events_dict({"time": 100.0, "fail": {"fraction": 0.5}},
                      {"time": 200.0, "fail": {"count": 11}})
    with pytest.raises(ScenarioError, match=r"schedule.events\[1\].fail.count .*\(10\)"):
        from_dict(bad)
    # after a failure restricted to one task, only the sure survivors count (here: none)
    task = events_dict({"time": 100.0, "fail": {"fraction": 1.0, "task": "red"}},
                       {"time": 200.0, "fail": {"count": 10}})
    with pytest.raises(ScenarioError, match="alive then"):
        from_dict(task)


def test_events_out_of_order_are_refused():
    with pytest.raises(ScenarioError, match=r"events\[1\].time must be greater"):
        from_dict(events_dict({"time": 500.0, "add": {"count": 1}},
                              {"time": 400.0, "pucks": {"count": 20}}))


def test_cli_refuses_a_bad_event_in_one_line_before_running(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[[schedule.events]]\ntime = 5000.0\nfail = { fraction = 2.0 }\n")
    p = subprocess.run([sys.executable, "-m", "lmms.cli", "run", str(f), "--quiet",
                        "--out", str(tmp_path / "out")], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "fail.fraction" in lines[0] and "5000.0" in lines[0]
    assert not (tmp_path / "out").exists()


# -- the embodied level ----------------------------------------------------------------------


def failure_scenario(driver: str = "env") -> Scenario:
    sc = short(2000.0)
    sc.run.driver = driver
    sc.schedule.events = [FailRobots(500.0, fraction=0.5), FailRobots(1000.0, fraction=1.0,
                          task="red"), AddRobots(1500.0, 10)]
    return sc


def sample_index(res, t: float) -> int:
    return int(np.flatnonzero(res.times == t)[0])


def test_alive_follows_the_schedule_exactly_and_both_drivers_agree():
    sc = failure_scenario("env")
    res = simulate(sc, runs=3, seed=2, progress=False)
    a = res.alive
    i500, i1000, i1500 = (sample_index(res, t) for t in (500.0, 1000.0, 1500.0))
    # the sample at an event's time is taken before the event acts
    assert (a[:, : i500 + 1] == 20).all()
    assert (a[:, i500 + 1 : i1000 + 1] == 10).all()
    red_then = np.rint(res.robot_fraction[:, i1000, 0] * 10).astype(int)
    assert (a[:, i1000 + 1 : i1500 + 1] == (10 - red_then)[:, None]).all()
    assert (a[:, i1500 + 1 :] == (20 - red_then)[:, None]).all()
    # right after every red robot failed, no alive robot is on red
    assert (res.robot_fraction[:, i1000 + 1, 0] == 0).all()
    robot = simulate(failure_scenario("robot"), runs=3, seed=2, progress=False)
    for key in ("robot_fraction", "alive", "switches", "collected", "observations"):
        np.testing.assert_array_equal(getattr(res, key), getattr(robot, key))


def test_failed_robots_are_chosen_among_the_task_and_stop_where_they_are():
    sc = short(800.0)
    sc.schedule.events = [FailRobots(300.0, count=4, task="green")]
    seen = {}

    def watch(tl):
        yield tl.env.timeout(299.99)
        seen["before"] = tl.world.state()
        yield tl.env.timeout(0.02)
        seen["after"] = tl.world.state()
        yield tl.env.timeout(400.0)
        seen["late"] = tl.world.state()

    simulate(sc, runs=2, seed=5, progress=False, processes=[watch])
    b, a, late = seen["before"], seen["after"], seen["late"]
    for e in range(2):
        failed = np.flatnonzero((b["alive"][e] == ACTIVE) & (a["alive"][e] == STOPPED))
        assert len(failed) == 4
        assert (b["task"][e, failed] == 1).all()  # all were on green
        assert (late["alive"][e, failed] == STOPPED).all()
        np.testing.assert_array_equal(late["rx"][e, failed], a["rx"][e, failed])
        np.testing.assert_array_equal(late["ry"][e, failed], a["ry"][e, failed])
    # the two runs draw different robots (keyed by run), not the same ids twice
    f0 = np.flatnonzero(a["alive"][0] == STOPPED)
    f1 = np.flatnonzero(a["alive"][1] == STOPPED)
    assert not np.array_equal(f0, f1)


def test_removed_robots_free_slots_that_new_robots_reuse():
    sc = short(600.0)
    sc.schedule.events = [FailRobots(100.0, count=5, mode="remove"), AddRobots(200.0, 5,
                          task="red")]
    seen = {}

    def watch(tl):
        yield tl.env.timeout(150.0)
        seen["mid"] = tl.world.state()
        yield tl.env.timeout(50.05)  # just after the robots joined, before any observation
        seen["end"] = tl.world.state()
        seen["N"] = tl.world.N

    res = simulate(sc, runs=1, seed=1, progress=False, processes=[watch])
    assert seen["N"] == 20
    gone = np.flatnonzero(seen["mid"]["alive"][0] == GONE)
    assert len(gone) == 5
    assert (seen["end"]["alive"][0, gone] == ACTIVE).all()
    assert (seen["end"]["task"][0, gone] == 0).all()
    assert res.alive[0, -1] == 20


def test_puck_count_event_keeps_the_shares_in_force():
    sc = short(600.0)
    sc.schedule.events = [ProportionChange(100.0, [0.6, 0.4]), SetPuckCount(200.0, 25),
                          SetPuckCount(400.0, 80)]
    seen = {}

    def watch(tl):
        for t in (300.0, 500.0):
            yield tl.env.timeout(t - tl.env.now)
            seen[t] = tl.world.state()["ptype"]

    simulate(sc, runs=2, seed=3, progress=False, processes=[watch])
    for e in range(2):
        for t, n in ((300.0, 25), (500.0, 80)):
            types = seen[t][e]
            assert (types >= 0).sum() == n
            assert (types == 0).sum() == round(0.6 * n)


def test_a_user_process_can_issue_events():
    sc = short(600.0)
    sc.schedule.events = [AddRobots(100.0, 3)]  # leaves room for 3 more robots

    def saboteur(tl):
        yield tl.env.timeout(300.0)
        apply_event(tl.world, tl.scenario, FailRobots(300.0, count=6), event_index=1000)

    res = simulate(sc, runs=2, seed=4, progress=False, processes=[saboteur])
    assert (res.alive[:, -1] == 23 - 6).all()


def test_event_choices_do_not_depend_on_the_process_split(monkeypatch):
    sc = failure_scenario("env")
    sc.run.duration = 1800.0
    # at the suite's 2 threads (a run at 1 would restart this worker's Taichi program): too
    # few env-ticks to split, then split at any size
    one = simulate(sc, runs=4, seed=9, threads=2, progress=False)
    monkeypatch.setattr(runner, "SPLIT_MIN_ENV_TICKS", 0)
    split = simulate(sc, runs=4, seed=9, threads=2, progress=False)
    assert one.meta["processes"] == 1 and split.meta["processes"] == 2
    np.testing.assert_array_equal(one.alive, split.alive)
    np.testing.assert_array_equal(one.robot_fraction, split.robot_fraction)


def test_phases_start_at_every_event_with_alive_and_recovery():
    res = simulate(failure_scenario(), runs=2, seed=2, progress=False)
    ph = res.summary()["phases"]
    assert [p["event"] for p in ph] == ["start", "fail", "fail", "add"]
    assert [p["start"] for p in ph] == [0.0, 500.0, 1000.0, 1500.0]
    assert all(p["target"] == {"red": 0.3, "green": 0.7} for p in ph)
    assert ph[1]["alive_mean"] == 10.0
    assert ph[3]["alive_mean"] == float(res.alive[:, -1].mean())
    from lmms.metrics import phase_convergence

    for p, c in zip(ph, phase_convergence(res), strict=True):
        assert p["recovery_time"] == c["convergence_time"]
        assert p["recovered_runs"] == c["converged_runs"]
    assert ph[2]["recovery_time"] is not None and ph[2]["recovery_time"] > 0  # red all gone


#: sha256 of timeseries.csv + switches.csv + observations.csv of the run below, written by
#: the code before schedule events other than puck_fractions existed (commit 6d46686, taichi
#: 1.7.4, x86-64): a puck_fractions schedule must still give exactly these bytes.
PINNED_PUCK_FRACTIONS = "45976f61d23725535e904ba0eadd037bb9c450b3919167255e03f8930a6d6480"


@pytest.mark.parametrize("driver", ["env", "robot"])
def test_puck_fraction_schedules_give_the_bytes_of_the_code_before_events(driver, tmp_path):
    import platform

    import taichi as ti

    if ti.__version__ != (1, 7, 4) or platform.machine() != "x86_64":
        pytest.skip("the pinned bytes were written with taichi 1.7.4 on x86-64")
    sc = Scenario.paper(30)
    sc.run.duration = 1500.0
    sc.run.driver = driver
    sc.schedule.events = [ProportionChange(500.0, [0.8, 0.2]),
                          ProportionChange(1000.0, [0.1, 0.9])]
    # the suite's 2 threads (results do not depend on them; too little work to split)
    res = simulate(sc, runs=3, seed=7, threads=2, progress=False)
    assert res.meta["processes"] == 1
    res.save(tmp_path)
    h = hashlib.sha256()
    for name in ("timeseries.csv", "switches.csv", "observations.csv"):
        h.update((tmp_path / name).read_bytes())
    assert h.hexdigest() == PINNED_PUCK_FRACTIONS


def test_an_event_a_hair_after_a_tick_does_not_stall_the_timeline():
    sc = short(300.0)
    sc.schedule.events = [FailRobots(100.0 + 1e-10, count=2)]
    res = simulate(sc, runs=1, seed=1, progress=False)
    assert res.alive[0, -1] == 18

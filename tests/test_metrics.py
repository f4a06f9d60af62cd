"""Metrics on hand-built Results with known answers (no simulator is run)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lmms import metrics
from lmms.result import Result
from lmms.scenario import ProportionChange, Scenario


def make_scenario(
    duration: float = 300.0, events: tuple[float, float] = (100.0, 200.0)
) -> Scenario:
    sc = Scenario()
    sc.run.duration = duration
    sc.run.sample_interval = 10.0
    sc.run.switch_window = 50.0
    sc.schedule.events = [
        ProportionChange(events[0], [0.8, 0.2]),
        ProportionChange(events[1], [0.5, 0.5]),
    ]
    return sc


def make_result(red: np.ndarray, sc: Scenario, alive: float = 20) -> Result:
    """A Result whose red robot fraction is ``red`` (R, S); green is 1 - red."""
    r, s = red.shape
    times = np.arange(s, dtype=np.float64) * sc.run.sample_interval
    rf = np.stack([red, 1.0 - red], axis=-1)
    pf = np.empty_like(rf)
    pf[:, :, 0] = 0.3
    pf[:, :, 1] = 0.7
    ws = np.arange(0.0, sc.run.duration, sc.run.switch_window)
    sc.run.runs = r
    return Result(
        scenario=sc,
        times=times,
        robot_fraction=rf,
        puck_fraction=pf,
        alive=np.full((r, s), alive, dtype=np.int64),
        collected=np.zeros((r, s, 2), dtype=np.int64),
        window_starts=ws,
        switches=np.zeros((r, ws.size), dtype=np.int64),
        observations=np.full(r, 10, dtype=np.int64),
        pucks_seen=np.full(r, 14, dtype=np.int64),
        robots_seen=np.full(r, 6, dtype=np.int64),
    )


TIMES = np.arange(0.0, 301.0, 10.0)


def test_phases_boundaries_and_targets():
    assert metrics.phases(make_scenario()) == [
        (0.0, 100.0, [0.3, 0.7]),
        (100.0, 200.0, [0.8, 0.2]),
        (200.0, 300.0, [0.5, 0.5]),
    ]


def test_phases_without_events_is_one_phase():
    sc = Scenario()
    sc.schedule.events = []
    assert metrics.phases(sc) == [(0.0, 30000.0, [0.3, 0.7])]


def test_last_quarter_mask_is_inclusive():
    mask = metrics.last_quarter_mask(TIMES, 100.0, 200.0)
    assert TIMES[mask].tolist() == [180.0, 190.0, 200.0]
    assert TIMES[metrics.last_quarter_mask(TIMES, 0.0, 120.0)].tolist() == [
        90.0,
        100.0,
        110.0,
        120.0,
    ]


def phase_levels() -> tuple[Result, list[list[float]]]:
    """Red fraction: run r sits at levels[p][r] through each phase's last quarter, and at a
    decoy 0.95 elsewhere (which the last-quarter mean must ignore)."""
    levels = [[0.30, 0.32, 0.34], [0.70, 0.80, 0.75], [0.50, 0.50, 0.56]]
    red = np.full((3, TIMES.size), 0.95)
    for p, (start, end) in enumerate([(0, 100), (100, 200), (200, 300)]):
        m = metrics.last_quarter_mask(TIMES, start, end)
        red[:, m] = np.array(levels[p])[:, None]
    return make_result(red, make_scenario()), levels


def test_phase_stats_known_means_and_stds():
    res, levels = phase_levels()
    stats = metrics.phase_stats(res)
    assert [(p["start"], p["end"]) for p in stats] == [(0, 100), (100, 200), (200, 300)]
    assert stats[1]["target"] == {"red": 0.8, "green": 0.2}
    expected_std = [0.02, 0.05, math.sqrt(0.0012)]  # ddof = 1
    for p, st in enumerate(stats):
        mean = sum(levels[p]) / 3
        assert st["robot_fraction_mean"]["red"] == pytest.approx(mean, abs=1e-12)
        assert st["robot_fraction_mean"]["green"] == pytest.approx(1 - mean, abs=1e-12)
        assert st["robot_fraction_std"]["red"] == pytest.approx(expected_std[p], abs=1e-12)
        assert st["robot_fraction_std"]["green"] == pytest.approx(expected_std[p], abs=1e-12)


def test_phase_stats_single_run_has_zero_std():
    red = np.full((1, TIMES.size), 0.4)
    st = metrics.phase_stats(make_result(red, make_scenario()))
    assert all(p["robot_fraction_std"]["red"] == 0.0 for p in st)
    assert all(p["robot_fraction_mean"]["red"] == pytest.approx(0.4) for p in st)


def test_switches_per_robot_hour_known_answer():
    res = make_result(np.full((2, TIMES.size), 0.5), make_scenario())
    res.switches[0, :] = [1, 2, 3, 4, 0, 0]  # 10 switches
    res.switches[1, :] = [5, 5, 5, 5, 0, 0]  # 20 switches
    # run 1: alive 10 for the first half of the samples and 30 after: mean 20 as well.
    res.alive[1, :] = 10
    res.alive[1, 15:] = 30
    res.alive[1, 15] = 20
    # 20 robots x 300 s = 5/3 robot-hours -> 6 and 12 switches per robot-hour.
    assert metrics.switches_per_robot_hour(res) == pytest.approx(9.0)


def test_objects_per_observation():
    res = make_result(np.full((2, TIMES.size), 0.5), make_scenario())
    res.observations[:] = [10, 30]
    res.pucks_seen[:] = [15, 45]
    res.robots_seen[:] = [5, 15]
    assert metrics.objects_per_observation(res) == {"pucks": 1.5, "robots": 0.5}
    res.observations[:] = 0
    res.pucks_seen[:] = 0
    res.robots_seen[:] = 0
    assert metrics.objects_per_observation(res) == {"pucks": 0.0, "robots": 0.0}


# -- convergence_time ------------------------------------------------------------------------


def series(fn) -> np.ndarray:
    return np.array([fn(t) for t in TIMES])


def test_convergence_step_with_window_delay():
    # Steps from 0.3 to 0.8 at t = 140; a 30-s window holds 3 samples, so the moving average
    # reaches 0.8 only at t = 160, once no 0.3 sample is left in (t - 30, t].
    x = series(lambda t: 0.3 if t < 140 else 0.8)
    assert metrics.convergence_time(TIMES, x, 100, 200, 0.8, 30, 0.05) == 60.0
    # With a 10-s window (one sample) it is the step itself.
    assert metrics.convergence_time(TIMES, x, 100, 200, 0.8, 10, 0.05) == 40.0


def test_convergence_ignores_samples_before_the_phase():
    # A step exactly at the phase start: the previous level must not leak into the average.
    x = series(lambda t: 0.0 if t < 100 else 0.8)
    assert metrics.convergence_time(TIMES, x, 100, 200, 0.8, 200, 0.05) == 0.0


def test_convergence_ramp():
    # Ramps 0 -> 1 over [100, 150], then stays at 1; band [0.95, 1.05].
    x = series(lambda t: min(1.0, max(0.0, (t - 100) / 50)))
    # 10-s window: the sample itself; 0.8 at 140, 1.0 at 150.
    assert metrics.convergence_time(TIMES, x, 100, 200, 1.0, 10, 0.05) == 50.0
    # 30-s window: (0.8 + 1 + 1) / 3 = 0.933 at 160 is out, 1.0 at 170 is in.
    assert metrics.convergence_time(TIMES, x, 100, 200, 1.0, 30, 0.05) == 70.0


def test_convergence_never_when_oscillating_outside_band():
    x = series(lambda t: 0.3 if int(t / 10) % 2 else 0.9)
    assert metrics.convergence_time(TIMES, x, 100, 200, 0.6, 10, 0.05) is None


def test_convergence_is_the_last_entry():
    # In the band at 120-140, out at 150-160, back in from 170 on.
    x = series(lambda t: 0.3 if t < 120 or 150 <= t < 170 else 0.8)
    assert metrics.convergence_time(TIMES, x, 100, 200, 0.8, 10, 0.05) == 70.0


def test_convergence_none_when_it_leaves_before_the_end():
    x = series(lambda t: 0.8 if 120 <= t < 190 else 0.3)
    assert metrics.convergence_time(TIMES, x, 100, 200, 0.8, 10, 0.05) is None


def test_trailing_moving_average_values():
    x = series(lambda t: t)
    t, ma = metrics.trailing_moving_average(TIMES, x, 100, 200, 30)
    assert t.tolist() == list(np.arange(100.0, 201.0, 10.0))
    assert ma[:3].tolist() == [100.0, 105.0, 110.0]  # 1, 2, then 3 samples in the window
    assert ma[-1] == 190.0


def test_phase_convergence_per_run_and_mean():
    sc = make_scenario(duration=3000.0, events=(1000.0, 2000.0))
    times = np.arange(0.0, 3001.0, 10.0)
    red = np.full((3, times.size), 0.2)
    steps = [1400.0, 1500.0, 1600.0]
    for r, step in enumerate(steps):
        red[r, (times >= step) & (times <= 2000)] = 0.8
    red[:, times > 2000] = 0.8  # the second change does not move the robots: phase 2 is flat
    res = make_result(red, sc)
    out = metrics.phase_convergence(res)
    assert len(out) == 3
    # Phases 0 and 2 are flat: converged from the start, in every run.
    for p in (0, 2):
        assert out[p]["convergence_time"] == 0.0
        assert out[p]["convergence_time_mean"] == 0.0
        assert out[p]["convergence_time_std"] == 0.0
        assert out[p]["converged_runs"] == 3
    # Phase 1: steady 0.8 (every run is at 0.8 in [1750, 2000]). Per run, a 500-s window
    # (50 samples) needs 42 samples at 0.8 (0.2 + 0.6 * 42/50 = 0.704 >= 0.7; 41 give 0.692):
    # 410 s after the step, i.e. at 1810 and 1910; the third run would need 2010, past the
    # phase's end, so it does not count.
    p1 = out[1]
    assert p1["converged_runs"] == 2
    assert p1["convergence_time_mean"] == pytest.approx((810.0 + 910.0) / 2)
    assert p1["convergence_time_std"] == pytest.approx(math.sqrt(5000.0))
    mean_series = red.mean(axis=0)
    assert p1["convergence_time"] == metrics.convergence_time(
        times, mean_series, 1000, 2000, 0.8, 200, 0.05
    )
    assert p1["convergence_time"] is not None


def test_summary_is_plain_json():
    res, _ = phase_levels()
    s = metrics.summary(res)
    assert set(s) == {"phases", "switches_per_robot_hour", "objects_per_observation",
                      "pucks_per_robot_hour", "mean_time_between_grasps_s"}
    assert s["objects_per_observation"] == {"pucks": 1.4, "robots": 0.6}
    assert s["switches_per_robot_hour"] == 0.0
    assert s["mean_time_between_grasps_s"] == {"all": None, "red": None, "green": None}
    assert json.loads(json.dumps(s, allow_nan=False)) == s


def test_pucks_per_robot_hour_and_time_between_grasps_per_task():
    """20 robots for 3 600 s, a quarter of them on red in run 0 and none in run 1: run 0
    collects 30 red and 60 green pucks, run 1 no red and 45 green. Red: 30 / 5 robot-hours
    (run 1 has no red robot-hours, left out); green: the mean of 60 / 15 and 45 / 20; all:
    the mean of 90 / 20 and 45 / 20; the time between grasps is 3 600 s over each."""
    sc = make_scenario(duration=3600.0, events=(1000.0, 2000.0))
    sc.schedule.events = []
    red = np.zeros((2, 361))
    red[0] = 0.25
    res = make_result(red, sc)
    res.collected[0, 1:31, 0] = 1
    res.collected[0, 1:61, 1] = 1
    res.collected[1, 1:46, 1] = 1
    rate = metrics.pucks_per_robot_hour(res)
    assert rate == pytest.approx({"all": (4.5 + 2.25) / 2, "red": 6.0,
                                  "green": (4.0 + 2.25) / 2})
    gap = metrics.mean_time_between_grasps(res)
    assert gap == pytest.approx({k: 3600.0 / v for k, v in rate.items()})


def test_convergence_of_three_tasks_waits_for_every_task():
    # Three tasks: task 0 sits at its steady share all along while tasks 1 and 2 swap
    # robots until t = 1500; the division has settled only when all three have. (With two
    # tasks the shares are complementary and task 0 alone decides; tests above.)
    sc = make_scenario(duration=2000.0, events=(1000.0, 1900.0))
    sc.tasks.names = ["red", "green", "blue"]
    sc.tasks.initial_puck_fractions = [0.2, 0.4, 0.4]
    sc.schedule.events = [ProportionChange(1000.0, [0.2, 0.4, 0.4]),
                          ProportionChange(1900.0, [0.2, 0.4, 0.4])]
    times = np.arange(0.0, 2001.0, 10.0)
    late = times < 1500
    rf = np.empty((2, times.size, 3))
    rf[:, :, 0] = 0.2
    rf[:, :, 1] = np.where(late, 0.7, 0.4)
    rf[:, :, 2] = np.where(late, 0.1, 0.4)
    res = make_result(rf[:, :, 0], sc)
    res.robot_fraction = rf
    res.puck_fraction = np.broadcast_to(np.array([0.2, 0.4, 0.4]), rf.shape).copy()
    res.collected = np.zeros(rf.shape, dtype=np.int64)
    out = metrics.phase_convergence(res)
    # phase 0 (0-1000): tasks 1 and 2 are flat at 0.7 / 0.1: settled from the start
    assert out[0]["convergence_time"] == 0.0
    # phase 1 (1000-1900): steady (0.2, 0.4, 0.4); the 200-s mean series window needs
    # (0.7 * k + 0.4 * (20 - k)) / 20 <= 0.45 for task 1: at most k = 3 late samples
    # (1470-1490) in (t - 200, t], i.e. t = 1660
    assert out[1]["convergence_time"] == 660.0
    # per run (500 s, +-0.1): 0.3 k / 50 <= 0.1, k <= 16 late samples (1340-1490): t = 1830
    assert out[1]["convergence_time_mean"] == 830.0
    assert out[1]["converged_runs"] == 2
    # task 0 alone would say 0 s: the old (red-only) reading
    assert metrics.convergence_time(times, rf[:, :, 0].mean(axis=0), 1000, 1900, 0.2,
                                    200, 0.05) == 0.0
    # the (S, K) form of convergence_time is the same test, column by column
    assert metrics.convergence_time(times, rf.mean(axis=0), 1000, 1900,
                                    np.array([0.2, 0.4, 0.4]), 200, 0.05) == 660.0

"""Calibration (lmms.studies.calibrate), the scenario's [model] table and ``lmms calibrate``."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from lmms import cli
from lmms.models.common import DEFAULT_INTERVAL_CV, ObservationModel, correlated_inflation
from lmms.result import Result
from lmms.scenario import (
    ModelConfig,
    Scenario,
    ScenarioError,
    apply_overrides,
    dumps_toml,
    from_dict,
    load_scenario,
    loads_toml,
    to_dict,
)
from lmms.studies import calibrate as cal_

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    import tomli as tomllib


def _synthetic(obs, pucks, robots, alive=20, duration=1000.0) -> Result:
    """A hand-made embodied-like Result with the given per-run totals."""
    sc = Scenario.paper()
    sc.run.duration = duration
    sc.schedule.events = []
    r = len(obs)
    s = int(duration / sc.run.sample_interval) + 1
    w = int(duration / sc.run.switch_window)
    al = np.broadcast_to(np.asarray(alive, dtype=np.int64).reshape(-1, 1) if np.ndim(alive)
                         else np.int64(alive), (r, s)).copy()
    return Result(
        scenario=sc, times=np.arange(s) * sc.run.sample_interval,
        robot_fraction=np.full((r, s, 2), 0.5), puck_fraction=np.full((r, s, 2), 0.5),
        alive=al, collected=np.zeros((r, s, 2), dtype=np.int64),
        window_starts=np.arange(w) * sc.run.switch_window,
        switches=np.zeros((r, w), dtype=np.int64),
        observations=np.asarray(obs, dtype=np.int64),
        pucks_seen=np.asarray(pucks, dtype=np.int64),
        robots_seen=np.asarray(robots, dtype=np.int64), meta={"level": "embodied"})


def test_measure_recovers_known_rates() -> None:
    # 2 runs x 20 robots x 1000 s = 40 000 robot-seconds over 5000 observations: 8 s each
    m = cal_.measure(_synthetic([2500, 2500], [5000, 4000], [1500, 1700]))
    assert m.interval_mean == pytest.approx(8.0, rel=1e-12)
    assert m.pucks_mean == pytest.approx(9000 / 5000, rel=1e-12)
    assert m.robots_mean == pytest.approx(3200 / 5000, rel=1e-12)
    assert m.interval_cv is None          # no meta: not measurable from totals


def test_measure_uses_alive_robots() -> None:
    # run 1 has 10 robots alive: 30 robots x 1000 s over 3000 observations = 10 s each
    m = cal_.measure(_synthetic([2000, 1000], [0, 0], [0, 0], alive=[20, 10]))
    assert m.interval_mean == pytest.approx(10.0, rel=1e-12)
    assert m.pucks_mean == 0.0 and m.robots_mean == 0.0


def test_measure_without_observations_is_an_error() -> None:
    with pytest.raises(ScenarioError, match="no observation"):
        cal_.measure(_synthetic([0, 0], [0, 0], [0, 0]))


def _calibrated() -> Scenario:
    sc = Scenario.paper(30)
    sc.model = ModelConfig(interval_mean=8.0751744910621, pucks_mean=2.0082205276319014,
                           robots_mean=0.684513699533524)
    return sc


def test_model_table_round_trips_through_toml(tmp_path) -> None:
    sc = _calibrated()
    text = dumps_toml(sc)
    assert "\n[model]\ninterval_mean = 8.0751744910621\n" in text
    assert "interval_cv" not in text              # unset fields are not written
    assert tomllib.loads(text) == to_dict(sc)
    assert loads_toml(text) == sc
    path = tmp_path / "cal.toml"
    path.write_text(text, encoding="utf-8")
    assert load_scenario(path) == sc
    assert to_dict(sc)["model"] == {"interval_mean": 8.0751744910621,
                                    "pucks_mean": 2.0082205276319014,
                                    "robots_mean": 0.684513699533524}


def test_uncalibrated_scenario_has_no_model_table() -> None:
    sc = Scenario.paper()
    assert sc.model.is_empty()
    assert "[model]" not in dumps_toml(sc) and "model" not in to_dict(sc)
    assert loads_toml(dumps_toml(sc)) == sc


@pytest.mark.parametrize(("d", "message"), [
    ({"model": {"interval_mean": 0}}, "model.interval_mean must be > 0, got 0.0"),
    ({"model": {"pucks_mean": -1.0}}, "model.pucks_mean must be >= 0, got -1.0"),
    ({"model": {"interval_cv": -0.1}}, "model.interval_cv must be >= 0"),
    ({"model": {"robots_mean": "a"}}, "model.robots_mean must be a number, got 'a'"),
    ({"model": {"robots_mean": True}}, "model.robots_mean must be a number, got true"),
    ({"model": {"interval_men": 5}}, "unknown key 'model.interval_men' (did you mean "
                                     "'model.interval_mean'?)"),
    ({"model": 3}, "model must be a table"),
])
def test_model_table_is_checked(d: dict, message: str) -> None:
    with pytest.raises(ScenarioError) as info:
        from_dict(d)
    assert message in str(info.value)


def test_model_override_and_int_for_float() -> None:
    sc = apply_overrides(Scenario.paper(), ["model.pucks_mean=2"])
    assert sc.model.pucks_mean == 2.0 and isinstance(sc.model.pucks_mean, float)
    assert sc.model.interval_mean is None


def test_observation_model_reads_the_model_table() -> None:
    sc = Scenario.paper()
    geo = ObservationModel.from_scenario(sc)
    sc.model = ModelConfig(pucks_mean=2.5, interval_cv=0.4)
    om = ObservationModel.from_scenario(sc)
    assert om.pucks_mean == 2.5 and om.interval_cv == 0.4
    assert om.interval_mean == geo.interval_mean and om.robots_mean == geo.robots_mean
    assert ObservationModel.from_scenario(sc, use_model=False) == geo
    assert geo.interval_cv == DEFAULT_INTERVAL_CV


def test_calibrate_runs_the_embodied_model(ti_runtime) -> None:
    sc = Scenario.paper()
    cal = cal_.run_calibration(sc, runs=2, duration=300.0, seed=3, progress=False)
    m = cal.model
    # slower than the geometric bound (avoidance), and near the paper's ~2 objects seen
    assert 2.0 / 0.3 < m.interval_mean < 15.0
    assert 0.5 < m.pucks_mean < 4.0 and 0.1 < m.robots_mean < 2.0
    assert 0.0 < m.interval_cv < 1.0  # measured in-kernel, carried in Result.meta
    assert cal.scenario.run == sc.run and cal.scenario.schedule == sc.schedule
    assert cal.result.runs == 2 and cal.result.scenario.run.duration == 300.0
    assert cal.scenario.model == m
    again = cal_.calibrate(sc, runs=2, duration=300.0, seed=3, progress=False)
    assert again == cal.scenario                  # deterministic
    assert loads_toml(dumps_toml(again)) == again


def _cli(argv: list[str]) -> int:
    ap = cli.build_parser()
    try:
        args = ap.parse_args(argv)
    except SystemExit as e:
        return int(e.code)
    rc = cli.run_command(args)
    assert rc is not None
    return rc


def test_cli_calibrate_writes_a_calibrated_file(ti_runtime, tmp_path, capsys) -> None:
    src = tmp_path / "in.toml"
    src.write_text("[robots]\ncount = 10\n[controller]\npuck_history = 5\nrobot_history = 5\n",
                   encoding="utf-8")
    out = tmp_path / "sub" / "cal.toml"
    rc = _cli(["calibrate", str(src), "--out", str(out), "--runs", "1", "--duration", "200",
               "--quiet"])
    assert rc == 0, capsys.readouterr().err
    sc = load_scenario(out)
    assert sc.robots.count == 10 and sc.controller.puck_history == 5
    assert sc.run.duration == 30000.0             # the scenario's own, not the calibration's
    assert sc.model.interval_mean > 0 and sc.model.pucks_mean > 0
    assert math.isfinite(sc.model.robots_mean)


@pytest.mark.parametrize(("argv", "needle"), [
    (["calibrate"], "--out"),
    (["calibrate", "--out", "x.toml", "--runs", "0"], "run.runs must be >= 1"),
    (["calibrate", "--out", "x.toml", "--duration", "-5"], "run.duration must be > 0"),
    (["calibrate", "--out", "x.toml", "--duration", "nan"], "--duration must be a finite"),
    (["calibrate", "--out", "x.toml", "--duration", "15"], "whole multiple"),
    (["calibrate", "missing.toml", "--out", "x.toml"], "missing.toml"),
    (["calibrate", "--out", "x.toml", "--runs", "two"], "invalid int value"),
])
def test_cli_calibrate_bad_input_exits_2_with_one_line(argv, needle, capsys, tmp_path,
                                                       monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert _cli(argv) == 2
    err = capsys.readouterr().err
    assert needle in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "x.toml").exists()


def test_run_command_ignores_unknown_commands() -> None:
    class A:
        command = "no-such-command"

    assert cli.run_command(A()) is None


# -- task-conditional sightings (issue 11) ------------------------------------------------


def _with_sightings(tot: np.ndarray, red_share: float = 0.3, robots_red: float = 0.4) -> Result:
    """A synthetic Result whose robots are ``robots_red`` red (8 of 20) and pucks
    ``red_share`` red throughout, carrying the given per-task sighting totals (one run)."""
    res = _synthetic([int(tot[:, 0].sum())], [int(tot[:, 1].sum())], [int(tot[:, 3].sum())])
    res.robot_fraction[..., 0] = robots_red
    res.robot_fraction[..., 1] = 1.0 - robots_red
    res.puck_fraction[..., 0] = red_share
    res.puck_fraction[..., 1] = 1.0 - red_share
    res.sightings = np.asarray(tot, dtype=np.int64)[None]
    return res


def test_conditional_sightings_recover_a_known_model() -> None:
    # alpha 2, beta 0.7, bias 1.25: build exact expected totals for 10^5 observations per task
    a, b, bias = 2.0, 0.7, 1.25
    q = np.array([0.3, 0.7])                    # own-type share for red, green observers
    n_task = np.array([8.0, 12.0])               # robots on red, green (20 alive)
    obs = np.array([100000.0, 100000.0])
    own = obs * (a * q + b * (1 - np.exp(-a * q)))
    other = obs * a * (1 - q)
    # per other robot rates: own task bias x r, other task r; r = 0.04
    own_r = obs * bias * 0.04 * (n_task - 1)
    oth_r = obs * 0.04 * (20 - n_task)
    tot = np.zeros((2, 35))
    tot[:, 0], tot[:, 1], tot[:, 2] = obs, own + other, own
    tot[:, 3], tot[:, 4] = own_r + oth_r, own_r
    m = cal_.conditional_sightings(_with_sightings(np.round(tot)))
    assert m["pucks_other_rate"] == pytest.approx(a, rel=1e-4)
    assert m["pucks_own_extra"] == pytest.approx(b, rel=1e-3)
    assert m["robots_own_bias"] == pytest.approx(bias, rel=1e-3)
    assert m["pucks_repeat"] == 0.0 and m["robots_repeat"] == 0.0   # no full histories


def test_repeat_from_the_spread_of_full_histories() -> None:
    # puck histories (H = 10 by default) whose own share 0.4 spreads as a chain with c = 0.25
    # over the newest 5 entries and over all 10: the fit gives that chain at any length
    h, c = 10, 0.25
    assert cal_.repeat_from_inflation(cal_.repeat_inflation(c, h), h) == pytest.approx(c)
    assert cal_.repeat_from_inflation(0.9, h) == 0.0
    assert correlated_inflation(c, c, h) == pytest.approx(cal_.repeat_inflation(c, h))
    n, p = 1e6, 0.4
    tot = np.zeros((2, 35))
    tot[:, 0], tot[:, 1], tot[:, 2] = 1000, 2000, 800
    for col, w in ((5, 5), (17, 10)):           # window of 5, then the full history
        mean, var = w * p, cal_.repeat_inflation(c, w) * w * p * (1 - p)
        tot[:, col], tot[:, col + 1], tot[:, col + 2] = n, n * mean, n * (var + mean * mean)
    m = cal_.conditional_sightings(_with_sightings(tot))
    om = ObservationModel(7.0, 0.1, 2.0, 0.7, **m)
    for length in (10, 30):
        assert om.repeat_chain("pucks", length) == pytest.approx(c, abs=0.01)
    assert om.repeat_chain("robots", 10) == 0.0


def test_repeat_inflation_matches_a_simulated_chain() -> None:
    rng = np.random.default_rng(5)
    h, c, q, n = 30, 0.3, 0.4, 20000
    x = np.empty((n, h), dtype=np.int8)
    x[:, 0] = rng.random(n) < q
    for j in range(1, h):
        fresh = rng.random(n) < q
        x[:, j] = np.where(rng.random(n) < c, x[:, j - 1], fresh)
    got = x.sum(axis=1).var() / (h * q * (1 - q))
    # the variance of a sample variance of n draws: about 2 / n relative, 3 standard errors
    assert got == pytest.approx(cal_.repeat_inflation(c, h), rel=3 * math.sqrt(2 / n) * 1.5)


@pytest.mark.parametrize(("d", "message"), [
    ({"model": {"pucks_other_rate": 2.0}}, "set together"),
    ({"model": {"pucks_other_rate": 2.0, "pucks_own_extra": 0.5, "robots_own_bias": 0.0}},
     "robots_own_bias must be > 0"),
    ({"model": {"pucks_repeat": 0.2}}, "needs the task-conditional"),
    ({"model": {"pucks_other_rate": 2.0, "pucks_own_extra": 0.5, "robots_own_bias": 1.0,
                "robots_repeat": 1.0}}, "robots_repeat must be in [0, 1)"),
    ({"model": {"pucks_other_rate": 2.0, "pucks_own_extra": 0.5, "robots_own_bias": 1.0,
                "pucks_repeat_decay": -0.1}}, "pucks_repeat_decay must be in [0, 1)"),
])
def test_conditional_model_table_is_checked(d: dict, message: str) -> None:
    with pytest.raises(ScenarioError, match=re.escape(message)):
        from_dict(d)


def test_conditional_model_round_trips_and_can_be_switched_off() -> None:
    sc = Scenario.paper(30)
    sc.model = ModelConfig(interval_mean=7.4, pucks_mean=2.5, robots_mean=0.75,
                           pucks_other_rate=2.04, pucks_own_extra=0.68, robots_own_bias=1.03,
                           pucks_repeat=0.2, robots_repeat=0.02, pucks_repeat_decay=0.8)
    assert loads_toml(dumps_toml(sc)) == sc
    om = ObservationModel.from_scenario(sc)
    assert om.conditional and om.pucks_repeat == 0.2
    # entries k apart correlated 0.2 x 0.8^(k-1): a longer history needs a stronger chain
    assert 0.2 < om.repeat_chain("pucks", 10) < om.repeat_chain("pucks", 100) < 0.8
    assert om.repeat_chain("robots", 30) == 0.02         # no decay: the chain itself
    plain = ObservationModel.from_scenario(sc, conditional=False)
    assert not plain.conditional and plain.pucks_repeat is None
    assert "pucks_other_rate" not in plain.as_dict()
    # own-type pucks: alpha q + beta (1 - exp(-alpha q)); other types alpha q
    m = om.puck_means(np.array([0.3, 0.7]), 0)
    assert m[0] == pytest.approx(2.04 * 0.3 + 0.68 * (1 - math.exp(-2.04 * 0.3)))
    assert m[1] == pytest.approx(2.04 * 0.7)
    w = om.robot_weights(np.array([5.0, 14.0]), 0)
    assert w[0] == pytest.approx(5 * 1.03 / (5 * 1.03 + 14))
    # a sweep over pucks seen per observation scales the conditional puck rates with it
    o2 = om.with_overrides(pucks=5.0)
    assert o2.pucks_other_rate == pytest.approx(2.04 * 2) and o2.pucks_own_extra == \
        pytest.approx(0.68 * 2)
    assert o2.robots_own_bias == om.robots_own_bias


def test_kernel_sightings_add_up_and_agree_between_drivers(ti_runtime) -> None:
    from lmms.runner import simulate

    sc = Scenario.paper(10)
    sc.run.runs, sc.run.duration, sc.run.seed = 2, 300.0, 4
    sc.schedule.events = []
    out = {}
    for driver in ("env", "robot"):
        sc.run.driver = driver
        res = simulate(sc, progress=False)
        sig = res.sightings
        assert sig.shape == (2, 2, 35)
        assert (sig[:, :, 0].sum(axis=1) == res.observations).all()
        assert (sig[:, :, 1].sum(axis=1) == res.pucks_seen).all()
        assert (sig[:, :, 3].sum(axis=1) == res.robots_seen).all()
        assert (sig[:, :, 2] <= sig[:, :, 1]).all() and (sig[:, :, 4] <= sig[:, :, 3]).all()
        assert (sig[:, :, 17] <= sig[:, :, 0]).all()                # full after at most all
        assert (sig[:, :, 5] == sig[:, :, 17]).all()                # window 5 < H = 10 too
        assert (sig[:, :, 18] <= 10 * sig[:, :, 17]).all()          # at most H own entries
        assert (sig[:, :, 6] <= 5 * sig[:, :, 5]).all()
        assert (sig[:, :, 6] <= sig[:, :, 18]).all()
        assert (sig[:, :, 8:17] == 0).all()                         # windows 10, 20, 50 >= H
        out[driver] = sig
    assert np.array_equal(out["env"], out["robot"])


def test_sightings_survive_save_load_and_concat(ti_runtime, tmp_path) -> None:
    from lmms.result import concat
    from lmms.runner import simulate

    sc = Scenario.paper(10)
    sc.run.runs, sc.run.duration = 1, 200.0
    sc.schedule.events = []
    res = simulate(sc, progress=False)
    back = Result.load(res.save(tmp_path / "r"))
    assert np.array_equal(back.sightings, res.sightings)
    assert (tmp_path / "r" / "sightings.csv").read_text().startswith(
        "run,task,observations,pucks_seen,own_pucks_seen")
    both = concat([res, back])
    assert both.sightings.shape == (2, 2, 35)


def test_calibration_measures_an_own_colour_bias(ti_runtime) -> None:
    sc = Scenario.paper(30)
    cal = cal_.run_calibration(sc, runs=2, duration=1000.0, seed=1, progress=False)
    m = cal.model
    # servoing: robots see more pucks of their own colour than of another at the same share
    assert m.pucks_other_rate > 0 and m.pucks_own_extra > 0.2
    assert 0.5 < m.robots_own_bias < 2.0
    assert 0.0 <= m.pucks_repeat < 0.95 and 0.0 <= m.robots_repeat < 0.95
    rows = cal.as_dict()["sightings_by_task"]
    assert [r["task"] for r in rows] == ["red", "green"]
    red = rows[0]
    assert red["own_pucks_per_obs"] / red["own_puck_share"] > \
        red["other_pucks_per_obs"] / (1 - red["own_puck_share"])

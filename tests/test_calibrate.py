"""Calibration (lmms.studies.calibrate), the scenario's [model] table and ``lmms calibrate``."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lmms import cli
from lmms.models.common import DEFAULT_INTERVAL_CV, ObservationModel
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

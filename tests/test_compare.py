"""Three levels side by side (lmms.studies: compare, tradeoff) and their command lines."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lmms import cli
from lmms.models.des import simulate_des
from lmms.result import Result
from lmms.scenario import (
    AddRobots,
    FailRobots,
    ModelConfig,
    ProportionChange,
    Scenario,
    ScenarioError,
    dumps_toml,
    save_scenario,
)
from lmms.studies import compare as cmp_
from lmms.studies import tradeoff as tr_

PNG = b"\x89PNG\r\n\x1a\n"


def _cli(argv: list[str]) -> int:
    ap = cli.build_parser()
    try:
        args = ap.parse_args(argv)
    except SystemExit as e:
        return int(e.code)
    rc = cli.run_command(args)
    assert rc is not None
    return rc


def _short(duration: float = 3000.0) -> Scenario:
    sc = Scenario.paper(10)
    sc.run.duration = duration
    sc.schedule.events = [ProportionChange(duration / 3, [0.8, 0.2]),
                          ProportionChange(2 * duration / 3, [0.5, 0.5])]
    return sc


def _series_result(red: np.ndarray, sc: Scenario) -> Result:
    """A one-run Result whose red robot share is ``red`` (at the scenario's sample times)."""
    s = len(red)
    w = int(sc.run.duration / sc.run.switch_window)
    rf = np.stack([red, 1 - red], axis=-1)[None]
    return Result(
        scenario=sc, times=np.arange(s) * sc.run.sample_interval, robot_fraction=rf,
        puck_fraction=rf.copy(), alive=np.full((1, s), 20), collected=np.zeros((1, s, 2)),
        window_starts=np.arange(w) * sc.run.switch_window, switches=np.ones((1, w)),
        observations=np.array([1]), pucks_seen=np.array([1]), robots_seen=np.array([1]))


# --------------------------------------------------------------------------------------------
# definitions


def test_overshoot_definition_on_a_known_series() -> None:
    sc = Scenario.paper()
    sc.run.duration = 2000.0
    sc.schedule.events = [ProportionChange(1000.0, [0.8, 0.2])]
    t = np.arange(201) * 10.0
    red = np.where(t <= 1000.0, 0.3, np.where(t < 1500.0, 0.9, 0.8))
    red[(t >= 1500.0) & (t < 1750.0)] = 0.75          # ring back below the new level
    m = tr_.transient_metrics(_series_result(red, sc))
    (ch,) = m["changes"]
    assert m["steady_state"] == pytest.approx([0.3, 0.8])
    assert ch["overshoot"] == pytest.approx(0.1)
    assert ch["overshoot_ratio"] == pytest.approx(0.1 / 0.5)
    assert ch["undershoot"] == pytest.approx(0.05)
    assert m["overshoot_ratio"] == pytest.approx(0.2)
    # one switch per 50-s window: 40 switches over 20 robots x 2000 s
    assert m["switches_per_robot_hour"] == pytest.approx(40 / (20 * 2000 / 3600))


def test_rms_difference() -> None:
    sc = _short(600.0)
    t = np.arange(61)
    a = _series_result(0.3 + 0.0 * t, sc)
    b = _series_result(0.4 + 0.0 * t, sc)
    assert cmp_.rms_difference(a, b) == pytest.approx(0.1)
    assert cmp_.rms_difference(a, a) == 0.0


def test_parse_history_spec_and_subsample() -> None:
    assert tr_.parse_history_spec("1:5") == [1, 2, 3, 4, 5]
    assert tr_.parse_history_spec("10:30:10") == [10, 20, 30]
    assert tr_.parse_history_spec("30, 10,10") == [10, 30]
    hs = tr_.subsample_histories(list(range(1, 201)), 30)
    assert len(hs) == 30 and hs[0] == 1 and hs[-1] == 200 and hs == sorted(set(hs))
    assert tr_.subsample_histories([1, 2, 3], 30) == [1, 2, 3]
    for bad in ("0:5", "x", "5:1", "1:2:3:4", "", "1:5:0", "-3"):
        with pytest.raises(ScenarioError, match="--histories"):
            tr_.parse_history_spec(bad)


# --------------------------------------------------------------------------------------------
# compare


def test_compare_cli_writes_documented_outputs(ti_runtime, tmp_path, capsys) -> None:
    out = tmp_path / "cmp"
    rc = _cli(["compare", "--duration", "1500", "--runs", "2", "--calibration-runs", "1",
               "--calibration-duration", "300", "--out", str(out), "--quiet"])
    assert rc == 0, capsys.readouterr().err
    d = json.loads((out / "compare.json").read_text())
    assert set(d["levels"]) == {"embodied", "des", "ode"}
    for name, lv in d["levels"].items():
        for key in ("wall_seconds", "switches_per_robot_hour", "steady_state",
                    "convergence_time"):
            assert key in lv, (name, key)
        assert len(lv["steady_state"]) == 3 and len(lv["convergence_time"]) == 3
        assert lv["wall_seconds"] > 0 and lv["switches_per_robot_hour"] > 0
        # Each phase's steady state (last quarter) lies between the phase's target, give or
        # take 3 standard errors across runs (no lasting overshoot), and half-way back to
        # where the phase started: within a 500-s phase the swarm covers at least half of the
        # step, and it settles on the side it came from (the mechanism's lag and its bias
        # toward an even split). Paper schedule: red pucks 30 % -> 80 % -> 50 %, robots start
        # at 50 %. A swarm frozen at 0.5 fails phases 0 and 1.
        targets, starts = (0.3, 0.8, 0.5), (0.5, 0.3, 0.8)
        for k, (ss, sd) in enumerate(zip(lv["steady_state"], lv["steady_state_std"],
                                         strict=True)):
            se = max(sd / math.sqrt(lv["runs"]), 0.01)
            lo, hi = sorted((targets[k], 0.5 * (targets[k] + starts[k])))
            assert lo - 3 * se <= ss <= hi + 3 * se, (name, k, ss, se)
    assert d["levels"]["ode"]["runs"] == 1 and d["levels"]["des"]["runs"] == 2
    assert set(d["rms"]) == {"embodied-ode", "des-ode", "embodied-des"}
    assert d["calibration"]["calibrated"] is True
    assert (out / "compare.png").read_bytes()[:8] == PNG
    # the compared scenario carries the calibration; each level's Result loads back
    text = (out / "scenario.toml").read_text()
    assert "\n[model]\n" in text
    for name in ("embodied", "des", "ode"):
        res = Result.load(out / name)
        assert res.scenario.run.duration == 1500.0
        assert [e.time for e in res.scenario.schedule.events] == [500.0, 1000.0]
        assert res.scenario.tasks.initial_puck_fractions[0] == 0.3
        assert [e.puck_fractions[0] for e in res.scenario.schedule.events] == [0.8, 0.5]
    # RMS of the across-run mean red share between two levels: levels that agree differ by
    # the sampling noise of their run means, sigma * sqrt(1/n_a + 1/n_b) per sample (sigma:
    # the per-sample std of the red share across runs, pooled over the two stochastic levels;
    # the ODE has no noise), plus up to 0.06 of systematic difference over the transients
    # (the embodied swarm lags the well-mixed levels after a change). Allowing 1.5 times the
    # noise, a swarm frozen at its start (red share 0.5) must fail against the ODE.
    res = {name: Result.load(out / name) for name in ("embodied", "des", "ode")}
    sigma = math.sqrt(np.mean([np.var(res[n].robot_fraction[:, :, 0], axis=0, ddof=1).mean()
                               for n in ("embodied", "des")]))
    inv_n = {n: 0.0 if n == "ode" else 1.0 / res[n].runs for n in res}
    bound = {}
    for pair, v in d["rms"].items():
        a, b = pair.split("-")
        bound[pair] = 0.06 + 1.5 * sigma * math.sqrt(inv_n[a] + inv_n[b])
        assert 0 <= v < bound[pair], (pair, v, bound[pair])
    ode = res["ode"]
    frozen = _series_result(np.full(len(ode.times), 0.5), ode.scenario)
    assert cmp_.rms_difference(frozen, ode) > max(bound["embodied-ode"], bound["des-ode"])
    # the DES and ODE used the calibrated observation model
    model = d["calibration"]["model"]
    for name in ("des", "ode"):
        om = d["levels"][name]["observation_model"]
        assert om["interval_mean"] == pytest.approx(model["interval_mean"])
        assert om["pucks_mean"] == pytest.approx(model["pucks_mean"])


def test_compare_with_a_model_table_does_not_calibrate(ti_runtime, tmp_path) -> None:
    sc = _short(600.0)
    sc.robots.count = 8
    sc.model = ModelConfig(interval_mean=8.0, pucks_mean=2.0, robots_mean=0.3)
    rep = cmp_.compare(sc, runs=1, seed=2, out=tmp_path / "c", progress=False)
    assert rep.data["calibration"]["calibrated"] is False
    assert rep.scenario.model == sc.model
    assert rep.results["des"].meta["observation_model"]["interval_mean"] == 8.0
    assert rep.results["embodied"].runs == 1
    assert math.isfinite(rep.data["rms"]["des-ode"])


@pytest.mark.parametrize(("argv", "needle"), [
    (["compare", "--runs", "0"], "run.runs must be >= 1"),
    (["compare", "--history", "0"], "controller.puck_history must be >= 1"),
    (["compare", "--robots", "0"], "robots.count must be >= 1"),
    (["compare", "--duration", "100"], "--duration"),
    (["compare", "--duration", "inf"], "--duration must be a finite"),
    (["compare", "--calibration-runs", "0"], "run.runs must be >= 1"),
    (["compare", "nope.toml"], "nope.toml"),
    (["compare", "--runs", "x"], "invalid int value"),
    (["tradeoff", "--histories", "0:5"], "--histories"),
    (["tradeoff", "--histories", "a,b"], "--histories"),
    (["tradeoff", "--ratios", "1,-2"], "--ratios"),
    (["tradeoff", "--points", "1"], "--points"),
    (["tradeoff", "--des-runs", "0"], "--des-runs"),
    (["tradeoff", "--reproduce", "no/such/dir"], "no such directory"),
    (["tradeoff", "bad.toml"], "bad.toml"),
])
def test_bad_input_exits_2_with_one_line(argv, needle, capsys, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bad.toml").write_text("[robots]\ncount = 0\n")
    assert _cli(argv + ["--quiet"]) == 2
    err = capsys.readouterr().err
    assert needle in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "lmms-results").exists()


def test_tradeoff_without_a_change_is_refused(tmp_path) -> None:
    sc = _short()
    sc.schedule.events = []
    with pytest.raises(ScenarioError, match="at least one schedule event"):
        tr_.tradeoff(sc, [1, 5], out=tmp_path)


# --------------------------------------------------------------------------------------------
# tradeoff


def test_tradeoff_cli_small_grid_with_overlay(tmp_path, capsys) -> None:
    sc = _short()
    (tmp_path / "sc.toml").write_text(dumps_toml(sc))
    # stand-ins for a reproduce output: DES results saved as DIR/H<h>/
    rep_dir = tmp_path / "repro"
    for h in (2, 8):
        s = sc.copy()
        s.controller.puck_history = s.controller.robot_history = h
        simulate_des(s, runs=2, seed=1).save(rep_dir / f"H{h}")
    out = tmp_path / "t"
    rc = _cli(["tradeoff", str(tmp_path / "sc.toml"), "--histories", "1:12", "--points", "4",
               "--ratios", "1,4", "--des-runs", "2", "--workers", "1",
               "--reproduce", str(rep_dir), "--out", str(out), "--quiet"])
    assert rc == 0, capsys.readouterr().err
    d = json.loads((out / "tradeoff.json").read_text())
    assert d["subsampled"] is True and len(d["histories"]) <= 4
    assert d["histories"][0] == 1 and d["histories"][-1] == 12
    assert len(d["ode"]) == len(d["histories"])
    for row in d["ode"]:
        assert len(row["convergence_time"]) == 2 and len(row["overshoot_ratio_per_change"]) == 2
        assert row["switches_per_robot_hour"] > 0
    # shorter histories switch more (the paper's claim 3, in the ODE)
    rates = [row["switches_per_robot_hour"] for row in d["ode"]]
    assert rates == sorted(rates, reverse=True)
    hm = d["heatmap"]
    assert len(hm["overshoot_ratio"]) == len(hm["ratios"]) == 3      # 1, 4 and the scenario's
    assert all(len(row) == len(hm["histories"]) for row in hm["overshoot_ratio"])
    assert hm["base_ratio"] in hm["ratios"]
    assert 1 <= len(d["des_check"]) <= 2
    for c in d["des_check"]:
        assert c["des_runs"] == 2 and c["des"]["runs"] == 2
        assert c["history"] in hm["histories"] and c["ratio"] in hm["ratios"]
    assert [e["history"] for e in d["embodied"]] == [2, 8]
    assert (out / "tradeoff.png").read_bytes()[:8] == PNG


def test_compare_accepts_swarm_events_and_alive_agrees(ti_runtime, tmp_path) -> None:
    """A failure of half the robots and an addition: every level applies them at the same
    tick, so the alive counts (certain here) are equal sample by sample at the three levels,
    and compare.json reports the events and each phase's mean alive count."""
    sc = _short(600.0)
    sc.robots.count = 8
    sc.model = ModelConfig(interval_mean=8.0, pucks_mean=2.0, robots_mean=0.3)
    sc.schedule.events = [FailRobots(200.0, fraction=0.5), AddRobots(405.0, 2)]
    rep = cmp_.compare(sc, runs=2, seed=3, out=tmp_path / "c", progress=False)
    emb, des_, ode_ = (rep.results[k] for k in ("embodied", "des", "ode"))
    np.testing.assert_array_equal(emb.alive, des_.alive)
    np.testing.assert_array_equal(emb.alive[:1], ode_.alive)
    assert emb.alive[0, 20] == 8 and emb.alive[0, 21] == 4 and emb.alive[0, -1] == 6
    d = rep.data
    assert [e["action"] for e in d["scenario"]["events"]] == ["fail", "add"]
    for lv in d["levels"].values():
        assert lv["alive_mean"] == [8.0, 4.0, 6.0]
    assert all(math.isfinite(v) for v in d["rms"].values())


def test_prediction_errors_per_pair() -> None:
    levels = {
        "embodied": {"steady_state": [0.34, 0.75], "switches_per_robot_hour": 4.0,
                     "convergence_time": [100.0, None]},
        "des": {"steady_state": [0.33, 0.76], "switches_per_robot_hour": 3.2,
                "convergence_time": [120.0, 500.0]},
        "ode": {"steady_state": [0.335, 0.755], "switches_per_robot_hour": 2.0,
                "convergence_time": [60.0, 400.0]},
    }
    e = cmp_.prediction_errors(levels, {"embodied-ode": 0.02, "des-ode": 0.01,
                                        "embodied-des": 0.03})
    assert set(e) == {"embodied-ode", "des-ode", "embodied-des"}
    ed = e["embodied-des"]
    assert ed["rms"] == 0.03
    assert ed["steady_state_diff"] == pytest.approx([0.01, -0.01])
    assert ed["steady_state_max_abs"] == pytest.approx(0.01)
    assert ed["switch_rate_ratio"] == pytest.approx(1.25)
    assert ed["convergence_time_diff"] == [-20.0, None]
    assert e["des-ode"]["switch_rate_ratio"] == pytest.approx(1.6)


def test_compare_keeps_or_takes_a_model_table(tmp_path) -> None:
    from lmms.cli.compare import compare_scenario

    sc = Scenario.paper(30)
    sc.model = ModelConfig(interval_mean=7.4, pucks_mean=2.5, robots_mean=0.75,
                           pucks_other_rate=2.0, pucks_own_extra=0.7, robots_own_bias=1.0,
                           pucks_repeat=0.2, robots_repeat=0.0)
    cal = tmp_path / "cal.toml"
    save_scenario(sc, cal)
    got, _ = compare_scenario(cal, history=10)            # another H: the table stays
    assert got.model == sc.model and got.controller.puck_history == 10
    big = Scenario.paper(30)
    big.robots.count, big.arena.area, big.pucks.count = 200, 3150.0, 500
    save_scenario(big, tmp_path / "big.toml")
    got, _ = compare_scenario(tmp_path / "big.toml", model=cal)
    assert got.model == sc.model and got.robots.count == 200
    got, notes = compare_scenario(cal, robots=40, model=cal)   # --model wins over --robots
    assert got.model == sc.model
    plain, _ = compare_scenario(cal, plain=True)
    assert plain.model.pucks_other_rate is None and plain.model.pucks_repeat is None
    assert plain.model.pucks_mean == 2.5
    save_scenario(Scenario.paper(), tmp_path / "none.toml")
    with pytest.raises(ScenarioError, match="no \\[model\\] table"):
        compare_scenario(cal, model=tmp_path / "none.toml")

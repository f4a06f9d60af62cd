"""Result: save/load round trip, file format, determinism, concat (hand-built Results)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from lmms.io import atomic_write
from lmms.result import Result, concat
from lmms.scenario import ProportionChange, Scenario

FILES = (
    "scenario.toml",
    "meta.json",
    "timeseries.csv",
    "switches.csv",
    "observations.csv",
    "summary.json",
)
ARRAYS = (
    "times",
    "robot_fraction",
    "puck_fraction",
    "alive",
    "collected",
    "window_starts",
    "switches",
    "observations",
    "pucks_seen",
    "robots_seen",
)


def make_scenario(runs: int = 3, history: int = 10) -> Scenario:
    sc = Scenario.paper(history)
    sc.run.duration = 300.0
    sc.run.runs = runs
    sc.schedule.events = [
        ProportionChange(100.0, [0.8, 0.2]),
        ProportionChange(200.0, [0.5, 0.5]),
    ]
    return sc


def random_result(runs: int = 3, seed: int = 1, history: int = 10) -> Result:
    """Arbitrary (not physically meaningful) arrays: ugly floats test exact round trips."""
    rng = np.random.default_rng(seed)
    sc = make_scenario(runs, history)
    times = np.arange(0.0, 301.0, 10.0)
    s = times.size
    red = rng.random((runs, s))
    rf = np.stack([red, 1.0 - red], axis=-1)
    pred = rng.random((runs, s)) / 3
    pf = np.stack([pred, 1.0 - pred], axis=-1)
    ws = np.arange(0.0, 300.0, 50.0)
    return Result(
        scenario=sc,
        times=times,
        robot_fraction=rf,
        puck_fraction=pf,
        alive=rng.integers(15, 21, size=(runs, s)),
        collected=rng.integers(0, 4, size=(runs, s, 2)),
        window_starts=ws,
        switches=rng.integers(0, 7, size=(runs, ws.size)),
        observations=rng.integers(40, 50, size=runs),
        pucks_seen=rng.integers(50, 90, size=runs),
        robots_seen=rng.integers(10, 40, size=runs),
        meta={"version": "0.1.0", "seed": 0, "backend": "cpu", "wall_time_s": 1.25},
    )


def assert_same(a: Result, b: Result) -> None:
    assert a.scenario == b.scenario
    assert a.meta == b.meta
    for name in ARRAYS:
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape, name
        assert x.dtype.kind == y.dtype.kind, name
        assert np.array_equal(x, y), name


def test_save_writes_every_file(tmp_path):
    out = random_result().save(tmp_path / "res")
    assert out == tmp_path / "res"
    assert sorted(os.listdir(out)) == sorted(FILES)  # no temp files left behind


def test_round_trip_is_exact(tmp_path):
    res = random_result()
    back = Result.load(res.save(tmp_path / "res"))
    assert_same(res, back)
    assert back.runs == 3


def test_round_trip_float_counts_stay_float(tmp_path):
    res = random_result()
    res.alive = res.alive.astype(np.float64)  # integral floats must not come back as ints
    res.window_starts = res.window_starts + 0.1
    back = Result.load(res.save(tmp_path / "res"))
    assert_same(res, back)
    assert back.alive.dtype == np.float64


def test_round_trip_single_run(tmp_path):
    res = random_result(runs=1)
    assert_same(res, Result.load(res.save(tmp_path / "res")))


def test_double_save_is_byte_identical(tmp_path):
    a = random_result().save(tmp_path / "a")
    b = random_result().save(tmp_path / "b")
    for name in FILES:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    # Saving over an existing directory gives the same bytes again.
    random_result().save(a)
    for name in FILES:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_csv_headers_and_rows(tmp_path):
    res = random_result()
    out = res.save(tmp_path / "res")
    ts = (out / "timeseries.csv").read_text().splitlines()
    assert ts[0] == "run,time,task,robot_fraction,puck_fraction,alive,collected"
    assert len(ts) == 1 + 3 * 31 * 2
    row = ts[1 + 31 * 2 + 2 * 1 + 1].split(",")  # run 1, sample 1 (t = 10), task 1 (green)
    assert row[:3] == ["1", "10.0", "green"]
    assert float(row[3]) == res.robot_fraction[1, 1, 1]
    assert int(row[5]) == res.alive[1, 1]
    sw = (out / "switches.csv").read_text().splitlines()
    assert sw[0] == "run,window_start,switches"
    assert len(sw) == 1 + 3 * 6
    obs = (out / "observations.csv").read_text().splitlines()
    assert obs[0] == "run,observations,pucks_seen,robots_seen"
    assert len(obs) == 1 + 3


def test_meta_and_summary_json(tmp_path):
    res = random_result()
    res.meta["robot_ticks_per_s"] = np.float64(2.5e6)  # numpy scalars are written as numbers
    out = res.save(tmp_path / "res")
    meta_text = (out / "meta.json").read_text()
    assert "\n  " in meta_text  # indented
    assert json.loads(meta_text)["robot_ticks_per_s"] == 2.5e6
    summary = json.loads((out / "summary.json").read_text())
    assert summary == json.loads(json.dumps(res.summary()))
    assert len(summary["phases"]) == 3


def test_load_rejects_a_bad_header(tmp_path):
    out = random_result().save(tmp_path / "res")
    text = (out / "switches.csv").read_text()
    (out / "switches.csv").write_text(text.replace("switches\n", "changes\n", 1))
    with pytest.raises(ValueError, match="switches.csv"):
        Result.load(out)


def test_save_rejects_inconsistent_shapes(tmp_path):
    res = random_result()
    res.alive = res.alive[:, :-1]
    with pytest.raises(ValueError, match="alive"):
        res.save(tmp_path / "res")


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path):
    p = tmp_path / "f.txt"
    atomic_write(p, "one\n")
    atomic_write(p, b"two\n")
    assert p.read_bytes() == b"two\n"
    assert os.listdir(tmp_path) == ["f.txt"]


def test_concat_joins_runs():
    a, b = random_result(runs=2, seed=1), random_result(runs=1, seed=2)
    c = concat([a, b])
    assert c.runs == 3
    assert c.scenario.run.runs == 3
    assert c.meta == a.meta
    for name in ("robot_fraction", "alive", "switches", "observations"):
        assert np.array_equal(
            getattr(c, name), np.concatenate([getattr(a, name), getattr(b, name)])
        )
    assert np.array_equal(c.times, a.times)
    assert a.scenario.run.runs == 2  # inputs untouched


def test_concat_rejects_a_different_scenario():
    a, b = random_result(seed=1), random_result(seed=2, history=30)
    with pytest.raises(ValueError, match="scenario"):
        concat([a, b])
    with pytest.raises(ValueError):
        concat([])


def test_round_trip_task_names_needing_quotes(tmp_path):
    res = random_result()
    res.scenario.tasks.names = ['red, "dark"', "gr\neen"]
    back = Result.load(res.save(tmp_path / "res"))
    assert back.scenario.tasks.names == ['red, "dark"', "gr\neen"]
    assert_same(res, back)


def test_round_trip_non_finite_floats(tmp_path):
    res = random_result()
    res.robot_fraction[0, 0, :] = [np.nan, np.inf]
    res.puck_fraction[0, 0, 0] = -np.inf
    back = Result.load(res.save(tmp_path / "res"))
    assert np.array_equal(back.robot_fraction, res.robot_fraction, equal_nan=True)
    assert np.array_equal(back.puck_fraction, res.puck_fraction)


def test_load_rejects_a_short_row(tmp_path):
    out = random_result().save(tmp_path / "res")
    lines = (out / "timeseries.csv").read_text().splitlines()
    lines[5] = lines[5].rsplit(",", 1)[0]
    (out / "timeseries.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match="timeseries.csv"):
        Result.load(out)

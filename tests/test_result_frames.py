"""Result.to_dataframe (the long table of timeseries.csv) and Result.to_xarray (dims run, time,
task), on small DES and ODE results."""

from __future__ import annotations

import numpy as np
import pytest

from lmms import Result, Scenario
from lmms.models.des import simulate_des
from lmms.models.ode import simulate_ode

pd = pytest.importorskip("pandas")


def _scenario(k: int = 2) -> Scenario:
    sc = Scenario.paper(history=10)
    sc.run.duration = 500.0
    if k == 3:
        sc.tasks.names = ["red", "green", "blue"]
        sc.tasks.initial_puck_fractions = [0.2, 0.3, 0.5]
        sc.robots.initial_fractions = [0.4, 0.3, 0.3]
        sc.schedule.events = []
    else:
        sc.schedule.events[0].time, sc.schedule.events[1].time = 200.0, 400.0
    return sc


@pytest.fixture(scope="module")
def des() -> Result:
    return simulate_des(_scenario(), runs=3, seed=4)


def test_dataframe_is_the_timeseries_csv(des, tmp_path):
    """Same columns, rows, order and values as the saved file read by pandas."""
    df = des.to_dataframe()
    des.save(tmp_path)
    pd.testing.assert_frame_equal(df, pd.read_csv(tmp_path / "timeseries.csv"))
    r, s, k = des.robot_fraction.shape
    assert len(df) == r * s * k
    assert list(df.columns) == ["run", "time", "task", "robot_fraction", "puck_fraction",
                                "alive", "collected"]


def test_dataframe_rows_match_the_arrays(des):
    df = des.to_dataframe().set_index(["run", "time", "task"])
    for run, ti, task in [(0, 0, 0), (2, 7, 1), (1, len(des.times) - 1, 0)]:
        row = df.loc[(run, des.times[ti], des.scenario.tasks.names[task])]
        assert row.robot_fraction == des.robot_fraction[run, ti, task]
        assert row.puck_fraction == des.puck_fraction[run, ti, task]
        assert row.collected == des.collected[run, ti, task]
        assert row.alive == des.alive[run, ti]


def test_dataframe_three_tasks_ode(tmp_path):
    res = simulate_ode(_scenario(3))
    df = res.to_dataframe()
    assert list(df.task[:3]) == ["red", "green", "blue"]
    res.save(tmp_path)
    pd.testing.assert_frame_equal(df, pd.read_csv(tmp_path / "timeseries.csv"))


def test_xarray_dims_coords_and_values(des):
    xr = pytest.importorskip("xarray")
    ds = des.to_xarray()
    assert isinstance(ds, xr.Dataset)
    assert ds.robot_fraction.dims == ("run", "time", "task")
    assert ds.alive.dims == ("run", "time")
    assert ds.switches.dims == ("run", "window_start")
    assert list(ds.task.values) == ["red", "green"]
    np.testing.assert_array_equal(ds.time.values, des.times)
    np.testing.assert_array_equal(ds.run.values, np.arange(3))
    np.testing.assert_array_equal(ds.robot_fraction.values, des.robot_fraction)
    np.testing.assert_array_equal(ds.collected.sel(task="green").values, des.collected[:, :, 1])
    np.testing.assert_array_equal(ds.switches.values, des.switches)
    assert "[run]" in ds.attrs["scenario"]
    # the two views agree
    df = des.to_dataframe()
    back = ds[["robot_fraction"]].to_dataframe().reset_index()
    np.testing.assert_array_equal(back.robot_fraction.to_numpy(), df.robot_fraction.to_numpy())


def test_missing_optional_dependency_names_the_extra(des, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "xarray", None)  # makes `import xarray` fail
    with pytest.raises(ImportError, match=r"\.\[xarray\]"):
        des.to_xarray()

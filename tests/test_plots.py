"""Figures build and save as PNG without touching matplotlib's global state."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from lmms import plots
from lmms.result import Result
from lmms.scenario import ProportionChange, Scenario

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def make_result(history: int, runs: int = 3, seed: int = 0) -> Result:
    rng = np.random.default_rng(seed)
    sc = Scenario.paper(history)
    sc.run.duration = 3000.0
    sc.run.runs = runs
    sc.schedule.events = [
        ProportionChange(1000.0, [0.8, 0.2]),
        ProportionChange(2000.0, [0.5, 0.5]),
    ]
    times = np.arange(0.0, 3001.0, 10.0)
    target = np.where(times < 1000, 0.3, np.where(times < 2000, 0.8, 0.5))
    red = np.clip(target + rng.normal(0, 0.05, (runs, times.size)), 0, 1)
    ws = np.arange(0.0, 3000.0, 50.0)
    return Result(
        scenario=sc,
        times=times,
        robot_fraction=np.stack([red, 1 - red], axis=-1),
        puck_fraction=np.broadcast_to(
            np.stack([target, 1 - target], axis=-1), (runs, times.size, 2)
        ).copy(),
        alive=np.full((runs, times.size), 20),
        collected=np.zeros((runs, times.size, 2), dtype=np.int64),
        window_starts=ws,
        switches=rng.poisson(100 / history, (runs, ws.size)),
        observations=np.full(runs, 100),
        pucks_seen=np.full(runs, 140),
        robots_seen=np.full(runs, 60),
    )


RESULTS = [make_result(10), make_result(30, seed=1), make_result(100, runs=1, seed=2)]


def test_build_fig1_one_panel_per_history():
    fig = plots.build_fig1(RESULTS)
    axes = fig.axes
    assert len(axes) == 3
    assert [ax.get_title() for ax in axes] == [
        "Puck and Robot History Length = 10",
        "Puck and Robot History Length = 30",
        "Puck and Robot History Length = 100",
    ]
    assert axes[-1].get_xlabel() == "Simulation Time (seconds)"
    assert all(ax.get_ylim() == (0.0, 1.0) for ax in axes)
    assert all(ax.get_legend() is not None for ax in axes)


def test_build_fig2_one_panel_per_history():
    fig = plots.build_fig2(RESULTS)
    assert len(fig.axes) == 3
    labels = [ax.get_legend().get_texts()[0].get_text() for ax in fig.axes]
    assert [lab.split(" (")[0] for lab in labels] == ["H = 10", "H = 30", "H = 100"]
    assert [ax.get_title() for ax in fig.axes] == [
        f"Puck and Robot History Length = {h}" for h in (10, 30, 100)]
    assert fig.axes[-1].get_xlabel() == "Simulation Time (seconds)"
    assert all(ax.get_ylabel() == "Changes per 50 s" for ax in fig.axes)


def test_thinning_picks_one_sample_per_interval():
    idx = plots._thin(np.arange(0.0, 3001.0, 10.0), 500.0)
    assert idx.tolist() == [0, 50, 100, 150, 200, 250, 300]


def test_fig1_and_fig2_save_png(tmp_path):
    p1 = plots.fig1(RESULTS, tmp_path / "figs" / "fig1.png")
    p2 = plots.fig2(RESULTS, tmp_path / "figs" / "fig2.png")
    assert p1 == tmp_path / "figs" / "fig1.png"
    for p in (p1, p2):
        data = p.read_bytes()
        assert data[:8] == PNG_SIGNATURE
        assert len(data) > 1000
    assert sorted(x.name for x in (tmp_path / "figs").iterdir()) == ["fig1.png", "fig2.png"]


def test_plotting_leaves_matplotlib_global_state_alone(tmp_path):
    # In a fresh interpreter: drawing must neither import pyplot nor choose a backend.
    code = (
        "import sys, matplotlib\n"
        "sys.path.insert(0, sys.argv[1])\n"
        "from test_plots import RESULTS\n"
        "from lmms import plots\n"
        "plots.fig1(RESULTS, sys.argv[2])\n"
        "assert 'matplotlib.pyplot' not in sys.modules\n"
        "get = getattr(matplotlib.rcParams, '_get_backend_or_none', lambda: None)\n"
        "assert get() is None, get()\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "MPLBACKEND"}
    done = subprocess.run(
        [sys.executable, "-c", code, str(Path(__file__).parent), str(tmp_path / "f.png")],
        capture_output=True,
        text=True,
        env=env,
    )
    assert done.returncode == 0, done.stderr

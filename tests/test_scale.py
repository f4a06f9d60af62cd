"""``lmms scale`` and :mod:`lmms.studies.scale`: a tiny study end to end, its input checks, and the
measures on synthetic Results."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from lmms.result import Result
from lmms.scenario import ProportionChange, Scenario, ScenarioError
from lmms.studies import scale

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
GPU = scale.gpu_available()


def lmms(*args):
    return subprocess.run([sys.executable, "-m", "lmms.cli", *args], capture_output=True,
                          text=True, timeout=600)


# -- the command, end to end ---------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("scale")
    p = lmms("scale", "--robots", "60,20", "--duration", "300", "--runs", "2", "--seed", "3",
             "--threads", "1", "--quiet", "--out", str(out))
    return p, out


def test_tiny_study_writes_parseable_outputs(tiny):
    p, out = tiny
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == f"wrote {out}"
    header = (out / "scale.csv").read_text().splitlines()[0].split(",")
    assert header == list(scale.scale_columns(3))
    for col in ("robots", "area", "pucks", "wall_seconds", "robot_ticks_per_second",
                "bytes_per_robot", "convergence_time_1", "convergence_time_2", "abs_error",
                "steady_state_std", "switches_per_robot_hour", "pucks_per_robot_hour",
                "driver"):
        assert col in header
    rows = scale.read_scale_csv(out / "scale.csv")
    assert [r["robots"] for r in rows] == [20, 60]
    assert [r["runs"] for r in rows] == [2, 2]
    assert [r["area"] for r in rows] == [315.0, 945.0]  # constant density
    assert [r["pucks"] for r in rows] == [50, 150]
    for r in rows:
        assert r["driver"] == "env" and r["mode"] == "constant-density"
        assert r["robot_ticks_per_second"] > 0 and r["wall_seconds"] > r["step_seconds"] > 0
        # a small world's fields are about a megabyte whatever its size (the size ladder's
        # floors, lmms.kernels.shapes), so per robot that is large here; in all, small
        assert 0 < r["bytes_per_robot"] * r["runs"] * r["robots"] < 4 * 2**20
        # abs_error (max over phases of |settled red share - target|): a swarm that did not
        # adapt would stay at its start, 0.5, and show 0.3 (the 0.8 phase); this one must beat
        # that by 2 standard errors of the across-run mean, at most sqrt(0.25 / (N runs))
        # (binomial robot shares at p = 1/2).
        se = math.sqrt(0.25 / (r["robots"] * r["runs"]))
        assert 0 <= r["abs_error"] <= 0.3 - 2 * se, (r["robots"], r["abs_error"], se)
        # a swarm keeps switching in its steady state: it fluctuates (a frozen one shows 0),
        # but by less than twice the binomial std of one swarm's red share, sqrt(0.25 / N)
        assert 0 < r["steady_state_std"] < 2 * math.sqrt(0.25 / r["robots"])
        assert r["switches_per_robot_hour"] > 0 and r["pucks_per_robot_hour"] > 0
    data = (out / "scale.png").read_bytes()
    assert data[:8] == PNG_SIGNATURE and len(data) > 1000
    info = json.loads((out / "scale.json").read_text())
    assert info["robots"] == [20, 60] and info["mode"] == "constant-density"
    assert [e["time"] for e in info["events"]] == [100.0, 200.0]
    # one result directory per N, and the rows are what the measures give on them
    for r in rows:
        res = Result.load(out / f"N{r['robots']}")
        assert res.runs == 2 and res.scenario.robots.count == r["robots"]
        assert [e.time for e in res.scenario.schedule.events] == [100.0, 200.0]
        assert scale.scale_row(res, r["bytes_per_robot"], "constant-density") == r
    assert not list(out.rglob("*.tmp"))


@pytest.mark.parametrize("args,needle", [
    (["--robots", "0"], "--robots"),
    (["--robots", "x"], "'x'"),
    (["--robots", "20,,200"], "--robots"),
    (["--robots", "20,20"], "more than once"),
    (["--robots", "20,2000", "--mode", "fixed-arena"], "--robots 2000 (fixed-arena)"),
    (["--mode", "dense"], "--mode"),
    (["--duration", "-5"], "run.duration"),
    (["--runs", "0"], "--runs"),
    (["--history", "0"], "--history"),
    (["--robots", "900000000"], "--robots 900000000"),
])
def test_bad_input_exits_2_with_one_line(args, needle):
    p = lmms("scale", *args, "--quiet")
    assert p.returncode == 2, p.stderr
    assert needle in p.stderr
    assert "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    assert p.stdout == ""


@pytest.mark.skipif(GPU, reason="a CUDA device is present")
def test_gpu_backend_without_cuda_is_a_one_line_error():
    p = lmms("scale", "--robots", "20", "--duration", "300", "--backend", "gpu", "--quiet")
    assert p.returncode == 2
    assert "--backend gpu" in p.stderr and "CUDA" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


@pytest.mark.skipif(not GPU, reason="needs a CUDA device")
def test_gpu_backend_runs(tmp_path):
    p = lmms("scale", "--robots", "20,2000", "--duration", "300", "--runs", "1",
             "--backend", "gpu", "--quiet", "--out", str(tmp_path))
    assert p.returncode == 0, p.stderr
    rows = scale.read_scale_csv(tmp_path / "scale.csv")
    assert [r["driver"] for r in rows] == ["env", "robot"]
    assert Result.load(tmp_path / "N2000").meta["backend"] == "gpu"


# -- scenarios -------------------------------------------------------------------------------


def test_parse_robots():
    assert scale.parse_robots("2000, 20,200") == [20, 200, 2000]
    assert scale.parse_robots("2_000_000") == [2_000_000]
    for bad in ("", "0", "-5", "1.5", "2e6", "20,x"):
        with pytest.raises(ScenarioError):
            scale.parse_robots(bad)


def test_modes_and_runs():
    cd = scale.scale_scenario(2000, "constant-density", duration=3000.0, runs=4)
    assert cd.arena.area == pytest.approx(315.0 * 100) and cd.pucks.count == 5000
    assert cd.run.runs == 4 and cd.robots.count == 2000
    assert [e.time for e in cd.schedule.events] == [1000.0, 2000.0]
    assert scale.scale_scenario(scale.LARGE_N, runs=4).run.runs == 1
    fa = scale.scale_scenario(1000, "fixed-arena")
    assert (fa.arena.area, fa.pucks.count, fa.robots.count) == (315.0, 50, 1000)
    with pytest.raises(ScenarioError, match="--robots 2000 .fixed-arena."):
        scale.scale_scenario(2000, "fixed-arena")
    long = scale.scale_scenario(20, duration=40000.0)
    assert [e.time for e in long.schedule.events] == [10000.0, 20000.0]


def test_plan_checks_every_size_first_and_memory():
    with pytest.raises(ScenarioError, match="--robots 2000 "):
        scale.plan_study([20, 2000], "fixed-arena")
    with pytest.raises(ScenarioError,
                       match=r"--robots 20000 \(constant-density\): needs .* the limit is"):
        scale.plan_study([20, 20000], memory_limit=10**7)
    assert [s.robots.count for s in scale.plan_study([200, 20])] == [20, 200]


# -- measures on synthetic Results -----------------------------------------------------------


def synthetic(red: np.ndarray, duration: float = 3000.0, n: int = 100) -> Result:
    """A Result whose red robot share is ``red`` (R, S), samples every 10 s."""
    sc = Scenario.paper()
    sc.robots.count = n
    sc.run.duration = duration
    sc.schedule.events = [ProportionChange(duration / 3, [0.8, 0.2]),
                          ProportionChange(2 * duration / 3, [0.5, 0.5])]
    R, S = red.shape
    rf = np.stack([red, 1.0 - red], axis=-1)
    W = int(duration // 50)
    return Result(
        scenario=sc, times=np.arange(S) * 10.0, robot_fraction=rf,
        puck_fraction=np.full((R, S, 2), 0.5), alive=np.full((R, S), n),
        collected=np.ones((R, S, 2), dtype=np.int64), window_starts=np.arange(W) * 50.0,
        switches=np.full((R, W), 2, dtype=np.int64), observations=np.ones(R, np.int64),
        pucks_seen=np.ones(R, np.int64), robots_seen=np.ones(R, np.int64),
        meta={"wall_seconds": 2.0, "step_seconds": 1.0, "robot_ticks_per_second": 5e6,
              "driver": "env"})


def test_steady_state_std_ignores_drift_and_run_count():
    S = 301
    t = np.arange(S) * 10.0
    wiggle = 0.02 * (-1.0) ** np.arange(S)
    red = np.vstack([0.4 + 1e-5 * t + wiggle, 0.6 - 2e-5 * t - wiggle])
    std = scale.steady_state_std(synthetic(red))
    assert std == pytest.approx(0.02, rel=0.05)  # the drift is not counted
    # one run or two: the same per-run fluctuation
    assert scale.steady_state_std(synthetic(red[:1])) == pytest.approx(std, rel=0.05)


def test_steady_state_std_falls_as_inverse_sqrt_n():
    """Independent binomial shares of N robots: the measure tracks sqrt(p (1 - p) / N). Each
    phase's last quarter has 26 samples (24 degrees of freedom after the line fit), so one
    run-phase std has a relative standard error of about 1 / sqrt(2 * 24) = 0.14 and the mean
    of 16 runs x 3 phases about 0.02: the 10 % tolerance is 5 standard errors."""
    g = np.random.default_rng(0)
    p = 0.4
    for n in (20, 2000, 200000):
        red = g.binomial(n, p, size=(16, 301)) / n
        want = math.sqrt(p * (1 - p) / n)
        assert scale.steady_state_std(synthetic(red, n=n)) == pytest.approx(want, rel=0.1)


def test_scale_row_and_csv_round_trip(tmp_path):
    # the sample at a change's time shows the state just before it (as the runner records)
    red = np.full((2, 301), 0.33)
    red[:, 101:] = 0.72
    red[:, 201:] = 0.5
    res = synthetic(red)
    row = scale.scale_row(res, 321.5, "fixed-arena")
    assert row["robots"] == 100 and row["runs"] == 2 and row["pucks"] == 50
    assert row["area"] == 315.0 and row["driver"] == "env"
    assert row["abs_error"] == pytest.approx(0.08)  # phase 1 settles at 0.72 for 0.8
    assert row["convergence_time_0"] == 0.0
    assert 0 < row["convergence_time_1"] <= 100 and 0 < row["convergence_time_2"] <= 100
    assert row["steady_state_std"] == pytest.approx(0.0, abs=1e-12)
    assert (row["wall_seconds"], row["step_seconds"], row["robot_ticks_per_second"]) == (
        2.0, 1.0, 5e6)
    assert row["switches_per_robot_hour"] == pytest.approx(2 * 60 / 3000 * 3600 / 100)
    assert row["pucks_per_robot_hour"] == pytest.approx(2 * 301 / 100 / (3000 / 3600))
    assert row["bytes_per_robot"] == 321.5 and row["mode"] == "fixed-arena"
    never = dict(row, convergence_time_0=None, robots=200)
    path = tmp_path / "scale.csv"
    path.write_text(scale.scale_csv([row, never]))
    assert scale.read_scale_csv(path) == [row, never]


def test_figure_has_three_log_panels_and_reference_line(tmp_path):
    rows = []
    for n in (20, 200, 2000, 20000):
        rows.append({"robots": n, "robot_ticks_per_second": 1e6 * math.log10(n),
                     "driver": "env" if n < 400 else "robot", "convergence_time_0": 50.0,
                     "convergence_time_1": 300.0, "convergence_time_2": None if n == 200
                     else 200.0, "steady_state_std": 0.1 / math.sqrt(n)})
    fig = scale.build_scale_figure(rows)
    a1, a2, a3 = fig.axes
    assert (a1.get_xscale(), a1.get_yscale(), a3.get_yscale()) == ("log", "log", "log")
    assert [ln.get_label() for ln in a2.get_lines()] == ["phase 1", "phase 2"]
    ref = [ln for ln in a3.get_lines() if "N^{-1/2}" in ln.get_label()]
    assert len(ref) == 1
    assert scale.scale_figure(rows, tmp_path / "s.png").read_bytes()[:8] == PNG_SIGNATURE


def test_a_study_too_short_for_three_phases_runs_at_constant_proportions():
    """Below SHORT_STUDY_S (e.g. the issue's --duration 20 throughput check) there is no room
    for the paper's changes: no events, one switch window spanning the run."""
    sc = scale.scale_scenario(1000, duration=20.0, runs=1)
    assert sc.schedule.events == [] and sc.run.duration == 20.0
    assert sc.run.switch_window == 20.0
    assert scale.scale_scenario(1000, duration=150.0).schedule.events  # three phases again

"""``lmms sweep`` and :mod:`lmms.studies.sweep`: sweep files and their errors, points and
batches, resumable point directories, and the Dask executor on a real ``LocalCluster`` (two
single-threaded worker processes), a worker killed mid-sweep included."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from lmms.cli import main
from lmms.result import Result
from lmms.scenario import ScenarioError
from lmms.studies import sweep as sw

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

#: The acceptance sweep: 2 history lengths x 3 seeds, short runs (three 50-s-window phases).
ACCEPTANCE = """\
base = "paper"
runs = 2
seeds = [0, 1, 2]
duration = 150.0
[zip]
"controller.puck_history" = [10, 30]
"controller.robot_history" = [10, 30]
"""


def lmms(*args):
    return subprocess.run([sys.executable, "-m", "lmms.cli", *args], capture_output=True,
                          text=True, timeout=600)


def write(tmp_path: Path, text: str, name: str = "sweep.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def without_wall(path: Path) -> pd.DataFrame:
    return pd.read_csv(path).drop(columns="wall_seconds")


# -- the sweep file ---------------------------------------------------------------------------


def test_points_are_grid_times_zip_times_seeds_in_order(tmp_path):
    s = sw.load_sweep(write(tmp_path, """
runs = 3
seeds = [5, 7]
[set]
"robots.count" = 30
[grid]
"arena.area" = [315, 630]
"controller.grasp_any_type" = [true, false]
[zip]
"controller.puck_history" = [10, 50]
"controller.robot_history" = [20, 60]
"""))
    assert s.fields == ["arena.area", "controller.grasp_any_type", "controller.puck_history",
                        "controller.robot_history"]
    assert s.axes == [["arena.area"], ["controller.grasp_any_type"],
                      ["controller.puck_history", "controller.robot_history"]]
    assert len(s.points) == 2 * 2 * 2 * 2
    first, second, third = s.points[:3]
    assert first.values == {"arena.area": 315.0, "controller.grasp_any_type": True,
                            "controller.puck_history": 10, "controller.robot_history": 20}
    assert (first.seed, second.seed) == (5, 7)  # seeds vary fastest, then the zip
    assert third.values["controller.puck_history"] == 50
    assert first.name == ("arena.area=315.0,controller.grasp_any_type=true,"
                          "controller.puck_history=10,controller.robot_history=20,seed=5")
    sc = first.scenario
    assert (sc.run.runs, sc.run.seed, sc.robots.count, sc.arena.area) == (3, 5, 30, 315.0)
    assert isinstance(sc.arena.area, float)  # canonical: an int given for a float field
    assert len({p.name for p in s.points}) == len({p.digest for p in s.points}) == 16
    # the paper's schedule is kept at the paper's duration
    assert [e.time for e in sc.schedule.events] == [10000.0, 20000.0]


def test_duration_moves_the_paper_changes_and_drops_late_file_events(tmp_path):
    s = sw.load_sweep(write(tmp_path, 'duration = 3000\n[grid]\n"robots.count" = [20]\n'))
    assert [e.time for e in s.points[0].scenario.schedule.events] == [1000.0, 2000.0]
    assert s.points[0].scenario.run.runs == 30  # the base's runs and seed by default
    write(tmp_path, "[run]\nduration = 30000.0\n", "base.toml")
    s = sw.load_sweep(write(tmp_path, 'base = "base.toml"\nduration = 15000\n'
                                      '[grid]\n"robots.count" = [20]\n'))
    assert [e.time for e in s.points[0].scenario.schedule.events] == [10000.0]


@pytest.mark.parametrize("text,needle", [
    ('bogus = 1\n[grid]\n"robots.count" = [20]\n', "unknown key 'bogus'"),
    ('[grid]\n"robots.cont" = [20]\n', "did you mean 'robots.count'"),
    ('[grid]\n"robot.count" = [20]\n', "unknown field 'robot.count'"),
    ('[grid]\n"robots" = [20]\n', "must name a scenario field"),
    ('[grid]\n"robots.count" = []\n', "empty list"),
    ("[grid]\n", "the grid is empty"),
    ('runs = 2\n', "the grid is empty"),
    ('[grid]\n"robots.count" = [20, 0]\n', "robots.count must be >= 1, got 0"),
    ('[grid]\n"robots.count" = ["many"]\n', "robots.count must be an integer"),
    ('[grid]\n"robots.count" = 20\n', "must be a list of values"),
    ('[grid]\n"robots.count" = [20, 20]\n', "are the same scenario"),
    ('[grid]\n"run.seed" = [1, 2]\n', "top-level key 'seeds'"),
    ('[zip]\n"controller.puck_history" = [10, 30]\n"controller.robot_history" = [10]\n',
     "same length"),
    ('seeds = []\n[grid]\n"robots.count" = [20]\n', "seeds must be a non-empty list"),
    ('runs = 0\n[grid]\n"robots.count" = [20]\n', "runs must be an integer >= 1"),
    ('metric = "speed"\n[grid]\n"robots.count" = [20]\n', "metric must be one of"),
    ('duration = 100\n[grid]\n"robots.count" = [20]\n', "duration must be >= 150 s"),
    ('base = "nowhere.toml"\n[grid]\n"robots.count" = [20]\n', "cannot read scenario file"),
    ('[set]\n"robots.count" = -1\n[grid]\n"pucks.count" = [50]\n', "[set]: robots.count"),
    ('[grid\n', "sweep.toml"),
    # one point the kernels cannot compile: refused before any point runs
    (f'base = {str(Path(__file__).resolve().parents[1] / "examples" / "three_tasks.toml")!r}\n'
     '[set]\n"tasks.weights" = [1.0, 2.0, 3.0]\n'
     '[grid]\n"controller.rule" = ["jones2003", "threshold"]\n',
     "point controller.rule=threshold, seed=0: controller.rule = 'threshold'"),
])
def test_bad_sweep_files_exit_2_with_one_line_and_run_nothing(tmp_path, capsys, text, needle):
    f = write(tmp_path, text)
    out = tmp_path / "out"
    assert main(["sweep", str(f), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert needle in err
    assert err.startswith("lmms: error: ") and len(err.strip().splitlines()) == 1
    assert "Traceback" not in err
    assert not out.exists()


def test_the_example_sweep_file_is_valid():
    s = sw.load_sweep(Path(__file__).resolve().parents[1] / "examples" / "sweep.toml")
    assert len(s.points) == 2 * 3 * 3
    assert [len(t) for t in sw.plan_tasks(s.points)] == [3] * 6  # robots x seed share a world


def test_dask_missing_exits_2_naming_the_extra(tmp_path, capsys, monkeypatch):
    f = write(tmp_path, ACCEPTANCE)
    for mod in ("dask", "dask.distributed", "distributed"):
        monkeypatch.setitem(sys.modules, mod, None)  # "import dask.distributed" now fails
    out = tmp_path / "out"
    assert main(["sweep", str(f), "--executor", "dask", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert 'pip install -e ".[cluster]"' in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("args,needle", [
    (["--scheduler", "tcp://127.0.0.1:1"], "--scheduler needs --executor dask"),
    (["--executor", "dask", "--scheduler", "tcp://127.0.0.1:1", "--workers", "2"],
     "--workers sizes the LocalCluster"),
    (["--workers", "0"], "--workers must be >= 1"),
])
def test_bad_executor_options_exit_2(tmp_path, capsys, args, needle):
    f = write(tmp_path, ACCEPTANCE)
    assert main(["sweep", str(f), *args, "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


# -- points, hashes, batches --------------------------------------------------------------------


def test_digest_follows_the_scenario_not_the_threads():
    s = sw.parse_sweep({"seeds": [0, 1], "grid": {"robots.count": [20, 30]}})
    a = s.points[0]
    assert sw.scenario_digest(a.scenario) == a.digest
    assert sw.scenario_digest(a.scenario.with_run(threads=7)) == a.digest
    assert sw.scenario_digest(a.scenario.with_run(runs=3)) != a.digest
    assert len({p.digest for p in s.points}) == 4


def test_point_names_are_safe_and_bounded():
    assert sw.point_name({"tasks.names": ["a b", "c/d"]}, 3) == 'tasks.names=__a_b_,_c_d__,seed=3'
    long = sw.point_name({"x.y": "z" * 400}, 0)
    assert len(long) <= 150 and "~" in long
    assert long != sw.point_name({"x.y": "z" * 401}, 0)


def test_batches_group_points_that_differ_only_in_histories():
    s = sw.parse_sweep({"runs": 2, "seeds": [0, 1], "duration": 300,
                        "grid": {"robots.count": [20, 30]},
                        "zip": {"controller.puck_history": [10, 30, 100],
                                "controller.robot_history": [10, 30, 100]}})
    tasks = sw.plan_tasks(s.points, 1)
    assert [len(t) for t in tasks] == [3, 3, 3, 3]
    for t in tasks:
        assert len({(p.seed, p.scenario.robots.count) for p in t}) == 1
    # split until every one of 6 workers has a batch; a point is never split
    assert sorted(len(t) for t in sw.plan_tasks(s.points, 6)) == [1, 1, 2, 2, 3, 3]
    assert len(sw.plan_tasks(s.points, 100)) == 12
    # a memory limit below two points' world puts each point in a batch of its own
    assert len(sw.plan_tasks(s.points, 1, limit=1)) == 12


def test_point_dirs_are_replaced_whole_and_leftovers_removed(tmp_path):
    s = sw.parse_sweep({"runs": 2, "duration": 150, "grid": {"robots.count": [20]}})
    p = s.points[0]
    res = synthetic_result(p.scenario)
    assert sw.point_status(tmp_path, p) == "new"
    meta = sw.write_point(tmp_path, p, res, {"wall_seconds": 2.0})
    d = tmp_path / "points" / p.name
    assert sw.point_status(tmp_path, p) == "done"
    assert meta["digest"] == p.digest and len(meta["rows"]) == 3
    assert Result.load(d).scenario == p.scenario
    (d / "stale.txt").write_text("from an older point")
    other = sw.parse_sweep({"runs": 3, "duration": 150, "grid": {"robots.count": [20]}}).points[0]
    assert other.name == p.name and sw.point_status(tmp_path, other) == "changed"
    sw.write_point(tmp_path, other, synthetic_result(other.scenario), {"wall_seconds": 1.0})
    assert not (d / "stale.txt").exists() and sw.point_status(tmp_path, other) == "done"
    (tmp_path / "points" / f".{p.name}.1.ab.tmp").mkdir()
    assert len(sw.remove_leftovers(tmp_path)) == 1
    assert [x.name for x in (tmp_path / "points").iterdir()] == [p.name]


def synthetic_result(sc) -> Result:
    """A Result of ``sc``'s shape with made-up numbers (no simulation)."""
    g = np.random.default_rng(0)
    r, k = sc.run.runs, sc.n_tasks
    s = int(round(sc.run.duration / sc.run.sample_interval)) + 1
    w = int(round(sc.run.duration / sc.run.switch_window))
    red = g.uniform(0.2, 0.8, (r, s))
    return Result(scenario=sc, times=np.arange(s) * sc.run.sample_interval,
                  robot_fraction=np.stack([red, 1 - red], -1),
                  puck_fraction=np.full((r, s, k), 0.5), alive=np.full((r, s), 20),
                  collected=g.integers(0, 3, (r, s, k)), window_starts=np.arange(w) * 50.0,
                  switches=g.integers(0, 5, (r, w)), observations=np.full(r, 100),
                  pucks_seen=np.full(r, 150), robots_seen=np.full(r, 60), meta={})


def test_phase_pucks_rate_counts_each_interval_once():
    s = sw.parse_sweep({"runs": 2, "duration": 150, "grid": {"robots.count": [20]}})
    res = synthetic_result(s.points[0].scenario)
    res.collected[:] = 0
    res.collected[:, 1:, 0] = 1  # one red puck per 10-s sample interval, 20 robots
    assert sw.phase_pucks_rates(res) == pytest.approx([360 / 20] * 3)


def test_figure_draws_numeric_and_categorical_axes(tmp_path):
    rows = []
    for h in (10, 30):
        for names in ('["red","green"]', '["r","g"]'):
            for seed in (0, 1):
                for ph in (0, 1):
                    rows.append({"controller.puck_history": str(h), "tasks.names": names,
                                 "seed": seed, "phase": ph, "target_red": 0.3,
                                 "abs_error": 0.01 * h + seed, "convergence_time": None})
    fig = sw.build_sweep_figure(rows, [["controller.puck_history"], ["tasks.names"]])
    assert len(fig.axes) == 2 and len(fig.axes[0].get_lines()) >= 2
    fig = sw.build_sweep_figure(rows, [["tasks.names"]], "convergence_time")  # all empty
    assert len(fig.axes) == 2
    with pytest.raises(ValueError):
        sw.build_sweep_figure(rows, [["tasks.names"]], "nope")


def test_changed_sweep_recomputes_only_changed_points(tmp_path):
    base = {"runs": 2, "duration": 150, "grid": {"robots.count": [20, 30]}}
    s = sw.parse_sweep(base)
    for p in s.points:
        sw.write_point(tmp_path, p, synthetic_result(p.scenario), {"wall_seconds": 1.0})
    grown = sw.parse_sweep(base | {"grid": {"robots.count": [20, 30, 40]}})
    assert [sw.point_status(tmp_path, p) for p in grown.points] == ["done", "done", "new"]
    moved = sw.parse_sweep(base | {"set": {"pucks.count": 60}})
    assert [sw.point_status(tmp_path, p) for p in moved.points] == ["changed", "changed"]


def test_scenario_errors_are_one_line():
    with pytest.raises(ScenarioError) as e:
        sw.parse_sweep({"grid": {"robots.count": [20, 10**6]}}, source="s.toml")
    msg = str(e.value)
    assert msg.startswith("s.toml: point robots.count=1000000, seed=0: ") and "\n" not in msg


# -- simulations: local and Dask -----------------------------------------------------------------


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The acceptance sweep run with the local executor through the command line."""
    tmp = tmp_path_factory.mktemp("sweep-local")
    f = write(tmp, ACCEPTANCE)
    out = tmp / "local"
    p = lmms("sweep", str(f), "--out", str(out), "--workers", "1")
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == f"wrote {out}"
    return f, out, p.stderr


@pytest.fixture(scope="module")
def cluster():
    """A real Dask LocalCluster: two single-threaded worker processes, no fixed ports."""
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None,
                                  scheduler_kwargs={"dashboard_address": ":0"}) as c:
        yield c


def test_local_sweep_writes_a_tidy_table_and_point_dirs(reference):
    f, out, stderr = reference
    df = pd.read_csv(out / "sweep.csv")
    assert list(df.columns) == list(sw.csv_columns(["controller.puck_history",
                                                     "controller.robot_history"]))
    assert len(df) == 6 * 3  # points x phases
    assert df["seed"].tolist()[::3] == [0, 1, 2, 0, 1, 2]
    assert df["controller.puck_history"].tolist()[::9] == [10, 30]
    assert (df["runs"] == 2).all() and df["target_red"].tolist()[:3] == [0.3, 0.8, 0.5]
    for col in ("robot_red_mean", "abs_error", "switches_per_robot_hour",
                "pucks_per_robot_hour", "wall_seconds"):
        assert df[col].notna().all() and (df[col] >= 0).all(), col
    info = json.loads((out / "sweep.json").read_text())
    assert info["executor"] == "local" and len(info["ran"]) == 6 and info["skipped"] == []
    assert len(info["batches"]) == 3  # one batched world per seed
    assert info["sweep"]["seeds"] == [0, 1, 2] and info["machine"]["cpus"] >= 1
    assert (out / "sweep.png").read_bytes()[:8] == PNG_SIGNATURE
    assert stderr.count(" ran ") == 6
    for name in df["point"].unique():
        d = out / "points" / name
        meta = json.loads((d / "point.json").read_text())
        res = Result.load(d)
        assert res.runs == 2 and meta["digest"] == sw.scenario_digest(res.scenario)


def test_dask_gives_the_same_csv_as_local(reference, tmp_path):
    f, ref, _ = reference
    out = tmp_path / "dask"
    p = lmms("sweep", str(f), "--executor", "dask", "--workers", "2", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == f"wrote {out}"  # workers print nothing on stdout
    assert "Traceback" not in p.stderr
    pd.testing.assert_frame_equal(without_wall(out / "sweep.csv"), without_wall(ref / "sweep.csv"))
    info = json.loads((out / "sweep.json").read_text())
    assert info["executor"] == "dask" and info["cluster"]["workers"] == 2
    for d in (ref / "points").iterdir():
        for name in ("timeseries.csv", "switches.csv", "observations.csv", "summary.json",
                     "scenario.toml"):
            assert (out / "points" / d.name / name).read_bytes() == (d / name).read_bytes()


def test_deleting_a_point_recomputes_only_that_point(reference, cluster, tmp_path):
    f, ref, _ = reference
    out = tmp_path / "resumed"
    shutil.copytree(ref, out)
    sweep = sw.load_sweep(f)
    gone = sweep.points[4].name
    shutil.rmtree(out / "points" / gone)
    seen = []
    rep = sw.run_sweep(sweep, out, "dask", scheduler=cluster.scheduler_address,
                       on_point=lambda name, status, meta: seen.append((name, status)))
    assert rep.ran == [gone]
    assert sorted(rep.skipped) == sorted(p.name for p in sweep.points if p.name != gone)
    assert seen.count((gone, "ran")) == 1 and len(seen) == 6
    before, after = pd.read_csv(ref / "sweep.csv"), pd.read_csv(out / "sweep.csv")
    pd.testing.assert_frame_equal(after.drop(columns="wall_seconds"),
                                  before.drop(columns="wall_seconds"))
    kept = after["point"] != gone  # skipped points keep the wall time they were run with
    assert (after["wall_seconds"][kept] == before["wall_seconds"][kept]).all()
    # a finished sweep reruns without starting anything
    rep = sw.run_sweep(sweep, out, "dask", scheduler="tcp://127.0.0.1:1")
    assert rep.ran == [] and len(rep.skipped) == 6


def test_a_worker_killed_mid_sweep_has_its_batch_retried(reference, cluster, tmp_path):
    from dask.distributed import Client

    f, ref, _ = reference
    out = tmp_path / "killed"
    shutil.copytree(ref, out)
    sweep = sw.load_sweep(f)
    gone = [sweep.points[4].name]  # one batch, killed while it runs, then run again
    for name in gone:
        shutil.rmtree(out / "points" / name)
    outcome = {}

    def sweep_thread():
        try:
            outcome["report"] = sw.run_sweep(sweep, out, "dask",
                                             scheduler=cluster.scheduler_address)
        except BaseException as err:  # noqa: BLE001 - re-raised by the test below
            outcome["error"] = err

    with Client(cluster.scheduler_address) as client:
        t = threading.Thread(target=sweep_thread)
        t.start()
        killed = None
        deadline = time.monotonic() + 120
        while killed is None and time.monotonic() < deadline and t.is_alive():
            busy = client.run(lambda dask_worker: (os.getpid(), len(dask_worker.state.executing)))
            for pid, n in busy.values():
                if n:
                    os.kill(pid, signal.SIGKILL)
                    killed = pid
                    break
            time.sleep(0.02)
        t.join(timeout=300)
    assert "error" not in outcome, outcome.get("error")
    assert killed is not None, "no batch was seen running"
    rep = outcome["report"]
    assert sorted(rep.ran) == sorted(gone)
    assert killed not in {b["pid"] for b in rep.info["batches"]}  # it never finished one
    pd.testing.assert_frame_equal(without_wall(out / "sweep.csv"), without_wall(ref / "sweep.csv"))


def test_a_batch_that_keeps_failing_fails_the_sweep(cluster, tmp_path):
    from lmms.studies.scale import gpu_available

    if gpu_available():
        pytest.skip("needs a machine without CUDA: the gpu backend must fail there")
    f = write(tmp_path, ACCEPTANCE.replace("seeds = [0, 1, 2]", "seeds = [0]")
              + '[set]\n"run.backend" = "gpu"\n')
    out = tmp_path / "out"
    with pytest.raises(sw.SweepFailed, match="failed after 0 retries.*CUDA"):
        sw.run_sweep(sw.load_sweep(f), out, "dask", scheduler=cluster.scheduler_address,
                     retries=0)
    assert not any((out / "points").glob("*=*"))  # nothing finished, nothing half-written


def test_a_failed_sweep_exits_1_with_one_line(tmp_path, capsys, monkeypatch):
    def failing(*args, **kwargs):
        raise sw.SweepFailed("batch of 1 point(s) (x, ...) failed after 2 retries: boom")

    monkeypatch.setattr(sw, "run_sweep", failing)
    assert main(["sweep", str(write(tmp_path, ACCEPTANCE)), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err == "lmms: error: batch of 1 point(s) (x, ...) failed after 2 retries: boom\n"

"""Checkpoints and resume (issue 12): a run killed at any point and resumed ends with exactly
the bytes of an uninterrupted run; nothing of a killed run survives it; the output directory
is checked before anything runs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lmms import checkpoint, simulate
from lmms.checkpoint import Checkpointing
from lmms.scenario import AddRobots, FailRobots, ProportionChange, Scenario, ScenarioError

FIELDS = ("robot_fraction", "puck_fraction", "alive", "switches", "observations", "collected",
          "pucks_seen", "robots_seen")


def lmms(*args, **kw):
    return subprocess.run([sys.executable, "-m", "lmms.cli", *args], capture_output=True,
                          text=True, timeout=600, **kw)


def perturbed(driver: str) -> Scenario:
    sc = Scenario.paper(10)
    sc.run.duration = 1000.0
    sc.run.driver = driver
    sc.schedule.events = [ProportionChange(250.0, [0.8, 0.2]), FailRobots(300.0, fraction=0.5),
                          AddRobots(600.0, 4)]
    return sc


@pytest.mark.parametrize("driver", ["env", "robot"])
def test_checkpointed_and_resumed_runs_equal_the_uninterrupted_one(driver, tmp_path):
    sc = perturbed(driver)
    plain = simulate(sc, runs=3, seed=1, progress=False)
    ck = Checkpointing(tmp_path / "ck", 300.0)
    with_ck = simulate(sc, runs=3, seed=1, progress=False, checkpoint=ck)
    man = json.loads((tmp_path / "ck" / "manifest.json").read_text())
    assert man["tick"] == 9000 and man["next_event"] == 3  # last checkpoint: 900 s
    assert sorted(p.name for p in (tmp_path / "ck").iterdir()) == ["manifest.json",
                                                                   "share-0-9000.npz"]
    resumed = simulate(sc, runs=3, seed=1, progress=False, checkpoint=ck)  # from 900 s
    for key in FIELDS:
        np.testing.assert_array_equal(getattr(plain, key), getattr(with_ck, key), key)
        np.testing.assert_array_equal(getattr(plain, key), getattr(resumed, key), key)


def test_a_checkpoint_of_another_simulation_is_refused(tmp_path):
    sc = perturbed("env")
    simulate(sc, runs=2, seed=1, progress=False, checkpoint=Checkpointing(tmp_path, 500.0))
    with pytest.raises(ScenarioError, match="another simulation"):
        simulate(sc, runs=2, seed=2, progress=False, checkpoint=Checkpointing(tmp_path, 500.0))
    with pytest.raises(ScenarioError, match="multiple of run.dt"):
        simulate(sc, runs=2, seed=2, progress=False,
                 checkpoint=Checkpointing(tmp_path / "x", 0.05))


def test_shares_are_plain_arrays_without_pickles(tmp_path):
    sc = perturbed("env")
    simulate(sc, runs=2, seed=1, progress=False, checkpoint=Checkpointing(tmp_path, 500.0))
    with np.load(tmp_path / "share-0-5000.npz", allow_pickle=False) as z:
        assert {"rx", "ph_buf", "m_samp", "tick"} <= set(z.files)
        assert all(z[k].dtype != object for k in z.files)
        assert (z["tick"] == 5000).all()


def test_resume_rejects_a_damaged_manifest(tmp_path):
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(ScenarioError, match="manifest"):
        checkpoint.read_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text('{"format": 99}')
    with pytest.raises(ScenarioError):
        checkpoint.read_manifest(tmp_path)


def wait_for_checkpoint(manifest: Path, proc: subprocess.Popen, timeout: float = 300.0) -> int:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if proc.poll() is not None:
            pytest.fail(f"the run ended before a checkpoint: {proc.stderr.read()}")
        try:
            tick = json.loads(manifest.read_text())["tick"]
        except (OSError, ValueError):
            tick = 0
        if tick > 0:
            return tick
        time.sleep(0.2)
    pytest.fail("no checkpoint within the time limit")


def children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie is dead, just not yet reaped
        return f.read().split(") ")[1][0] != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="uses /proc and pgrep")
def test_sigkill_then_resume_gives_the_uninterrupted_bytes_and_leaves_no_orphans(tmp_path):
    # 32 runs x 2 500 s of 40 robots at 0.05-s ticks is enough work to be split over two
    # worker processes (lmms.runner.SPLIT_MIN_ENV_TICKS), and each worker's 16 runs fit the
    # small worlds' engine (16 environments, 64 robot slots, 256 samples) that the other
    # one-thread tests load too: the workers find its kernels in the cache
    args = ["run", "--history", "10", "--runs", "32", "--duration", "2500", "--seed", "11",
            "--set", "run.dt=0.05", "--set", "robots.count=40", "--quiet", "--threads", "2"]
    whole = lmms(*args, "--out", str(tmp_path / "whole"))
    assert whole.returncode == 0, whole.stderr
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "lmms.cli", *args, "--checkpoint-every",
                             "200", "--out", str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    wait_for_checkpoint(out / ".checkpoint" / "manifest.json", proc)
    kids = children(proc.pid)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    t0 = time.monotonic()
    while any(alive(k) for k in kids) and time.monotonic() - t0 < 10:
        time.sleep(0.1)
    assert not [k for k in kids if alive(k)], "worker processes outlived their parent"
    man = json.loads((out / ".checkpoint" / "manifest.json").read_text())
    assert man["workers"] == 2
    assert not (out / "timeseries.csv").exists()
    # a fresh run into it is refused: it holds an unfinished one
    again = lmms(*args, "--out", str(out))
    assert again.returncode == 2 and "--resume" in again.stderr
    res = lmms("run", "--resume", str(out), "--quiet")
    assert res.returncode == 0, res.stderr
    for name in ("timeseries.csv", "switches.csv", "observations.csv", "summary.json",
                 "scenario.toml"):
        assert (out / name).read_bytes() == (tmp_path / "whole" / name).read_bytes(), name
    assert not (out / ".checkpoint").exists()


def test_reproduce_resumes_and_skips_finished_pieces(tmp_path, monkeypatch):
    from lmms.studies import reproduce as rp

    kw = dict(histories=[10, 30], runs=2, duration=1500.0, seed=3, progress=False)
    whole = rp.reproduce(out=tmp_path / "whole", **kw)
    # a study killed after its first piece: piece 0 saved, piece 1 part-way
    monkeypatch.setattr(rp, "plan_batches", lambda sc, hs: [[h] for h in hs])
    cut = tmp_path / "cut"
    rp.reproduce(out=cut, checkpoint_every=500.0, **kw)
    (cut / "H30" / "summary.json").unlink()  # as if killed before piece 1 was saved
    ran = []
    res = rp.reproduce(out=cut, checkpoint_every=500.0, resume=True,
                       on_batch=lambda g: ran.append(g), **kw)
    assert ran == [[30]]  # H=10 was finished: read back, not run again
    for h in ("H10", "H30"):
        for name in ("timeseries.csv", "switches.csv", "observations.csv", "summary.json"):
            assert (cut / h / name).read_bytes() == (tmp_path / "whole" / h / name
                                                     ).read_bytes()
    assert (cut / "summary.csv").read_bytes() == (tmp_path / "whole" / "summary.csv"
                                                  ).read_bytes()
    assert [c.verdict for c in res.claims] == [c.verdict for c in whole.claims]
    assert not (cut / ".checkpoint").exists()


@pytest.mark.parametrize("setup,extra,needle", [
    ("file", [], "not a directory"),
    ("full", [], "--force"),
    ("full", ["--force"], None),
])
def test_the_output_path_is_checked_before_simulating(tmp_path, setup, extra, needle):
    out = tmp_path / "out"
    if setup == "file":
        out.write_text("x")
    else:
        out.mkdir()
        (out / "old.txt").write_text("x")
    p = lmms("run", "--runs", "1", "--duration", "50", "--quiet", "--out", str(out), *extra)
    if needle is None:
        assert p.returncode == 0, p.stderr
        assert (out / "timeseries.csv").is_file()
    else:
        assert p.returncode == 2, p.stderr
        assert needle in p.stderr and len(p.stderr.strip().splitlines()) == 1
        assert "Traceback" not in p.stderr


def test_resume_refuses_new_settings_and_missing_checkpoints(tmp_path):
    p = lmms("run", "--resume", str(tmp_path), "--quiet")
    assert p.returncode == 2 and "nothing to resume" in p.stderr
    p = lmms("run", "--resume", str(tmp_path), "--runs", "3")
    assert p.returncode == 2 and "drop --runs" in p.stderr


def test_scale_resumes_and_skips_finished_sizes(tmp_path):
    from lmms.studies import scale

    kw = dict(robots=[20, 40], history=10, duration=300.0, runs=2, seed=1, progress=False)
    whole = scale.run_scale(out=tmp_path / "whole", **kw)
    cut = tmp_path / "cut"
    scale.run_scale(out=cut, checkpoint_every=100.0, **kw)
    meta20 = (cut / "N20" / "meta.json").read_bytes()
    (cut / "N40" / "summary.json").unlink()  # as if killed while N=40 ran
    res = scale.run_scale(out=cut, checkpoint_every=100.0, resume=True, **kw)
    assert (cut / "N20" / "meta.json").read_bytes() == meta20  # read back, not run again
    for n in ("N20", "N40"):
        assert (cut / n / "timeseries.csv").read_bytes() == (tmp_path / "whole" / n /
                                                             "timeseries.csv").read_bytes()
    assert [r["robots"] for r in res.rows] == [r["robots"] for r in whole.rows]
    assert not (cut / ".checkpoint").exists()


def test_compare_resumes_without_recalibrating(tmp_path):
    from lmms.studies import compare as cmp_

    sc = Scenario.paper(10)
    sc.run.duration = 600.0
    sc.schedule.events = [FailRobots(300.0, fraction=0.5)]
    kw = dict(runs=2, seed=4, calibration_runs=1, calibration_duration=300.0, progress=False)
    whole = cmp_.compare(sc, out=tmp_path / "whole", **kw)
    cut = tmp_path / "cut"
    cmp_.compare(sc, out=cut, checkpoint_every=100.0, **kw)
    # as if killed after the calibration, the embodied runs part-way
    for sub in ("embodied", "des", "ode"):
        checkpoint.remove(cut / sub)
    (cut / "compare.json").unlink()
    ck = cut / ".checkpoint"
    ck.mkdir()
    (ck / "calibrated.json").write_text(json.dumps({
        "format": checkpoint.FORMAT, "scenario": (tmp_path / "whole" / "scenario.toml"
                                                  ).read_text(),
        "calibration": whole.data["calibration"]}))
    said = []
    res = cmp_.compare(sc, out=cut, checkpoint_every=100.0, resume=True, say=said.append,
                       **kw)
    assert not any("calibrating" in m for m in said)
    assert res.data["rms"] == whole.data["rms"]
    for sub in ("embodied", "des", "ode"):
        assert (cut / sub / "timeseries.csv").read_bytes() == (
            tmp_path / "whole" / sub / "timeseries.csv").read_bytes()

"""The ``lmms`` command line, run as a user would (subprocesses)."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

THREE_TASKS = str(Path(__file__).resolve().parents[1] / "examples" / "three_tasks.toml")


def lmms(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "lmms.cli", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=600)


@pytest.mark.parametrize("args,needle", [
    (["--history", "0"], "controller.puck_history"),
    (["--set", "robots.count=-5"], "robots.count"),
    (["--set", "robots.cont=5"], "did you mean 'robots.count'"),
    (["--runs", "0"], "run.runs"),
    # a combination only the well-mixed levels take: refused before anything runs
    ([THREE_TASKS, "--set", "controller.rule=threshold", "--set", "tasks.weights=[1,2,3]"],
     "the embodied kernels tabulate a rule on the own type's count"),
])
def test_bad_input_exits_2_with_one_line(args, needle):
    p = lmms("run", *args, "--quiet")
    assert p.returncode == 2, p.stderr
    assert needle in p.stderr
    assert "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


def test_malformed_toml_names_file_and_line(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[robots]\ncount = 20\ndiameter 0.3\n")
    p = lmms("run", str(f), "--quiet")
    assert p.returncode == 2
    assert "bad.toml" in p.stderr and "line 3" in p.stderr
    assert "Traceback" not in p.stderr


def test_run_writes_result_and_is_reproducible_across_threads(tmp_path):
    base = ["run", "--history", "10", "--runs", "2", "--duration", "600", "--seed", "3",
            "--quiet"]
    p1 = lmms(*base, "--threads", "1", "--out", str(tmp_path / "a"))
    p2 = lmms(*base, "--threads", "2", "--out", str(tmp_path / "b"))
    assert p1.returncode == 0, p1.stderr
    assert p2.returncode == 0, p2.stderr
    assert p1.stdout.strip() == f"wrote {tmp_path / 'a'}"
    for name in ("timeseries.csv", "switches.csv", "observations.csv", "summary.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    s = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert len(s["phases"]) == 1  # the paper's events at 10000/20000 s fall after 600 s
    meta = json.loads((tmp_path / "a" / "meta.json").read_text())
    assert meta["threads"] == 1 and meta["driver"] == "env"
    for key in ("version", "seed", "backend", "wall_seconds", "robot_ticks_per_second",
                "env_ticks_per_second"):
        assert key in meta

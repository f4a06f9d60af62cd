"""``lmms reproduce``, ``lmms scale`` and ``lmms tradeoff`` with ``--executor dask``: on a real
``LocalCluster`` (two single-threaded worker processes) each gives the numbers and files of
the local executor, an interrupted Dask study resumes from its finished pieces, and flags
that do not combine exit 2 with one line before anything is written. Small studies (150-s
runs, few runs), so that the file runs in well under a minute or two on a loaded 2-core box."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from lmms import checkpoint as ckp
from lmms.cli import main
from lmms.scenario import ProportionChange, Scenario, dumps_toml
from lmms.studies import reproduce as ex
from lmms.studies import scale as sc_
from lmms.studies import sweep as sw
from lmms.studies import tradeoff as tr_

distributed = pytest.importorskip("dask.distributed")

#: The files of a result directory that hold results (meta.json holds timings and where).
RESULT_FILES = ("timeseries.csv", "switches.csv", "observations.csv", "summary.json",
                "scenario.toml")
HISTORIES = [10, 30, 50]
RUNS, DURATION = 2, 150.0
ROBOTS = [20, 40]
TIMING_COLUMNS = ["wall_seconds", "step_seconds", "robot_ticks_per_second"]


@pytest.fixture(scope="module")
def cluster():
    """A real Dask LocalCluster: two single-threaded worker processes, no fixed ports."""
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None,
                                  scheduler_kwargs={"dashboard_address": ":0"}) as c:
        yield c


@pytest.fixture(scope="module")
def local_reproduce(tmp_path_factory):
    """The small history-length study with the local executor (the default)."""
    out = tmp_path_factory.mktemp("repro") / "local"
    ex.reproduce(HISTORIES, runs=RUNS, duration=DURATION, out=out, progress=False)
    return out


def lmms(argv: list[str]) -> int:
    """``lmms ARGV`` in this process: its exit status (argparse's errors included)."""
    try:
        return main(argv)
    except SystemExit as err:
        return int(err.code)


def same_result_dirs(a: Path, b: Path, names) -> None:
    for name in names:
        for f in RESULT_FILES:
            assert (a / name / f).read_bytes() == (b / name / f).read_bytes(), (name, f)


def same_reproduce(ref: Path, out: Path) -> None:
    """Every file of a reproduce output but report.md's run line (timing, where) is equal."""
    same_result_dirs(ref, out, [f"H{h}" for h in HISTORIES])
    for f in ("summary.csv", "fig1.png", "fig2.png"):
        assert (ref / f).read_bytes() == (out / f).read_bytes(), f

    def report(d: Path) -> list[str]:
        return [ln for ln in (d / "report.md").read_text().splitlines()
                if not ln.startswith("- Run: ")]

    assert report(ref) == report(out)
    assert not (out / ckp.CHECKPOINT_DIR).exists()


def test_reproduce_on_dask_gives_the_local_files(local_reproduce, cluster, tmp_path, capsys):
    out = tmp_path / "dask"
    rc = main(["reproduce", "--histories", ",".join(map(str, HISTORIES)), "--runs", str(RUNS),
               "--duration", str(DURATION), "--executor", "dask", "--scheduler",
               cluster.scheduler_address, "--out", str(out)])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert cap.out.strip() == f"wrote {out}"
    assert "Traceback" not in cap.err
    assert f"on the Dask scheduler {cluster.scheduler_address}" in cap.err
    # two worker threads: the three history lengths in two pieces, each reported as it ends
    assert "Dask: 2 piece(s) (H=10; H=30,50)" in cap.err
    assert "[1/2] " in cap.err and "[2/2] " in cap.err and "claim 3: " in cap.err
    same_reproduce(local_reproduce, out)
    assert "2 Dask piece(s) on 2 worker(s)" in (out / "report.md").read_text()


def test_an_interrupted_dask_reproduce_resumes_from_its_finished_pieces(
        local_reproduce, cluster, tmp_path, capsys):
    out = tmp_path / "cut"

    def stop_after_the_first_piece(msg: str) -> None:
        if msg.startswith("[1/"):
            raise KeyboardInterrupt  # as Ctrl-C would, once one piece is written

    with pytest.raises(KeyboardInterrupt):
        ex.reproduce(HISTORIES, runs=RUNS, duration=DURATION, out=out, executor="dask",
                     scheduler=cluster.scheduler_address, say=stop_after_the_first_piece)
    finished = sorted(d.name for d in out.glob("H*") if (d / "summary.json").is_file())
    assert finished in (["H10"], ["H30", "H50"])  # one whole piece, nothing else
    assert (out / ckp.CHECKPOINT_DIR / ckp.STUDY).is_file()
    # a plain rerun is refused: the directory holds an unfinished run
    assert main(["reproduce", "--histories", "10,30,50", "--out", str(out), "--quiet"]) == 2
    assert "--resume" in capsys.readouterr().err
    rc = main(["reproduce", "--resume", str(out), "--executor", "dask", "--scheduler",
               cluster.scheduler_address])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert f"{len(finished)} history length(s) read back" in err
    # only the rest runs, again split over the two worker threads
    rest = "Dask: 2 piece(s) (H=30; H=50)" if finished == ["H10"] else "Dask: 1 piece(s) (H=10)"
    assert rest in err
    same_reproduce(local_reproduce, out)


def test_a_dask_study_resumes_with_the_local_executor(local_reproduce, cluster, tmp_path,
                                                      capsys):
    out = tmp_path / "cut"

    def stop(msg: str) -> None:
        if msg.startswith("[1/"):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        ex.reproduce(HISTORIES, runs=RUNS, duration=DURATION, out=out, executor="dask",
                     scheduler=cluster.scheduler_address, say=stop)
    assert main(["reproduce", "--resume", str(out), "--quiet"]) == 0, capsys.readouterr().err
    same_reproduce(local_reproduce, out)


def test_scale_on_dask_gives_the_local_table_and_results(cluster, tmp_path, capsys):
    args = ["scale", "--robots", ",".join(map(str, ROBOTS)), "--runs", "2", "--duration",
            str(DURATION)]
    assert main([*args, "--out", str(tmp_path / "local"), "--quiet"]) == 0
    capsys.readouterr()
    out = tmp_path / "dask"
    rc = main([*args, "--executor", "dask", "--scheduler", cluster.scheduler_address,
               "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 0, err
    for n in ROBOTS:  # a line per swarm size as it is submitted and as it finishes
        assert err.count(f"N={n}:") == 2, err
    ref = tmp_path / "local"
    same_result_dirs(ref, out, [f"N{n}" for n in ROBOTS])
    a, b = (pd.read_csv(d / "scale.csv").drop(columns=TIMING_COLUMNS) for d in (ref, out))
    pd.testing.assert_frame_equal(a, b)
    assert b["robots"].tolist() == ROBOTS  # ascending N whatever finished first
    info = json.loads((out / "scale.json").read_text())
    assert info["executor"] == "dask" and info["cluster"]["workers"] == 2
    assert not (out / ckp.CHECKPOINT_DIR).exists()


def _short_scenario() -> Scenario:
    sc = Scenario.paper(10)
    sc.run.duration = 3000.0
    sc.schedule.events = [ProportionChange(1000.0, [0.8, 0.2]),
                          ProportionChange(2000.0, [0.5, 0.5])]
    return sc


def _without_timings(d):
    """tradeoff.json without what depends on the machine: timings, executor, cluster."""
    if isinstance(d, dict):
        return {k: _without_timings(v) for k, v in d.items()
                if "wall_seconds" not in k and k not in ("executor", "cluster")}
    if isinstance(d, list):
        return [_without_timings(v) for v in d]
    return d


def test_tradeoff_on_its_own_local_cluster_gives_the_local_numbers(tmp_path, capsys):
    (tmp_path / "sc.toml").write_text(dumps_toml(_short_scenario()))
    args = ["tradeoff", str(tmp_path / "sc.toml"), "--histories", "1,4,12", "--points", "3",
            "--ratios", "1", "--des-runs", "2"]
    assert main([*args, "--workers", "1", "--out", str(tmp_path / "local"), "--quiet"]) == 0
    capsys.readouterr()
    out = tmp_path / "dask"
    # a command of its own, so that what the LocalCluster's processes print is seen
    p = subprocess.run([sys.executable, "-m", "lmms.cli", *args, "--executor", "dask",
                        "--workers", "2", "--out", str(out)], capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == f"wrote {out}"
    assert "Traceback" not in p.stderr  # nor the lost heartbeat of a closing cluster
    err = p.stderr
    assert "on a Dask LocalCluster of 2 worker(s)" in err
    assert "ODE: 6 points" in err and "DES check at 2 points" in err
    a = json.loads((tmp_path / "local" / "tradeoff.json").read_text())
    b = json.loads((out / "tradeoff.json").read_text())
    assert b["executor"] == "dask" and b["cluster"]["workers"] == 2
    assert len(b["des_check"]) == 2 and b["des_check"][0]["des"]["runs"] == 2
    assert _without_timings(a) == _without_timings(b)
    assert (tmp_path / "local" / "tradeoff.png").read_bytes() == \
        (out / "tradeoff.png").read_bytes()


def test_run_pieces_returns_values_in_order_and_fails_in_one_line(cluster):
    pieces = [sw.Piece(f"sqrt {x}", math.sqrt, (float(x),), tag=x) for x in (9, 4, 1)]
    seen = []
    values, info = sw.run_pieces(pieces, scheduler=cluster.scheduler_address,
                                 on_done=lambda p, v: seen.append(p.tag))
    assert values == [3.0, 2.0, 1.0] and sorted(seen) == [1, 4, 9]
    assert info["workers"] == 2 and info["threads"] == 2
    bad = [sw.Piece("sqrt of -1", math.sqrt, (-1.0,))]
    with pytest.raises(sw.SweepFailed,
                       match=r"^sqrt of -1 failed after 0 retries: ValueError: math domain"):
        sw.run_pieces(bad, scheduler=cluster.scheduler_address, retries=0)
    assert sw.halve([[1, 2, 3, 4], [5]], 3) == [[1, 2], [3, 4], [5]]


SMALL = {"reproduce": ["--histories", "10", "--runs", "1", "--duration", "150"],
         "scale": ["--robots", "20", "--runs", "1", "--duration", "150"],
         "tradeoff": ["--histories", "1,4", "--points", "2", "--des-runs", "1"]}


#: Flag combinations every study refuses, and those of the embodied studies alone (lmms
#: tradeoff has no --threads or --checkpoint-every, and its --workers are local processes).
BAD_FLAGS = [
    (["--scheduler", "tcp://127.0.0.1:1"], "--scheduler needs --executor dask"),
    (["--executor", "dask", "--scheduler", "tcp://127.0.0.1:1", "--workers", "2"],
     "--workers sizes the LocalCluster"),
    (["--executor", "dask", "--workers", "0"], "--workers must be >= 1"),
    (["--executor", "spark"], "invalid choice"),
    (["--executor", "dask", "--scheduler", "no-port"], "--scheduler no-port: not a scheduler"),
]
BAD_EMBODIED_FLAGS = [
    (["--executor", "dask", "--threads", "2"], "--threads is for --executor local"),
    (["--executor", "dask", "--checkpoint-every", "50"], "--checkpoint-every is for --executor"),
    (["--workers", "2"], "--workers sizes the Dask LocalCluster"),
]


@pytest.mark.parametrize("command,flags,needle", [
    (c, f, n) for c in ("reproduce", "scale", "tradeoff") for f, n in BAD_FLAGS
] + [(c, f, n) for c in ("reproduce", "scale") for f, n in BAD_EMBODIED_FLAGS])
def test_flags_that_do_not_combine_exit_2_with_one_line(command, flags, needle, tmp_path,
                                                        capsys):
    out = tmp_path / "out"
    rc = lmms([command, *SMALL[command], *flags, "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert needle in err and len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize("command", ["reproduce", "scale", "tradeoff"])
def test_dask_missing_exits_2_naming_the_extra(command, tmp_path, capsys, monkeypatch):
    for mod in ("dask", "dask.distributed", "distributed"):
        monkeypatch.setitem(sys.modules, mod, None)  # "import dask.distributed" now fails
    out = tmp_path / "out"
    rc = main([command, *SMALL[command], "--executor", "dask", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert sw.DASK_HINT in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_the_api_refuses_checkpoints_with_dask(tmp_path):
    with pytest.raises(ex.ScenarioError, match="--checkpoint-every is for --executor local"):
        ex.reproduce([10], runs=1, duration=150.0, out=tmp_path / "r", executor="dask",
                     checkpoint_every=50.0)
    with pytest.raises(sc_.ScenarioError, match="--checkpoint-every is for --executor local"):
        sc_.run_scale([20], runs=1, duration=150.0, out=tmp_path / "s", executor="dask",
                      checkpoint_every=50.0)
    with pytest.raises(tr_.ScenarioError, match="--scheduler needs --executor dask"):
        tr_.tradeoff(None, [1, 4], out=tmp_path / "t", scheduler="tcp://127.0.0.1:1")
    assert not any(tmp_path.iterdir())

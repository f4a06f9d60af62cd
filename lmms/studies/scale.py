"""Scaling studies: the paper's division of labour from 20 robots to millions.

:func:`run_scale` simulates the paper's experiment (history length H, red pucks 30 % -> 80 %
-> 50 %) once per swarm size N and measures, per N, how fast the embodied model runs and how
well the mechanism divides the labour. Two ways of growing the swarm (``mode``):

- ``"constant-density"``: the arena's area and the puck count grow with N at the paper's
  density, 20 robots and 50 pucks per 315 m^2 (area = 15.75 N m^2, pucks = round(2.5 N)).
- ``"fixed-arena"``: the paper's 315-m^2 arena and 50 pucks, crowded with N robots (the paper
  left density effects to future work). An N whose robots do not fit (scenario validation:
  at most half the floor covered, with clearance) is rejected before anything runs.

Schedule: the paper's proportions with the changes at ``duration / 3`` and
``2 * duration / 3`` for a duration below 30 000 s, the paper's 10 000 s and 20 000 s
otherwise (:func:`lmms.studies.common.study_events`, as ``lmms reproduce``). Runs: ``runs`` per N
below :data:`LARGE_N` robots, one from there up (one run of 200 000 robots already averages
over as many robots as 10 000 runs of the paper's swarm, and it costs as much).

Outputs (in ``out``): ``scale.csv`` (one row per N, columns :func:`scale_columns`, defined in
:func:`scale_row`), ``scale.png`` (throughput, convergence time and steady-state fluctuation
against N; :func:`build_scale_figure`), ``scale.json`` (the study's parameters and timing) and
``N<n>/``, one result directory per N (the ``lmms run`` format). On a Dask cluster
(``executor="dask"``) each N is one piece (:func:`lmms.studies.sweep.run_pieces`), with the
same outputs but for the timings.

Times are in seconds, areas in m^2, fractions are shares of alive robots.
"""

from __future__ import annotations

import ctypes
import math
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lmms import metrics, resources, tables
from lmms.io import atomic_write, finite, json_text
from lmms.resources import check_fits
from lmms.result import Result
from lmms.scenario import (
    BACKENDS,
    DRIVERS,
    Scenario,
    ScenarioError,
    puck_capacity,
    robot_capacity,
    validate,
)
from lmms.studies.common import parse_int_list, study_scenario, swarm_dir_name
from lmms.studies.sweep import Piece, check_executor, run_batch, run_pieces
from lmms.version import __version__

#: Ways of growing the swarm.
MODES: tuple[str, ...] = ("constant-density", "fixed-arena")
#: The paper's swarm: robots, pucks and arena area (m^2) that set the constant density.
PAPER_ROBOTS, PAPER_PUCKS, PAPER_AREA = 20, 50, 315.0
#: Swarm sizes of the default study (the paper's 20 robots and three decades above it).
DEFAULT_ROBOTS: tuple[int, ...] = (20, 200, 2000, 20000)
#: Simulated seconds per run of the default study (changes at 500 s and 1000 s).
DEFAULT_DURATION: float = 1500.0
#: Runs per N below :data:`LARGE_N` robots in the default study.
DEFAULT_RUNS: int = 2
#: History length (puck = robot) of the default study: the paper's shortest, fastest to settle.
DEFAULT_HISTORY: int = 10
#: From this many robots up, each N is simulated in one run.
LARGE_N: int = 200_000
#: Why ``checkpoint_every`` and ``executor="dask"`` do not combine (one line).
CHECKPOINTS_ARE_LOCAL = ("--checkpoint-every is for --executor local: Dask workers take no "
                         "in-simulation checkpoints; with --executor dask a study resumes "
                         "from its finished swarm sizes (--resume DIR), so drop it")

#: Leading columns of ``scale.csv``; the per-phase convergence times and the rest follow
#: (:func:`scale_columns`).
_HEAD = ("robots", "runs", "area", "pucks", "wall_seconds", "step_seconds",
         "robot_ticks_per_second", "bytes_per_robot")
_TAIL = ("abs_error", "steady_state_std", "switches_per_robot_hour", "pucks_per_robot_hour",
         "driver", "mode")
_INT_COLUMNS = {"robots", "runs", "pucks"}
_STR_COLUMNS = {"driver", "mode"}


# --------------------------------------------------------------------------------------------
# Input
# --------------------------------------------------------------------------------------------


def parse_robots(text: str) -> list[int]:
    """Swarm sizes from a comma-separated list such as ``"20,200,2000"``, sorted ascending;
    see :func:`lmms.studies.common.parse_int_list`."""
    return parse_int_list(text, "--robots", "20,200,2000", "robot counts",
                          "a swarm needs at least 1 robot (robots.count)")


def runs_for(n: int, runs: int) -> int:
    """Runs simulated for a swarm of ``n`` robots: ``runs`` below :data:`LARGE_N`, else 1."""
    return int(runs) if n < LARGE_N else 1


#: Below this many simulated seconds a scaling study has no room for the paper's three phases
#: (one 50-s switch window each); it then runs at constant proportions: a throughput
#: measurement (its convergence and steady-state columns mean little).
SHORT_STUDY_S = 150.0


def scale_scenario(n: int, mode: str = "constant-density", history: int = DEFAULT_HISTORY,
                   duration: float = DEFAULT_DURATION, runs: int = DEFAULT_RUNS, seed: int = 0,
                   threads: int = 0, backend: str = "cpu", driver: str = "auto") -> Scenario:
    """The validated scenario of one swarm size of a scaling study.

    The paper preset with ``n`` robots; in ``"constant-density"`` mode the arena area is
    ``315 * n / 20`` m^2 and there are ``round(2.5 n)`` pucks, in ``"fixed-arena"`` mode the
    paper's 315 m^2 and 50 pucks. History length ``history`` (puck = robot), ``duration`` s
    with the study's events (:func:`lmms.studies.common.study_events`), :func:`runs_for` runs.
    Raises :class:`ScenarioError`, naming ``n``, on bad input (e.g. robots that do not fit).
    """
    if mode not in MODES:
        raise ScenarioError(f"--mode must be one of {', '.join(MODES)}, got {mode!r}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ScenarioError(f"--robots: robot counts must be integers >= 1, got {n!r}")
    if backend not in BACKENDS:
        raise ScenarioError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if driver not in DRIVERS:
        raise ScenarioError(f"--driver must be one of {', '.join(DRIVERS)}, got {driver!r}")
    n = int(n)
    # errors in the study's own settings (duration, runs, seed, ...) are not about this N
    short = (isinstance(duration, (int, float)) and not isinstance(duration, bool)
             and 0 < float(duration) < SHORT_STUDY_S)
    if short:
        # too short for three phases: a throughput run at the paper's initial 30 % red,
        # with one switch window spanning the run
        sc = study_scenario([history], runs_for(n, runs), SHORT_STUDY_S, seed, threads,
                               backend)
        sc.schedule.events = []
        sc.run.duration = float(duration)
        sc.run.switch_window = float(duration)
    else:
        sc = study_scenario([history], runs_for(n, runs), duration, seed, threads, backend)
    try:
        sc.robots.count = n
        if mode == "constant-density":
            sc.arena.area = PAPER_AREA * n / PAPER_ROBOTS
            sc.pucks.count = max(1, int(math.floor(PAPER_PUCKS * n / PAPER_ROBOTS + 0.5)))
        sc.run.driver = driver
        validate(sc)
    except ScenarioError as err:
        raise ScenarioError(f"--robots {n} ({mode}): {err}") from None
    return sc


def gpu_available() -> bool:
    """Is a CUDA device usable here? Probed through the CUDA driver library (ctypes), without
    initialising Taichi (whose fallback warnings would clutter the output)."""
    for name in ("libcuda.so.1", "libcuda.so", "nvcuda.dll"):
        try:
            lib = ctypes.CDLL(name)
        except OSError:
            continue
        try:
            if lib.cuInit(0) != 0:
                return False
            count = ctypes.c_int(0)
            return lib.cuDeviceGetCount(ctypes.byref(count)) == 0 and count.value > 0
        except AttributeError:
            return False
    return False


def plan_study(robots: Sequence[int], mode: str = "constant-density",
               history: int = DEFAULT_HISTORY, duration: float = DEFAULT_DURATION,
               runs: int = DEFAULT_RUNS, seed: int = 0, threads: int = 0,
               backend: str = "cpu", driver: str = "auto",
               memory_limit: int | None = None) -> list[Scenario]:
    """The validated scenario of every swarm size, in ascending N, before anything runs.

    Raises :class:`ScenarioError` (one line, naming the N where one is at fault) for bad
    input, for an N whose world does not fit (:func:`lmms.resources.check_fits`: more memory
    than :data:`lmms.resources.MEMORY_SHARE` of this machine's, ``memory_limit`` bytes
    overriding, or a field beyond Taichi's 32-bit index range), and for ``backend="gpu"``
    without a CUDA device.
    """
    from lmms.runner import choose_driver

    if not robots:
        raise ScenarioError("--robots must name at least one swarm size")
    if len(set(robots)) != len(robots):
        raise ScenarioError(f"--robots: swarm sizes must be distinct, got {list(robots)}")
    if isinstance(runs, bool) or not isinstance(runs, (int, np.integer)) or runs < 1:
        raise ScenarioError(f"--runs (run.runs) must be an integer >= 1, got {runs!r}")
    if isinstance(history, bool) or not isinstance(history, (int, np.integer)) or history < 1:
        raise ScenarioError(f"--history (controller.puck_history) must be an integer >= 1, "
                            f"got {history!r}")
    scs = [scale_scenario(int(n), mode, int(history), duration, int(runs), seed, threads,
                          backend, driver) for n in sorted(robots)]
    for sc in scs:
        try:
            check_fits(sc, driver=choose_driver(sc, sc.run.runs), limit=memory_limit)
        except ScenarioError as err:
            raise ScenarioError(f"--robots {sc.robots.count} ({mode}): {err}") from None
    if backend == "gpu" and not gpu_available():
        raise ScenarioError(
            "--backend gpu needs Taichi's CUDA backend, but no CUDA device or driver was "
            "found here; use --backend cpu")
    return scs


# --------------------------------------------------------------------------------------------
# Measures
# --------------------------------------------------------------------------------------------


def steady_state_std(result: Result) -> float | None:
    """Fluctuation of the red share about its steady state: for each run and phase, the std
    over the phase's last quarter of the run's red robot fraction about a least-squares
    straight line through it (so a slow drift left from the transient is not counted; n - 2
    degrees of freedom); the mean over runs and phases. ``None`` if no phase has three
    samples in its last quarter.

    Why per run, not the std of the across-run mean series: the latter shrinks as
    1/sqrt(runs * N) and so jumps where the run count changes with N; this one measures the
    fluctuation of one swarm of N robots, expected to fall as N^-1/2.
    """
    t = np.asarray(result.times, dtype=np.float64)
    red = np.asarray(result.robot_fraction, dtype=np.float64)[:, :, 0]
    vals = []
    for start, end, _ in metrics.phases(result.scenario):
        mask = metrics.last_quarter_mask(t, start, end)
        if mask.sum() < 3:
            continue
        tt = t[mask] - t[mask].mean()
        for r in range(red.shape[0]):
            y = red[r, mask]
            slope = float(np.dot(tt, y - y.mean()) / np.dot(tt, tt))
            resid = y - y.mean() - slope * tt
            vals.append(float(np.sqrt(np.sum(resid ** 2) / (resid.size - 2))))
    return float(np.mean(vals)) if vals else None


def pucks_per_robot_hour(result: Result) -> float | None:
    """Pucks collected (all types) per alive robot and hour of simulated time, mean over
    runs; ``None`` if no run had alive robots."""
    return metrics.per_robot_hour(result, result.collected)


def n_phases(sc: Scenario) -> int:
    """Number of phases of a scenario (:func:`lmms.metrics.phases`)."""
    return len(metrics.phases(sc))


def scale_columns(phases: int = 3) -> tuple[str, ...]:
    """Columns of ``scale.csv`` for a schedule of ``phases`` phases, in order."""
    return _HEAD + tuple(f"convergence_time_{i}" for i in range(phases)) + _TAIL


def scale_row(result: Result, bytes_per_robot: float | None, mode: str) -> dict[str, Any]:
    """The ``scale.csv`` row of one swarm size.

    - ``robots``, ``runs``, ``area`` (m^2), ``pucks``: the scenario simulated.
    - ``wall_seconds``: the whole simulation (Taichi start, placement, compile, stepping);
      ``step_seconds``: stepping only; ``robot_ticks_per_second``: robots x ticks x runs per
      second of stepping (``result.meta``; excludes compile and placement).
    - ``bytes_per_robot``: Taichi field memory of the batched world / (runs x robots) (a
      small world's fields are about a megabyte whatever its counts, the size ladder's floors
      of :mod:`lmms.kernels.shapes`, so at tens of robots this is mostly padding).
    - ``convergence_time_<i>``: phase i's convergence time of the across-run mean red share
      (:func:`lmms.metrics.phase_convergence`; 200-s moving average within +-0.05 of the
      phase's steady state for good), seconds from the phase's start; ``None``: never.
    - ``abs_error``: max over phases of |red share over the last quarter (mean over runs) -
      target red share|.
    - ``steady_state_std``: :func:`steady_state_std`.
    - ``switches_per_robot_hour``: :func:`lmms.metrics.switches_per_robot_hour` (whole run);
      ``pucks_per_robot_hour``: :func:`pucks_per_robot_hour`.
    - ``driver``: the kernel driver used; ``mode``: the study's mode.
    """
    sc = result.scenario
    red = sc.tasks.names[0]
    m = result.meta
    errs = [abs(st["robot_fraction_mean"][red] - st["target"][red])
            for st in metrics.phase_stats(result)]
    errs = [e for e in errs if math.isfinite(e)]
    row: dict[str, Any] = {
        "robots": int(sc.robots.count),
        "runs": int(result.runs),
        "area": float(sc.arena.area),
        "pucks": int(sc.pucks.count),
        "wall_seconds": finite(m.get("wall_seconds")),
        "step_seconds": finite(m.get("step_seconds")),
        "robot_ticks_per_second": finite(m.get("robot_ticks_per_second")),
        "bytes_per_robot": finite(bytes_per_robot),
    }
    for i, cv in enumerate(metrics.phase_convergence(result)):
        row[f"convergence_time_{i}"] = cv["convergence_time"]
    row.update({
        "abs_error": max(errs) if errs else None,
        "steady_state_std": steady_state_std(result),
        "switches_per_robot_hour": finite(metrics.switches_per_robot_hour(result)),
        "pucks_per_robot_hour": pucks_per_robot_hour(result),
        "driver": str(m.get("driver", "")),
        "mode": mode,
    })
    return row


def scale_csv(rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None) -> str:
    """``scale.csv`` text: header ``columns`` (default :func:`scale_columns` for the rows'
    phases); floats as their shortest exact repr, integers as integers, ``None`` empty."""
    if columns is None:
        phases = sum(1 for k in (rows[0] if rows else {}) if k.startswith("convergence_time_"))
        columns = scale_columns(phases or 3)
    return tables.format_rows(rows, columns, _INT_COLUMNS, _STR_COLUMNS)


def read_scale_csv(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Rows of a ``scale.csv`` written by :func:`scale_csv`, typed like :func:`scale_row`.
    Raises ``ValueError`` naming the file if the header is not a :func:`scale_columns`
    header."""
    def expected(header):
        return scale_columns(sum(1 for c in header if c.startswith("convergence_time_")))

    return tables.parse_rows(path, expected, _INT_COLUMNS, _STR_COLUMNS)


# --------------------------------------------------------------------------------------------
# Figure
# --------------------------------------------------------------------------------------------


def build_scale_figure(rows: Sequence[dict[str, Any]]):
    """``scale.png``'s figure (a :class:`matplotlib.figure.Figure`), three panels against the
    number of robots N (log x): throughput in robot-ticks per second (log-log, markers by
    driver); convergence time per phase (phases after a change; a phase that never
    converged is left out); steady-state std of the red share (log-log) with an N^-1/2
    reference line through the smallest swarm's value."""
    from lmms.plots import new_figure

    if not rows:
        raise ValueError("build_scale_figure needs at least one row")
    rows = sorted(rows, key=lambda r: r["robots"])
    n = np.array([r["robots"] for r in rows], dtype=np.float64)
    fig = new_figure(13.0, 4.2)
    ax1, ax2, ax3 = fig.subplots(1, 3, sharex=True)

    for drv, marker in (("env", "s"), ("robot", "o")):
        sel = [i for i, r in enumerate(rows) if r.get("driver") == drv
               and r.get("robot_ticks_per_second")]
        if sel:
            ax1.plot(n[sel], [rows[i]["robot_ticks_per_second"] for i in sel], marker=marker,
                     linestyle="-", label=f"{drv}-parallel driver")
    ax1.set_xscale("log")
    ax1.set_yscale("log")
    ax1.set_xlabel("robots N")
    ax1.set_ylabel("robot-ticks per second")
    ax1.set_title("Throughput")
    ax1.grid(True, which="both", alpha=0.3)
    ax1.legend(fontsize="small")

    phases = sorted(int(k.rsplit("_", 1)[1]) for k in rows[0] if k.startswith(
        "convergence_time_"))
    shown = [p for p in phases if p >= 1] or phases
    for p in shown:
        vals = [(n[i], r[f"convergence_time_{p}"]) for i, r in enumerate(rows)
                if r.get(f"convergence_time_{p}") is not None]
        if vals:
            xs, ys = zip(*vals, strict=True)
            ax2.plot(xs, ys, marker="o", label=f"phase {p}")
    ax2.set_xscale("log")
    ax2.set_ylim(bottom=0.0)
    ax2.set_xlabel("robots N")
    ax2.set_ylabel("convergence time (s)")
    ax2.set_title("Convergence after each change")
    ax2.grid(True, which="both", alpha=0.3)
    if ax2.get_legend_handles_labels()[0]:
        ax2.legend(fontsize="small")
    else:
        ax2.text(0.5, 0.5, "no phase converged", transform=ax2.transAxes, ha="center",
                 va="center", color="grey")

    sel = [i for i, r in enumerate(rows) if r.get("steady_state_std")]
    if sel:
        ys = np.array([rows[i]["steady_state_std"] for i in sel])
        ax3.plot(n[sel], ys, marker="o", label="measured")
        x0, y0 = n[sel][0], ys[0]
        ref = np.array([n[sel][0], n[sel][-1]])
        ax3.plot(ref, y0 * np.sqrt(x0 / ref), linestyle="--", color="grey",
                 label=r"$\propto N^{-1/2}$")
        ax3.legend(fontsize="small")
    ax3.set_xscale("log")
    ax3.set_yscale("log")
    ax3.set_xlabel("robots N")
    ax3.set_ylabel("std of red share (steady state)")
    ax3.set_title("Steady-state fluctuation")
    ax3.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    return fig


def scale_figure(rows: Sequence[dict[str, Any]], path: str | os.PathLike[str]) -> Path:
    """Draw :func:`build_scale_figure` and save it as PNG at ``path`` (atomically)."""
    from lmms.plots import save_png

    return save_png(build_scale_figure(rows), path)


# --------------------------------------------------------------------------------------------
# The study
# --------------------------------------------------------------------------------------------


@dataclass
class ScaleReport:
    """What :func:`run_scale` did: the Results and ``scale.csv`` rows (ascending N), the
    files written and the study's parameters (``info``, also in ``scale.json``)."""

    out: Path
    results: list[Result]
    rows: list[dict[str, Any]]
    info: dict[str, Any]
    files: list[Path]


def world_bytes(sc: Scenario, driver: str) -> int:
    """Taichi field bytes of the world :func:`lmms.runner.simulate_batch` builds for ``sc``
    (``sc.run.runs`` environments) with ``driver``: :func:`lmms.resources.world_bytes`, exact
    (no world is built)."""
    h = sc.controller
    return resources.world_bytes(sc, sc.run.runs, h.puck_history, h.robot_history, driver,
                                 robot_capacity(sc), puck_capacity(sc))


def run_scale(robots: Sequence[int] = DEFAULT_ROBOTS, mode: str = "constant-density",
              history: int = DEFAULT_HISTORY, duration: float = DEFAULT_DURATION,
              runs: int = DEFAULT_RUNS, seed: int = 0, threads: int = 0,
              backend: str = "cpu", driver: str = "auto",
              out: str | os.PathLike[str] = "lmms-results/scale",
              progress: bool | None = None,
              on_start: Callable[[Scenario, int, int], None] | None = None,
              on_done: Callable[[dict[str, Any], int, int], None] | None = None,
              checkpoint_every: float | None = None, resume: bool = False,
              executor: str = "local", scheduler: str | None = None,
              workers: int | None = None,
              ) -> ScaleReport:
    """Run a scaling study and write its outputs into ``out``.

    One simulation (:func:`lmms.runner.simulate_batch`, driver ``driver``; "auto" picks the
    robot-parallel driver from 1500 robots) per swarm size in ``robots``, smallest first, with
    the scenario of :func:`scale_scenario`. Every scenario is validated before the first
    simulation (:func:`plan_study`). ``progress``: a progress bar per N (None: only on a
    terminal). ``on_start(scenario, i, count)`` / ``on_done(row, i, count)`` are called around
    each N (the CLI prints from them). Writes ``N<n>/`` result directories, ``scale.csv``,
    ``scale.png`` and ``scale.json``, each atomically, rewriting ``scale.csv`` and
    ``scale.png`` after every N so an interrupted study keeps what it finished. Returns a
    :class:`ScaleReport`.

    ``checkpoint_every`` (simulated seconds; None: off): each N's simulation writes
    checkpoints into ``out/.checkpoint/N<n>/`` and the study's arguments go to
    ``out/.checkpoint/study.json``. ``resume``: continue such a study: the sizes whose result
    directories are complete are read back (not run again), the one it was in resumes from
    its last checkpoint.

    ``executor="dask"``: each swarm size is one piece (largest first), run as a task on the
    Dask scheduler at ``scheduler`` or on a LocalCluster of ``workers`` single-threaded
    processes (:func:`lmms.studies.sweep.run_pieces`); ``on_start`` is called for every size
    as it is submitted, ``on_done`` as each finishes, and the files are those of the local
    executor but for the timings. Each size's result directory is written as it comes back
    and the study's arguments go to ``out/.checkpoint/study.json``, so ``resume`` runs only
    the sizes not finished; in-simulation checkpoints are not taken (``checkpoint_every``
    must be None).
    """
    from lmms import checkpoint as ckp
    from lmms.runner import choose_driver, simulate_batch

    t0 = time.perf_counter()
    if executor != "local":
        check_executor(executor, scheduler, workers)
        if checkpoint_every is not None:
            raise ScenarioError(CHECKPOINTS_ARE_LOCAL)
    scs = plan_study(robots, mode, history, duration, runs, seed, threads, backend, driver)
    out = Path(out)
    if executor == "local":  # Dask: made by the first result saved, once the cluster is up
        out.mkdir(parents=True, exist_ok=True)
    columns = scale_columns(n_phases(scs[0]))
    info: dict[str, Any] = {
        "study": "scale",
        "mode": mode,
        "robots": [sc.robots.count for sc in scs],
        "runs": {str(sc.robots.count): sc.run.runs for sc in scs},
        "history": int(history),
        "duration": float(scs[0].run.duration),
        "events": [{"time": e.time, "puck_fractions": list(e.puck_fractions)}
                   for e in scs[0].schedule.events],
        "initial_puck_fractions": list(scs[0].tasks.initial_puck_fractions),
        "density": {"robots": PAPER_ROBOTS, "pucks": PAPER_PUCKS, "area": PAPER_AREA},
        "seed": int(seed),
        "backend": backend,
        "driver": driver,
        "threads": int(threads) or (os.cpu_count() or 1),
        "machine": f"{platform.machine()} {os.cpu_count()} cpus",
    }
    info["version"] = __version__
    ck_root = out / ckp.CHECKPOINT_DIR

    def write_study() -> None:
        ckp.write_study(ck_root, {
            "command": "scale", "robots": [int(r) for r in robots], "mode": mode,
            "history": int(history), "duration": float(duration), "runs": int(runs),
            "seed": int(seed), "backend": backend, "driver": driver,
            "checkpoint_every": None if checkpoint_every is None else float(checkpoint_every),
            **({"executor": executor} if executor != "local" else {})})

    if checkpoint_every is not None and not resume:
        write_study()
    got: dict[int, tuple[Result, dict[str, Any]]] = {}
    files: list[Path] = []

    def finish(i: int, res: Result) -> None:
        """Measure, save and tabulate swarm size i (scale.csv and .png in ascending N)."""
        sc = scs[i]
        drv = res.meta.get("driver", choose_driver(sc, sc.run.runs))
        nbytes = world_bytes(sc, drv)
        row = scale_row(res, nbytes / (sc.run.runs * sc.robots.count), mode)
        got[i] = (res, row)
        files.append(res.save(out / swarm_dir_name(sc.robots.count)))
        rows_now = [got[k][1] for k in sorted(got)]
        atomic_write(out / "scale.csv", scale_csv(rows_now, columns))
        scale_figure(rows_now, out / "scale.png")
        if on_done is not None:
            on_done(row, i, len(scs))

    def finished_before(sc: Scenario) -> bool:
        return resume and (out / swarm_dir_name(sc.robots.count) / "summary.json").is_file()

    if executor == "dask":
        info["executor"] = executor
        info["threads"] = 1  # per task: every Dask task runs single-threaded
        todo = []
        for i, sc in enumerate(scs):
            if finished_before(sc):  # read back, as the local path does
                if on_start is not None:
                    on_start(sc, i, len(scs))
                finish(i, Result.load(out / swarm_dir_name(sc.robots.count)))
            else:
                todo.append(i)
        # largest first: the biggest swarm sets the study's length
        pieces = [Piece(f"N={scs[i].robots.count}", run_batch,
                        (scs[i].with_run(threads=1), [(int(history), int(history))]), tag=i)
                  for i in sorted(todo, key=lambda i: -scs[i].robots.count)]

        def plan(threads: int) -> list[Piece]:
            if not resume:  # the cluster is up: from now on there is something to resume
                write_study()
            for piece in pieces:
                if on_start is not None:
                    on_start(scs[piece.tag], piece.tag, len(scs))
            return pieces

        def piece_done(piece: Piece, value: tuple[list[Result], dict[str, Any]]) -> None:
            res = value[0][0]
            res.scenario.run.threads = scs[piece.tag].run.threads  # as recorded locally
            finish(piece.tag, res)

        info["cluster"] = (run_pieces(plan, scheduler=scheduler, workers=workers,
                                      on_done=piece_done)[1] if pieces else None)
    for i, sc in enumerate(scs if executor == "local" else []):
        if on_start is not None:
            on_start(sc, i, len(scs))
        n = sc.robots.count
        piece = out / swarm_dir_name(n)
        if finished_before(sc):  # finished before the kill
            res = Result.load(piece)
        else:
            ck = None if checkpoint_every is None else ckp.Checkpointing(
                ck_root / swarm_dir_name(n), checkpoint_every, extra={"command": "scale"})
            res = simulate_batch(sc, [(int(history), int(history))], progress=progress,
                                 label=f"N={n}", checkpoint=ck)[0]
            if ck is not None:
                res.save(piece)
                ckp.remove(ck.directory)
        finish(i, res)
    results = [got[k][0] for k in sorted(got)]
    rows = [got[k][1] for k in sorted(got)]
    info["wall_seconds"] = time.perf_counter() - t0
    files.append(out / "scale.csv")
    files.append(out / "scale.png")
    files.append(atomic_write(out / "scale.json", json_text(info)))
    ckp.remove(ck_root)
    return ScaleReport(out=out, results=results, rows=rows, info=info, files=files)

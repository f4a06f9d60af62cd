"""Parameter sweeps: a cartesian grid over any scenario fields, run locally or on Dask.

A sweep file (TOML) names a base scenario, the fields to vary and how often to run each
point::

    base = "paper"                      # the paper preset, or a scenario file (relative to
                                        # the sweep file)
    runs = 4                            # runs per point
    seeds = [0, 1, 2]                   # each seed is its own point
    duration = 3000.0                   # optional: seconds per run (see below)
    metric = "abs_error"                # optional: the figure's metric
    [set]                               # optional: fields fixed for every point
    "robots.count" = 40
    [grid]                              # the cartesian product of these lists ...
    "pucks.count" = [50, 100]
    [zip]                               # ... times one axis of lists varied together
    "controller.puck_history" = [10, 30, 100]
    "controller.robot_history" = [10, 30, 100]

Points: every combination of the ``[grid]`` lists (first key slowest), times the ``[zip]``
axis, times ``seeds`` (fastest). Every point is validated (:func:`lmms.scenario.from_dict`)
before anything runs; a bad sweep raises one :class:`~lmms.scenario.ScenarioError` line.
``duration``: with ``base = "paper"`` a duration below 30 000 s moves the two changes to
duration/3 and 2*duration/3 (as ``lmms reproduce``); with a scenario file, events at or after
it are dropped (as ``lmms run``).

Execution (:func:`run_sweep`): points whose scenarios differ only in their history lengths
(same seed, robots, pucks, ...) are packed into one batched world
(:func:`lmms.runner.simulate_batch`, environment axis = points x runs): the draws are keyed by
(seed, run, ...), so a point's result does not depend on its batch. ``executor="local"`` runs
the batches one after the other in this process, split over the machine's cores as the runner
does; ``executor="dask"`` submits them as tasks to a Dask distributed cluster (a scheduler
address, or a ``LocalCluster`` of single-threaded worker processes), splitting batches until
every worker has one, with ``retries`` for a task that fails and Dask's rescheduling for a
worker that dies. Results come back to this process, which writes them: the workers need no
shared file system. The Dask path is :func:`run_pieces` (any picklable :class:`Piece` of
work), which ``lmms reproduce``, ``lmms scale`` and ``lmms tradeoff`` use too.

Outputs (in ``out``): ``points/<name>/``, one result directory per point (the ``lmms run``
format plus ``point.json``: the swept values, the content hash of the point's scenario, its
``sweep.csv`` rows, wall seconds), each written to a temporary directory and renamed into
place when the point finishes; ``sweep.csv`` (one row per (point, phase), :func:`csv_columns`);
``sweep.json`` (the sweep's parameters, executor, cluster and machine, which points ran and
which were skipped, batches); ``sweep.png`` (:func:`build_sweep_figure`). A rerun skips every
point whose directory holds a ``point.json`` with the same hash, so an interrupted sweep
resumes and a changed sweep file recomputes only the points whose scenario changed.

Times are in seconds, fractions are shares of alive robots (red = the first task).
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import logging
import math
import os
import platform
import re
import secrets
import shutil
import socket
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from lmms import metrics, tables
from lmms.io import atomic_write, finite, json_text, jsonable
from lmms.resources import check_kernel_rule
from lmms.result import Result
from lmms.scenario import (
    Scenario,
    ScenarioError,
    dumps_toml,
    from_dict,
    load_scenario,
    to_dict,
    validate,
)
from lmms.studies.common import batch_bytes, memory_limit, phase_switch_rates, study_events
from lmms.version import __version__

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    import tomli as tomllib

#: The keys a sweep file may have at its top level.
SWEEP_KEYS: tuple[str, ...] = ("base", "runs", "seeds", "duration", "metric", "set", "grid",
                               "zip")
#: Ways of running a sweep.
EXECUTORS: tuple[str, ...] = ("local", "dask")
#: Metrics the figure can show (``sweep.csv`` columns, per phase).
METRICS: tuple[str, ...] = ("abs_error", "robot_red_mean", "robot_red_std", "convergence_time",
                            "switches_per_robot_hour", "pucks_per_robot_hour", "wall_seconds")
#: Scenario fields a sweep sets through its own keys, never through [set], [grid] or [zip].
RESERVED: dict[str, str] = {"run.runs": "runs", "run.seed": "seeds"}
#: What to install for ``executor="dask"``.
DASK_HINT = 'pip install -e ".[cluster]"'
#: The sub-directory of a sweep's output that holds one result directory per point.
POINTS_DIR = "points"
#: Metric columns of ``sweep.csv``, after the point's own columns.
PHASE_COLUMNS: tuple[str, ...] = (
    "phase", "start", "end", "target_red", "robot_red_mean", "robot_red_std", "abs_error",
    "convergence_time", "convergence_time_mean", "converged_runs", "switches_per_robot_hour",
    "pucks_per_robot_hour", "wall_seconds")
_INT_COLUMNS = {"seed", "runs", "phase", "converged_runs"}
#: Seconds to wait for a Dask cluster's workers before giving up.
WORKER_WAIT_S = 120.0
#: Longest point directory name before it is shortened with a hash.
_MAX_NAME = 150


class ExecutorUnavailable(ScenarioError):
    """The executor asked for cannot run here (Dask missing, scheduler unreachable): bad
    input to a command, so it exits 2 with this one line."""


class SweepFailed(RuntimeError):
    """A batch (or a study's piece, :func:`run_pieces`) failed even after its retries; the
    points (pieces) finished before it are kept."""


# --------------------------------------------------------------------------------------------
# The sweep file
# --------------------------------------------------------------------------------------------


@dataclass
class Point:
    """One point of a sweep: the swept fields' values, its seed and its validated scenario
    (``runs`` runs). ``name`` is its directory under ``points/``; ``digest`` the content hash
    of its scenario (:func:`scenario_digest`)."""

    name: str
    values: dict[str, Any]
    seed: int
    scenario: Scenario
    digest: str


@dataclass
class Sweep:
    """A parsed, validated sweep file (see the module docstring): its settings and every
    point, in sweep order."""

    source: str
    base: str
    runs: int
    seeds: list[int]
    duration: float | None
    metric: str
    fixed: dict[str, Any]
    grid: dict[str, list[Any]]
    zipped: dict[str, list[Any]]
    points: list[Point] = field(default_factory=list)

    @property
    def fields(self) -> list[str]:
        """The swept scenario fields, grid first then zip: one ``sweep.csv`` column each."""
        return list(self.grid) + list(self.zipped)

    @property
    def axes(self) -> list[list[str]]:
        """The sweep's axes: one per grid field, one for the whole zip (its fields)."""
        return [[k] for k in self.grid] + ([list(self.zipped)] if self.zipped else [])

    def info(self) -> dict[str, Any]:
        """The sweep's parameters as plain JSON values (``sweep.json``'s ``sweep`` entry)."""
        return jsonable({"source": self.source, "base": self.base, "runs": self.runs,
                         "seeds": self.seeds, "duration": self.duration, "metric": self.metric,
                         "set": self.fixed, "grid": self.grid, "zip": self.zipped,
                         "fields": self.fields, "points": len(self.points)})


def load_sweep(path: str | os.PathLike[str]) -> Sweep:
    """Read and validate a sweep file (UTF-8 TOML). Every error is one
    :class:`ScenarioError` line that starts with the file name; nothing is run."""
    name = os.fspath(path)
    try:
        raw = Path(name).read_bytes()
    except OSError as err:
        raise ScenarioError(f"{name}: cannot read sweep file: {err.strerror or err}") from err
    try:
        data = tomllib.loads(raw.decode("utf-8-sig"))
    except UnicodeDecodeError as err:
        raise ScenarioError(f"{name}: not UTF-8 text ({err.reason} at byte {err.start})") from err
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{name}: {' '.join(str(err).split())}") from err
    return parse_sweep(data, source=name, root=Path(name).resolve().parent)


def parse_sweep(data: Mapping[str, Any], source: str = "<sweep>",
                root: str | os.PathLike[str] = ".") -> Sweep:
    """Validate a sweep given as plain data (a parsed sweep file) and build its points.

    ``root``: the folder a relative ``base`` path is taken from (the sweep file's). Raises
    :class:`ScenarioError` ("``source``: ..."), one line, for an unknown key or field, an
    empty grid, lists of unequal length in ``[zip]``, a value a field does not take, or two
    points with the same scenario.
    """
    def fail(msg: str) -> ScenarioError:
        return ScenarioError(f"{source}: {msg}")

    if not isinstance(data, Mapping):
        raise fail("a sweep must be a table")
    for key in data:
        if key not in SWEEP_KEYS:
            raise fail(f"unknown key {key!r} (a sweep file has {', '.join(SWEEP_KEYS)})")
    base_name = data.get("base", "paper")
    if not isinstance(base_name, str) or not base_name:
        raise fail(f"base must be \"paper\" or the path of a scenario file, got {base_name!r}")
    if base_name == "paper":
        base = Scenario.paper()
    else:
        p = Path(base_name)
        try:
            base = load_scenario(p if p.is_absolute() else Path(root) / p)
        except ScenarioError as err:
            raise fail(f"base: {err}") from None
    runs = data.get("runs", base.run.runs)
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise fail(f"runs must be an integer >= 1, got {runs!r}")
    seeds = data.get("seeds", [base.run.seed])
    if (not isinstance(seeds, list) or not seeds
            or any(isinstance(s, bool) or not isinstance(s, int) for s in seeds)):
        raise fail(f"seeds must be a non-empty list of integers, e.g. [0, 1, 2], got {seeds!r}")
    bad = [s for s in seeds if not 0 <= s < 2**32]
    if bad:
        raise fail(f"seeds must be in [0, 2**32), got {bad[0]!r}")
    if len(set(seeds)) != len(seeds):
        raise fail(f"seeds must be distinct, got {seeds!r}")
    metric = data.get("metric", METRICS[0])
    if metric not in METRICS:
        raise fail(f"metric must be one of {', '.join(METRICS)}, got {metric!r}")
    duration = data.get("duration")
    if duration is not None:
        if isinstance(duration, bool) or not isinstance(duration, (int, float)) \
                or not math.isfinite(duration) or duration <= 0:
            raise fail(f"duration must be a number of seconds > 0, got {duration!r}")
        duration = float(duration)
        base = _with_duration(base, duration, paper=base_name == "paper", fail=fail)

    tables_ = {}
    for section in ("set", "grid", "zip"):
        t = data.get(section, {})
        if not isinstance(t, Mapping):
            raise fail(f"[{section}] must be a table of \"section.key\" = value, got {t!r}")
        for key in t:
            _check_field(str(key), section, fail)
        tables_[section] = dict(t)
    fixed, grid, zipped = tables_["set"], tables_["grid"], tables_["zip"]
    for section, t in (("grid", grid), ("zip", zipped)):
        for key, values in t.items():
            if not isinstance(values, list):
                raise fail(f"[{section}] {key!r} must be a list of values, got {values!r}")
            if not values:
                raise fail(f"[{section}] {key!r} is an empty list: nothing to sweep")
    if not grid and not zipped:
        raise fail("the grid is empty: [grid] and [zip] name no field to sweep")
    both = [k for k in grid if k in zipped] + [k for k in fixed if k in grid or k in zipped]
    if both:
        raise fail(f"{both[0]!r} is given twice (in [set], [grid] and [zip] at most once)")
    lengths = {len(v) for v in zipped.values()}
    if len(lengths) > 1:
        raise fail("[zip] lists must have the same length, got "
                   + ", ".join(f"{k}: {len(v)}" for k, v in zipped.items()))

    if fixed:
        try:
            base = _assign(base, fixed)
        except ScenarioError as err:
            raise fail(f"[set]: {err}") from None
    base = base.with_run(runs=runs)

    sweep = Sweep(source=source, base=base_name, runs=runs, seeds=list(seeds),
                  duration=duration, metric=metric, fixed=fixed, grid=grid, zipped=zipped)
    zip_rows = [dict(zip(zipped, vals, strict=True)) for vals in zip(*zipped.values(),
                                                                      strict=True)] or [{}]
    seen: dict[str, str] = {}
    for combo in itertools.product(*grid.values()):
        for zrow in zip_rows:
            assigned = dict(zip(grid, combo, strict=True)) | zrow
            for seed in seeds:
                label = ", ".join(f"{k}={_show(v)}" for k, v in assigned.items())
                try:
                    sc = _assign(base, assigned).with_run(seed=seed)
                    validate(sc)
                    check_kernel_rule(sc)  # every point, before the first one runs
                except ScenarioError as err:
                    raise fail(f"point {label}, seed={seed}: {err}") from None
                values = _canonical(sc, list(assigned))
                digest = scenario_digest(sc)
                if digest in seen:
                    raise fail(f"points {seen[digest]} and {label}, seed={seed} are the same "
                               "scenario (a value given twice?)")
                seen[digest] = f"{label}, seed={seed}"
                sweep.points.append(Point(name=point_name(values, seed), values=values,
                                          seed=int(seed), scenario=sc, digest=digest))
    names = [p.name for p in sweep.points]
    if len(set(names)) != len(names):  # values that differ only in characters we replace
        for p in sweep.points:
            if names.count(p.name) > 1:
                p.name = f"{p.name}~{p.digest[:12]}"
    return sweep


def _with_duration(base: Scenario, duration: float, *, paper: bool,
                   fail: Callable[[str], ScenarioError]) -> Scenario:
    """``base`` with run.duration = ``duration`` s: the paper's events moved as in ``lmms
    reproduce`` for the paper preset, events at or after it dropped for a scenario file."""
    sc = base.copy()
    sc.run.duration = duration
    if paper:
        w = sc.run.switch_window
        if duration < 3 * w:
            raise fail(f"duration must be >= {3 * w:g} s for the paper preset's three phases "
                       f"(one {w:g}-s switch window each), got {duration!r}")
        sc.schedule.events = study_events(duration, w)
    else:
        sc.schedule.events = [e for e in sc.schedule.events if e.time < duration]
    try:
        return validate(sc)
    except ScenarioError as err:
        raise fail(f"duration: {err}") from None


def _check_field(key: str, section: str, fail: Callable[[str], ScenarioError]) -> None:
    """``key`` names a scenario field as "section.key" (and not one the sweep sets itself)."""
    if key in RESERVED:
        raise fail(f"[{section}] {key!r}: use the top-level key {RESERVED[key]!r} instead")
    sec, dot, name = key.partition(".")
    if not dot or not sec or not name or "." in name:
        raise fail(f"[{section}] {key!r} must name a scenario field as \"section.key\", e.g. "
                   "\"robots.count\"")
    known = {f.name: {g.name for g in fields(getattr(Scenario(), f.name))}
             for f in fields(Scenario)}
    if sec in known and name in known[sec]:
        return
    try:  # the scenario's own message, with its "did you mean" suggestion
        from_dict({sec: {name: None}} if sec in known else {sec: {}})
    except ScenarioError as err:
        raise fail(f"[{section}] unknown field {key!r}: {err}") from None
    raise fail(f"[{section}] unknown field {key!r}")  # pragma: no cover - from_dict raised


def _assign(sc: Scenario, values: Mapping[str, Any]) -> Scenario:
    """A validated copy of ``sc`` with each "section.key" of ``values`` set."""
    d = to_dict(sc)
    for key, v in values.items():
        sec, _, name = key.partition(".")
        d.setdefault(sec, {})[name] = v
    return from_dict(d)


def _canonical(sc: Scenario, keys: Sequence[str]) -> dict[str, Any]:
    """The values of ``keys`` as the validated scenario holds them (ints of float fields
    become floats), as plain data."""
    d = to_dict(sc)
    out = {}
    for key in keys:
        sec, _, name = key.partition(".")
        out[key] = d.get(sec, {}).get(name)
    return out


def _show(v: Any) -> str:
    """A swept value as text: TOML spelling for booleans, shortest repr for floats, lists
    as JSON."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v, separators=(",", ":"))
    return str(v)


def point_name(values: Mapping[str, Any], seed: int) -> str:
    """The directory name of a point: ``field=value,...,seed=S`` with characters other than
    letters, digits and ``._=,+-`` replaced by ``_``; shortened with a hash when longer than
    150 characters. Stable under reordering of the sweep's other points, so a grown sweep
    finds the points it already has."""
    text = ",".join([f"{k}={_show(v)}" for k, v in values.items()] + [f"seed={int(seed)}"])
    safe = re.sub(r"[^A-Za-z0-9._=,+\-]", "_", text)
    if len(safe) > _MAX_NAME:
        safe = safe[:_MAX_NAME - 13] + "~" + hashlib.sha256(text.encode()).hexdigest()[:12]
    return safe


def scenario_digest(sc: Scenario) -> str:
    """SHA-256 (hex) of the point's resolved scenario as TOML (``run.threads`` left out:
    results do not depend on it) and the lmms version: a point directory is reused only
    when this matches."""
    canon = sc.with_run(threads=0)
    return hashlib.sha256(f"lmms {__version__}\n{dumps_toml(canon)}".encode()).hexdigest()


# --------------------------------------------------------------------------------------------
# Batches
# --------------------------------------------------------------------------------------------


def batch_key(sc: Scenario) -> str:
    """Points with the same key differ only in their history lengths and can share one
    batched world (:func:`lmms.runner.simulate_batch`)."""
    k = sc.with_run(threads=0)
    k.controller.puck_history = k.controller.robot_history = 1
    return dumps_toml(k)


def plan_tasks(points: Sequence[Point], workers: int = 1,
               limit: int | None = None) -> list[list[Point]]:
    """Group ``points`` into batches, each one batched world: points with the same
    :func:`batch_key`, in sweep order, split where one world would exceed ``limit`` bytes
    (default :func:`lmms.studies.common.memory_limit`); then the largest batch is halved
    until there are at least ``workers`` batches or none has two points left (so every Dask
    worker gets one)."""
    limit = memory_limit() if limit is None else int(limit)
    groups: dict[str, list[Point]] = {}
    for p in points:
        groups.setdefault(batch_key(p.scenario), []).append(p)
    tasks: list[list[Point]] = []
    for group in groups.values():
        cur: list[Point] = []
        for p in group:
            hs = [max(q.scenario.controller.puck_history, q.scenario.controller.robot_history)
                  for q in cur + [p]]
            if cur and batch_bytes(p.scenario, hs) > limit:
                tasks.append(cur)
                cur = []
            cur.append(p)
        tasks.append(cur)
    return halve(tasks, workers)


def halve(groups: Sequence[Sequence[Any]], count: int) -> list[list[Any]]:
    """``groups`` (lists of work, in order) with the largest halved (first half first, in
    its place) until there are at least ``count`` groups or none has two items left: how
    work is split so that every one of ``count`` Dask worker threads gets some."""
    tasks = [list(g) for g in groups]
    while len(tasks) < count:
        big = max(range(len(tasks)), key=lambda i: len(tasks[i]))
        if len(tasks[big]) < 2:
            break
        t = tasks.pop(big)
        tasks[big:big] = [t[: len(t) // 2], t[len(t) // 2:]]
    return tasks


def run_batch(sc: Scenario, histories: Sequence[tuple[int, int]],
              progress: bool | None = False) -> tuple[list[Result], dict[str, Any]]:
    """Simulate one batch (the task a Dask worker runs): ``sc.run.runs`` runs of ``sc`` for
    each (puck history, robot history) pair in one batched world. Returns the Results, in
    order, and where it ran (``host``, ``pid``). Sets Taichi's environment first, as every
    worker process must."""
    from lmms.runner import set_taichi_environment

    set_taichi_environment()
    from lmms.runner import simulate_batch

    results = simulate_batch(sc, [tuple(h) for h in histories], progress=progress,
                             label=f"sweep batch ({len(histories)} points)")
    return results, {"host": socket.gethostname(), "pid": os.getpid()}


# --------------------------------------------------------------------------------------------
# Measures and the table
# --------------------------------------------------------------------------------------------


def phase_pucks_rates(result: Result) -> list[float | None]:
    """Pucks collected (all types) per alive robot and hour within each phase, mean over
    runs: the samples with start < t <= end (each counts the interval ending at t), divided
    by their mean alive robots times their total length in hours. ``None`` for a phase with
    no sample."""
    sc = result.scenario
    t = np.asarray(result.times, dtype=np.float64)
    col = np.asarray(result.collected, dtype=np.float64).sum(axis=-1)
    alive = np.asarray(result.alive, dtype=np.float64)
    out: list[float | None] = []
    for start, end, _ in metrics.phases(sc):
        sel = (t > start + 1e-9) & (t <= end + 1e-9)
        hours = sel.sum() * float(sc.run.sample_interval) / 3600.0
        rates = [col[r, sel].sum() / (alive[r, sel].mean() * hours)
                 for r in range(col.shape[0]) if hours > 0 and alive[r, sel].mean() > 0]
        out.append(float(np.mean(rates)) if rates else None)
    return out


def csv_columns(sweep_fields: Sequence[str]) -> tuple[str, ...]:
    """Columns of ``sweep.csv``: ``point``, one per swept field, ``seed``, ``runs``, then
    :data:`PHASE_COLUMNS`."""
    return ("point", *sweep_fields, "seed", "runs", *PHASE_COLUMNS)


def point_rows(point: Point, result: Result, wall_seconds: float | None) -> list[dict[str, Any]]:
    """The ``sweep.csv`` rows of one point, one per phase.

    - ``point``: its directory name; one column per swept field (its value as text: TOML
      booleans, shortest float repr, lists as JSON); ``seed``, ``runs``.
    - ``phase``, ``start``, ``end`` (s), ``target_red``: red puck share of the phase.
    - ``robot_red_mean``, ``robot_red_std``: red robot share over the phase's last quarter,
      mean and std across runs; ``abs_error`` = ``|robot_red_mean - target_red|``.
    - ``convergence_time``: of the across-run mean (200-s trailing average within +-0.05 of
      the steady state for good; s from the phase's start; empty: never);
      ``convergence_time_mean``, ``converged_runs``: the per-run version (500 s, +-0.1).
      (:func:`lmms.metrics.phase_convergence`).
    - ``switches_per_robot_hour`` (:func:`lmms.studies.common.phase_switch_rates`) and
      ``pucks_per_robot_hour`` (:func:`phase_pucks_rates`), within the phase.
    - ``wall_seconds``: the point's share of its batch's wall time (batch wall x the point's
      runs / the batch's environments); the same on every phase row. The only column that
      differs between two runs of one sweep.
    """
    red = result.scenario.tasks.names[0]
    stats = metrics.phase_stats(result)
    conv = metrics.phase_convergence(result)
    switches = phase_switch_rates(result)
    pucks = phase_pucks_rates(result)
    head = {"point": point.name, **{k: _show(v) for k, v in point.values.items()},
            "seed": point.seed, "runs": result.runs}
    rows = []
    for i, (st, cv, sw, pk) in enumerate(zip(stats, conv, switches, pucks, strict=True)):
        mean, target = st["robot_fraction_mean"][red], st["target"][red]
        rows.append(head | {
            "phase": i, "start": float(st["start"]), "end": float(st["end"]),
            "target_red": float(target), "robot_red_mean": finite(mean),
            "robot_red_std": finite(st["robot_fraction_std"][red]),
            "abs_error": finite(abs(mean - target)),
            "convergence_time": cv["convergence_time"],
            "convergence_time_mean": cv["convergence_time_mean"],
            "converged_runs": int(cv["converged_runs"]),
            "switches_per_robot_hour": sw, "pucks_per_robot_hour": pk,
            "wall_seconds": finite(wall_seconds),
        })
    return rows


def sweep_csv(rows: Sequence[dict[str, Any]], sweep_fields: Sequence[str]) -> str:
    """``sweep.csv`` text (header :func:`csv_columns`; floats as shortest exact repr,
    empty cells for ``None``), readable with ``pandas.read_csv`` as it is."""
    return tables.format_rows(rows, csv_columns(sweep_fields), _INT_COLUMNS,
                              {"point", *sweep_fields})


# --------------------------------------------------------------------------------------------
# Point directories
# --------------------------------------------------------------------------------------------


def point_status(out: str | os.PathLike[str], point: Point) -> str:
    """``"done"`` when ``out/points/<name>/point.json`` holds this point's digest,
    ``"changed"`` when the directory exists but does not (other scenario, or unreadable),
    ``"new"`` when there is none."""
    d = Path(out) / POINTS_DIR / point.name
    if not d.exists():
        return "new"
    try:
        meta = json.loads((d / "point.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return "changed"
    return "done" if isinstance(meta, dict) and meta.get("digest") == point.digest else "changed"


def read_point(out: str | os.PathLike[str], point: Point) -> dict[str, Any]:
    """The ``point.json`` of a finished point (its rows, wall seconds, batch)."""
    path = Path(out) / POINTS_DIR / point.name / "point.json"
    return json.loads(path.read_text(encoding="utf-8"))


def write_point(out: str | os.PathLike[str], point: Point, result: Result,
                info: dict[str, Any]) -> dict[str, Any]:
    """Write one finished point atomically: the Result (its scenario set to the point's) and
    ``point.json`` go to a temporary directory beside the final one, which is then renamed
    into place (an old directory of the same name is moved aside first and removed after).
    A reader, or a rerun after a crash, sees the whole point or none of it. Returns the
    ``point.json`` content."""
    root = Path(out) / POINTS_DIR
    root.mkdir(parents=True, exist_ok=True)
    result.scenario = point.scenario.copy()
    wall = info.get("wall_seconds")
    meta = jsonable({"name": point.name, "values": point.values, "seed": point.seed,
                     "runs": point.scenario.run.runs, "digest": point.digest,
                     "wall_seconds": wall, "batch": info,
                     "rows": point_rows(point, result, wall)})
    token = f"{os.getpid()}.{secrets.token_hex(4)}"
    tmp = root / f".{point.name}.{token}.tmp"
    try:
        result.save(tmp)
        atomic_write(tmp / "point.json", json_text(meta))
        final = root / point.name
        old = None
        if final.exists():
            old = root / f".{point.name}.{token}.old"
            os.replace(final, old)
        os.replace(tmp, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return meta


def remove_leftovers(out: str | os.PathLike[str]) -> list[Path]:
    """Remove temporary point directories a crashed sweep left in ``out/points`` (one sweep
    per output directory at a time); returns what was removed."""
    root = Path(out) / POINTS_DIR
    gone = []
    if root.is_dir():
        for d in root.iterdir():
            if d.name.startswith(".") and d.name.endswith((".tmp", ".old")) and d.is_dir():
                shutil.rmtree(d, ignore_errors=True)
                gone.append(d)
    return gone


# --------------------------------------------------------------------------------------------
# Figure
# --------------------------------------------------------------------------------------------


def _number(text: str) -> float | None:
    try:
        v = float(text)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def build_sweep_figure(rows: Sequence[dict[str, Any]], axes: Sequence[Sequence[str]],
                       metric: str = "abs_error"):
    """``sweep.png``'s figure: ``metric`` (a ``sweep.csv`` column) against the sweep's first
    axis, one line per value of the second axis (if any), one panel per phase; each marker is
    the mean over seeds and any further axes, with a +-1 std bar where there are two or more
    values. A zip axis is drawn against its first field. Non-numeric values are placed
    evenly, in sweep order."""
    from lmms.plots import new_figure

    if not rows:
        raise ValueError("build_sweep_figure needs at least one row")
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")
    xkey = axes[0][0]
    lkey = axes[1][0] if len(axes) > 1 else None
    xs = list(dict.fromkeys(r[xkey] for r in rows))
    numeric = all(_number(x) is not None for x in xs)
    pos = {x: (_number(x) if numeric else float(i)) for i, x in enumerate(xs)}
    lines = list(dict.fromkeys(r[lkey] for r in rows)) if lkey else [None]
    phases = sorted({int(r["phase"]) for r in rows})
    fig = new_figure(4.2 * len(phases) + 0.6, 3.8)
    panels = fig.subplots(1, len(phases), squeeze=False)[0]
    for ax, ph in zip(panels, phases, strict=True):
        for lv in lines:
            pts = []
            for x in xs:
                vals = [r[metric] for r in rows if r["phase"] == ph and r[xkey] == x
                        and (lkey is None or r[lkey] == lv) and r.get(metric) is not None]
                if vals:
                    m, s = metrics.mean_std(np.asarray(vals, dtype=np.float64))
                    pts.append((pos[x], float(m), float(s) if len(vals) > 1 else 0.0))
            if pts:
                px, py, ps = zip(*pts, strict=True)
                label = None if lkey is None else str(lv)
                ax.errorbar(px, py, yerr=ps, marker="o", capsize=3, label=label)
        tgt = next((r["target_red"] for r in rows if r["phase"] == ph), None)
        title = f"phase {ph}" + (f" (red pucks {tgt:.0%})" if tgt is not None else "")
        ax.set_title(title)
        ax.set_xlabel(" / ".join(axes[0]))
        if not numeric:
            ax.set_xticks([pos[x] for x in xs], xs, rotation=30, fontsize="small")
        ax.set_ylabel(metric.replace("_", " "))
        ax.grid(True, alpha=0.3)
    if lkey is not None and panels[0].get_legend_handles_labels()[0]:
        panels[0].legend(title=" / ".join(axes[1]), fontsize="x-small",
                         title_fontsize="x-small", framealpha=0.6)
    fig.suptitle(f"{metric.replace('_', ' ')}: mean ± 1 std over seeds", fontsize="medium")
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------------------------
# Executors and the sweep
# --------------------------------------------------------------------------------------------


def check_executor(executor: str, scheduler: str | None = None,
                   workers: int | None = None) -> None:
    """Fail (:class:`ExecutorUnavailable`, one line) unless ``executor`` can run here with
    these options: ``dask`` needs the optional ``cluster`` extra; ``scheduler`` needs
    ``dask``; ``workers`` >= 1, and with a scheduler the cluster has its own workers."""
    if executor not in EXECUTORS:
        raise ExecutorUnavailable(f"--executor must be one of {', '.join(EXECUTORS)}, got "
                                  f"{executor!r}")
    if workers is not None and (isinstance(workers, bool) or workers < 1):
        raise ExecutorUnavailable(f"--workers must be >= 1, got {workers!r}")
    if executor == "local":
        if scheduler:
            raise ExecutorUnavailable("--scheduler needs --executor dask")
        return
    if scheduler and workers is not None:
        raise ExecutorUnavailable("--workers sizes the LocalCluster started when no "
                                  "--scheduler is given; a scheduler's cluster has its own "
                                  "workers")
    try:
        import dask.distributed  # noqa: F401
    except ImportError:
        raise ExecutorUnavailable(f"--executor dask needs Dask distributed: {DASK_HINT}") \
            from None


@dataclass
class SweepReport:
    """What :func:`run_sweep` did: the point names it ran and skipped, the ``sweep.csv``
    rows (sweep order), ``sweep.json``'s content and the files written."""

    out: Path
    ran: list[str]
    skipped: list[str]
    rows: list[dict[str, Any]]
    info: dict[str, Any]
    files: list[Path]


def _machine() -> dict[str, Any]:
    return {"host": socket.gethostname(), "platform": platform.platform(),
            "machine": platform.machine(), "cpus": os.cpu_count(),
            "python": platform.python_version()}


def run_sweep(sweep: Sweep, out: str | os.PathLike[str], executor: str = "local", *,
              scheduler: str | None = None, workers: int | None = None, retries: int = 2,
              progress: bool | None = None,
              on_point: Callable[[str, str, dict[str, Any] | None], None] | None = None,
              ) -> SweepReport:
    """Run the points of ``sweep`` not finished in ``out`` and write the sweep's outputs.

    ``executor``: ``"local"`` runs the batches (:func:`plan_tasks`) in this process, each
    split over ``workers`` cores (default: the scenario's ``run.threads``, 0 = all) as
    :func:`lmms.runner.simulate_batch` does; ``"dask"`` submits them to the Dask scheduler at
    ``scheduler``, or to a ``LocalCluster`` of ``workers`` (default: all cores)
    single-threaded worker processes started here, with ``retries`` retries per task (a
    worker that dies has its task rescheduled by Dask). ``progress``: the local executor's
    progress bars (None: on a terminal). ``on_point(name, status, point_json)`` is called
    once per point: status ``"skipped"`` (finished before; ``point_json`` None) before
    anything runs, ``"ran"`` as each point is written. Results do not depend on the
    executor: only ``wall_seconds`` differs.

    Writes ``out/points/<name>/`` per point (atomically, as it finishes), ``sweep.csv`` (after
    every batch), ``sweep.json`` and ``sweep.png``. Raises :class:`ExecutorUnavailable` before
    anything runs when the executor cannot, :class:`SweepFailed` when a batch fails after its
    retries (finished points are kept). Call it from a script under ``if __name__ ==
    "__main__":`` (worker processes are spawned).
    """
    check_executor(executor, scheduler, workers)
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    remove_leftovers(out)
    status = {p.name: point_status(out, p) for p in sweep.points}
    todo = [p for p in sweep.points if status[p.name] != "done"]
    skipped = [p.name for p in sweep.points if status[p.name] == "done"]
    for name in skipped:
        if on_point is not None:
            on_point(name, "skipped", None)
    done: dict[str, dict[str, Any]] = {}
    ran: list[str] = []
    batches: list[dict[str, Any]] = []
    cluster_info: dict[str, Any] | None = None

    def finish(task: list[Point], results: list[Result], where: dict[str, Any]) -> None:
        wall = float(results[0].meta.get("wall_seconds", math.nan)) if results else math.nan
        envs = sum(p.scenario.run.runs for p in task)
        batches.append({"points": [p.name for p in task], "environments": envs,
                        "wall_seconds": wall, **where})
        for p, res in zip(task, results, strict=True):
            info = {"wall_seconds": wall * p.scenario.run.runs / envs, "batch_points": len(task),
                    "batch_environments": envs, "batch_wall_seconds": wall,
                    "executor": executor, **where}
            done[p.name] = write_point(out, p, res, info)
            ran.append(p.name)
            if on_point is not None:
                on_point(p.name, "ran", done[p.name])
        write_csv()

    def rows_now() -> list[dict[str, Any]]:
        rows = []
        for p in sweep.points:
            meta = done.get(p.name)
            if meta is None and status[p.name] == "done":
                meta = done[p.name] = read_point(out, p)
            if meta is not None:
                rows.extend(meta["rows"])
        return rows

    def write_csv() -> None:
        atomic_write(out / "sweep.csv", sweep_csv(rows_now(), sweep.fields))

    try:
        if todo and executor == "local":
            threads = workers
            for task in plan_tasks(todo, 1):
                sc = task[0].scenario if threads is None else task[0].scenario.with_run(
                    threads=threads)
                hist = [(p.scenario.controller.puck_history, p.scenario.controller.robot_history)
                        for p in task]
                results, where = run_batch(sc, hist, progress=progress)
                finish(task, results, where)
        elif todo:
            cluster_info = _run_dask(todo, scheduler, workers, retries, finish)
    finally:
        write_csv()
    rows = rows_now()
    files = [out / "sweep.csv"]
    info = {
        "study": "sweep",
        "sweep": sweep.info(),
        "columns": list(csv_columns(sweep.fields)),
        "executor": executor,
        "scheduler": scheduler,
        "workers": workers,
        "cluster": cluster_info,
        "machine": _machine(),
        "version": __version__,
        "ran": ran,
        "skipped": skipped,
        "batches": batches,
        "wall_seconds": time.perf_counter() - t0,
    }
    if rows:
        from lmms.plots import save_png

        files.append(save_png(build_sweep_figure(rows, sweep.axes, sweep.metric),
                              out / "sweep.png"))
    info["wall_seconds"] = time.perf_counter() - t0
    files.append(atomic_write(out / "sweep.json", json_text(jsonable(info))))
    return SweepReport(out=out, ran=ran, skipped=skipped, rows=rows, info=info, files=files)


def _run_dask(todo: list[Point], scheduler: str | None, workers: int | None, retries: int,
              finish: Callable[[list[Point], list[Result], dict[str, Any]], None]
              ) -> dict[str, Any]:
    """Submit the batches of ``todo`` to a Dask cluster (``scheduler``, or a LocalCluster of
    ``workers`` single-threaded processes) as :func:`run_pieces`, and call ``finish`` as each
    completes. Returns what the cluster was (address, workers, threads, hosts)."""
    def plan(threads: int) -> list[Piece]:
        pieces = []
        for task in plan_tasks(todo, threads):
            hist = [(p.scenario.controller.puck_history, p.scenario.controller.robot_history)
                    for p in task]
            pieces.append(Piece(f"batch of {len(task)} point(s) ({task[0].name}, ...)",
                                run_batch, (task[0].scenario.with_run(threads=1), hist),
                                tag=task))
        return pieces

    _, cluster_info = run_pieces(plan, scheduler=scheduler, workers=workers, retries=retries,
                                 on_done=lambda piece, value: finish(piece.tag, *value))
    return cluster_info


# --------------------------------------------------------------------------------------------
# Pieces on Dask: the sweep's batches and the studies' pieces
# --------------------------------------------------------------------------------------------


@dataclass
class Piece:
    """One unit of work for a Dask worker: ``fn(*args)``. ``fn`` must be a top-level function
    of an installed module (it is pickled by name; the workers need lmms installed) and
    ``args`` picklable values; what it returns comes back to this process. ``label`` names the
    piece in messages (``"H=10"``, ``"N=2000"``); ``tag`` is the caller's own (what the piece
    stands for: its points, history lengths, map keys)."""

    label: str
    fn: Callable[..., Any]
    args: tuple[Any, ...] = ()
    tag: Any = None


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None
                ) -> Iterator[tuple[Any, dict[str, Any]]]:
    """A ``dask.distributed.Client`` of the scheduler at ``scheduler`` (its workers must have
    joined within :data:`WORKER_WAIT_S` seconds), or of a ``LocalCluster`` of ``workers``
    (default: all cores) single-threaded worker processes started here and closed on exit;
    yields ``(client, cluster)``, ``cluster`` being what the cluster is (``address``,
    ``workers``, ``threads``: worker threads in all, ``hosts``). Raises
    :class:`ExecutorUnavailable` when the scheduler cannot be reached or has no worker."""
    from dask.distributed import Client, LocalCluster

    with contextlib.ExitStack() as stack:
        if scheduler:
            try:
                client = stack.enter_context(Client(scheduler, timeout="30s"))
            except (OSError, TimeoutError) as err:
                raise ExecutorUnavailable(f"--scheduler {scheduler}: cannot connect "
                                          f"({type(err).__name__}: {err})") from None
            except ValueError as err:  # not an address, e.g. no port
                raise ExecutorUnavailable(f"--scheduler {scheduler}: not a scheduler address, "
                                          f"e.g. tcp://10.0.0.5:8786 ({err})") from None
            try:
                client.wait_for_workers(1, timeout=WORKER_WAIT_S)
            except TimeoutError:
                raise ExecutorUnavailable(f"--scheduler {scheduler}: no worker joined within "
                                          f"{WORKER_WAIT_S:g} s") from None
        else:
            n = workers or os.cpu_count() or 1
            # no dashboard, and the scheduler's HTTP server (health and metrics routes, which
            # it starts anyway) on a free port rather than 8787, which another cluster may hold
            cluster = stack.enter_context(LocalCluster(
                n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                scheduler_kwargs={"dashboard_address": ":0"}))
            client = stack.enter_context(Client(cluster))
            client.wait_for_workers(n, timeout=WORKER_WAIT_S)
        try:
            yield client, cluster_of(client)
        finally:
            if not scheduler:
                # The work is done (or given up); closing the LocalCluster next races the
                # workers' heartbeats against the scheduler's shutdown, and distributed logs
                # the lost heartbeat as an error with a traceback on stderr. Silence just that
                # message, just now.
                with contextlib.suppress(Exception):
                    client.run(_quiet_teardown_heartbeats)


def cluster_of(client: Any) -> dict[str, Any]:
    """What the cluster of a Dask ``client`` is now: scheduler ``address``, ``workers``,
    ``threads`` (worker threads in all) and ``hosts``."""
    winfo = client.scheduler_info()["workers"]
    return {"address": client.scheduler.address, "workers": len(winfo),
            "threads": sum(int(w.get("nthreads", 1)) for w in winfo.values()),
            "hosts": sorted({str(w.get("host", "")) for w in winfo.values()})}


def run_pieces(plan: Sequence[Piece] | Callable[[int], Sequence[Piece]], *,
               scheduler: str | None = None, workers: int | None = None, retries: int = 2,
               on_done: Callable[[Piece, Any], None] | None = None, client: Any = None
               ) -> tuple[list[Any], dict[str, Any]]:
    """Run pieces of work as tasks on a Dask cluster (:func:`dask_client`: the scheduler at
    ``scheduler``, or a LocalCluster of ``workers`` single-threaded processes) and return
    what each returned, in piece order, and what the cluster was.

    ``plan``: the pieces, or a function of the cluster's worker threads that gives them (so
    that work can be split until every worker has some). Each task is retried ``retries``
    times when it fails; a worker that dies has its task rescheduled by Dask. ``on_done(piece,
    value)`` is called here as each piece finishes, in the order they finish (to write its
    files at once: a piece is the unit an interrupted study resumes from). Raises
    :class:`ExecutorUnavailable` (bad options, Dask missing, no cluster) before anything runs,
    and :class:`SweepFailed` when a piece fails after its retries (the others are cancelled;
    ``on_done`` has been called for those finished before). This is the path of
    ``lmms sweep``'s batches and of the pieces of ``lmms reproduce``, ``lmms scale`` and
    ``lmms tradeoff`` with ``--executor dask``. ``client``: an open client
    (:func:`dask_client`) to use instead of ``scheduler`` and ``workers``, so that several
    rounds of pieces share one cluster."""
    if client is None:
        check_executor("dask", scheduler, workers)  # before Dask is imported
    from dask.distributed import as_completed

    with contextlib.ExitStack() as stack:
        if client is None:
            client, cluster_info = stack.enter_context(dask_client(scheduler, workers))
        else:
            cluster_info = cluster_of(client)
        pieces = list(plan(cluster_info["threads"]) if callable(plan) else plan)
        token = secrets.token_hex(4)
        futures = {client.submit(p.fn, *p.args, key=f"lmms-piece-{i}-{token}", pure=False,
                                 retries=retries): i for i, p in enumerate(pieces)}
        values: list[Any] = [None] * len(pieces)
        for fut in as_completed(list(futures)):
            i = futures[fut]
            try:
                values[i] = fut.result()
            except Exception as err:  # noqa: BLE001 - reported as one failed piece
                for f in futures:
                    f.cancel()
                raise SweepFailed(f"{pieces[i].label} failed after {retries} retries: "
                                  f"{type(err).__name__}: {err}") from err
            if on_done is not None:
                on_done(pieces[i], values[i])
    return values, cluster_info


#: What distributed's worker logs when a heartbeat meets a closing scheduler.
_HEARTBEAT_LOST = "Failed to communicate with scheduler during heartbeat"


def _drop_lost_heartbeat(record: logging.LogRecord) -> bool:
    """Logging filter: False for the lost-heartbeat record of a closing cluster."""
    return not str(record.msg).startswith(_HEARTBEAT_LOST)


def _quiet_teardown_heartbeats() -> None:
    """Run on each LocalCluster worker just before the cluster closes (see dask_client)."""
    logging.getLogger("distributed.worker").addFilter(_drop_lost_heartbeat)


__all__ = [
    "DASK_HINT", "EXECUTORS", "METRICS", "ExecutorUnavailable", "Piece", "Point", "Sweep",
    "SweepFailed", "SweepReport", "batch_key", "build_sweep_figure", "check_executor",
    "cluster_of", "csv_columns", "dask_client", "halve", "load_sweep", "parse_sweep",
    "phase_pucks_rates", "plan_tasks", "point_name", "point_rows", "point_status", "read_point",
    "run_batch", "run_pieces", "run_sweep", "scenario_digest", "sweep_csv", "write_point",
]

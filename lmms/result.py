"""`Result`: what every level of model returns, and its on-disk form.

Arrays have a leading run axis (R), then time samples (S) and tasks (K):

- ``times`` (S,): sample times in seconds, ``0, dt_s, 2 dt_s, ..., duration``.
- ``robot_fraction`` (R, S, K): share of *alive* robots foraging each task at each sample.
- ``puck_fraction`` (R, S, K): share of pucks of each type at each sample.
- ``alive`` (R, S): number of alive robots.
- ``collected`` (R, S, K): pucks of each type collected during the interval that ends at
  the sample (0 at t = 0).
- ``window_starts`` (W,) and ``switches`` (R, W): foraging-state changes summed over windows
  ``[start, start + switch_window)`` (paper Fig. 2 uses 50 s).
- ``observations``, ``pucks_seen``, ``robots_seen`` (R,): totals over the run, for the mean
  number of objects seen per observation.
- ``sightings`` (R, K, 35) or ``None``: the same totals split by the *observer's* task k
  (embodied level only): observations by robots on k, pucks they saw, pucks of type k they
  saw, robots they saw, robots on task k they saw (true types); and, for the puck then the
  robot history, after each observation that leaves it full, for its newest 5, 10, 20, 50
  entries (where fewer than H) and all H: how many, and the sum and sum of squares of its
  entries of colour k (the spread of the history contents and how it grows with length).
  ``lmms calibrate`` measures the task-conditional observation model of the well-mixed
  levels from it; on disk ``sightings.csv`` (``run,task,`` then :data:`SIGHTINGS_COLUMNS`),
  written only when set.
- ``region_robots`` (R, S, K, B) or ``None``: with puck sources (embodied level only), the
  *active* robots on each task whose centre lies in each source's region at each sample,
  B = sources + 1 buckets: the sources in the scenario's order (a robot in several regions
  counts in the first), then robots in no source's region. Summed over the buckets it is
  ``robot_fraction`` x ``alive``. In ``timeseries.csv`` one column per bucket
  (:func:`region_columns`: ``robots_in_<source name>``, then ``robots_outside_sources``),
  written only when set.

On disk (:meth:`Result.save` / :meth:`Result.load`) a Result is a directory of
``scenario.toml``, ``meta.json``, tidy ``timeseries.csv`` (run, time, task),
``switches.csv``, ``observations.csv`` and ``summary.json``. Numbers are written exactly
(floats as their shortest round-trip repr, integers as digits), so a load gives back equal
arrays of the same kind (int or float); every file is replaced atomically
(:func:`lmms.io.atomic_write`); identical Results give byte-identical files.
"""

from __future__ import annotations

import copy
import csv
import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lmms import metrics
from lmms.io import atomic_write, json_text
from lmms.scenario import Scenario, dumps_toml, loads_toml


@dataclass
class Result:
    """Sampled time series of one batch of runs of one scenario (see module docstring)."""

    scenario: Scenario
    times: np.ndarray
    robot_fraction: np.ndarray
    puck_fraction: np.ndarray
    alive: np.ndarray
    collected: np.ndarray
    window_starts: np.ndarray
    switches: np.ndarray
    observations: np.ndarray
    pucks_seen: np.ndarray
    robots_seen: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    sightings: np.ndarray | None = None
    region_robots: np.ndarray | None = None

    @property
    def runs(self) -> int:
        """Number of runs R."""
        return int(self.robot_fraction.shape[0])

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write this Result to the directory ``path`` (created if missing) and return it.

        Files: ``scenario.toml``, ``meta.json``, ``timeseries.csv`` (header
        ``run,time,task,robot_fraction,puck_fraction,alive,collected``, then with
        ``region_robots`` its :func:`region_columns`; one row per run x sample x task, task
        by name), ``switches.csv`` (``run,window_start,switches``),
        ``observations.csv`` (``run,observations,pucks_seen,robots_seen``) and ``summary.json``
        (:func:`lmms.metrics.summary`). Floats are written as their shortest exact repr and
        integers as integers, so :meth:`load` gives back equal arrays of the same kind. Each
        file is written atomically (temp file in the same directory, then ``os.replace``), and
        identical Results give byte-identical files.
        """
        self._check_shapes()
        out = Path(path)
        out.mkdir(parents=True, exist_ok=True)
        atomic_write(out / "scenario.toml", dumps_toml(self.scenario))
        atomic_write(out / "meta.json", json_text(self.meta))
        atomic_write(out / "timeseries.csv", self._timeseries_csv())
        atomic_write(out / "switches.csv", self._switches_csv())
        atomic_write(out / "observations.csv", self._observations_csv())
        if self.sightings is not None:
            atomic_write(out / "sightings.csv", self._sightings_csv())
        atomic_write(out / "summary.json", json_text(metrics.summary(self)))
        return out

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Result:
        """Read a Result written by :meth:`save` from the directory ``path``.

        Raises ``ValueError`` naming the file when a CSV's header or shape does not match what
        :meth:`save` writes or the task names disagree with ``scenario.toml``.
        """
        d = Path(path)
        toml_path = d / "scenario.toml"
        scenario = loads_toml(toml_path.read_text(encoding="utf-8"), str(toml_path))
        meta = json.loads((d / "meta.json").read_text(encoding="utf-8"))
        names = list(scenario.tasks.names)
        k = len(names)

        obs = _read_csv(d / "observations.csv", OBSERVATIONS_HEADER)
        runs = len(obs[0])
        _check_runs(d / "observations.csv", obs[0], runs, 1)

        ts_path = d / "timeseries.csv"
        regions = region_columns(scenario)
        with_regions = bool(regions) and _header_of(ts_path) != ",".join(TIMESERIES_HEADER)
        ts = _read_csv(ts_path, TIMESERIES_HEADER + (regions if with_regions else ()))
        n = len(ts[0])
        if runs == 0 or n % (runs * k):
            raise ValueError(f"{ts_path}: {n} rows is not runs ({runs}) x samples x tasks ({k})")
        s = n // (runs * k)
        _check_runs(ts_path, ts[0], runs, s * k)
        task_col = np.array(ts[2], dtype=object).reshape(runs, s, k)
        if not (task_col == np.array(names, dtype=object)).all():
            raise ValueError(f"{ts_path}: task column does not repeat {names} (scenario.toml)")
        time_col = _parse(ts[1]).reshape(runs, s, k)
        times = time_col[0, :, 0].copy()
        if not (time_col == times[None, :, None]).all():
            raise ValueError(f"{ts_path}: sample times differ between rows of one sample")
        alive_col = _parse(ts[5]).reshape(runs, s, k)
        alive = alive_col[:, :, 0].copy()

        sw_path = d / "switches.csv"
        sw = _read_csv(sw_path, SWITCHES_HEADER)
        if len(sw[0]) % runs:
            raise ValueError(f"{sw_path}: {len(sw[0])} rows is not a multiple of {runs} runs")
        w = len(sw[0]) // runs
        _check_runs(sw_path, sw[0], runs, w)
        ws = _parse(sw[1]).reshape(runs, w)
        if not (ws == ws[:1]).all():
            raise ValueError(f"{sw_path}: window_start differs between runs")

        return cls(
            scenario=scenario,
            times=times,
            robot_fraction=_parse(ts[3]).reshape(runs, s, k),
            puck_fraction=_parse(ts[4]).reshape(runs, s, k),
            alive=alive,
            collected=_parse(ts[6]).reshape(runs, s, k),
            window_starts=ws[0].copy(),
            switches=_parse(sw[2]).reshape(runs, w),
            observations=_parse(obs[1]),
            pucks_seen=_parse(obs[2]),
            robots_seen=_parse(obs[3]),
            meta=meta,
            sightings=_read_sightings(d / "sightings.csv", names, runs),
            region_robots=(np.stack([_parse(c) for c in ts[len(TIMESERIES_HEADER):]], axis=-1)
                           .reshape(runs, s, k, len(regions)) if with_regions else None),
        )

    def summary(self) -> dict[str, Any]:
        """Headline metrics as plain JSON values (see :func:`lmms.metrics.summary`)."""
        return metrics.summary(self)

    def to_dataframe(self):
        """The time series as a pandas ``DataFrame`` in long format: the table of
        ``timeseries.csv``, the same columns (``run, time, task, robot_fraction,
        puck_fraction, alive, collected``) and rows (one per run x sample x task, in that
        order; ``task`` by name), then with ``region_robots`` one column per region bucket
        (:func:`region_columns`), so it equals ``pd.read_csv(DIR + "/timeseries.csv")`` of the
        saved Result. Needs pandas (``pip install -e ".[xarray]"``, or the ``dev`` extra)."""
        pd = _optional_import("pandas", "Result.to_dataframe")
        r, s, k = np.shape(self.robot_fraction)
        names = np.array([str(x) for x in self.scenario.tasks.names], dtype=object)
        cols = {
            "run": np.repeat(np.arange(r, dtype=np.int64), s * k),
            "time": np.tile(np.repeat(np.asarray(self.times), k), r),
            "task": np.tile(names, r * s),
            "robot_fraction": np.asarray(self.robot_fraction).reshape(-1),
            "puck_fraction": np.asarray(self.puck_fraction).reshape(-1),
            "alive": np.repeat(np.asarray(self.alive).reshape(-1), k),
            "collected": np.asarray(self.collected).reshape(-1),
        }
        if self.region_robots is not None:
            reg = np.asarray(self.region_robots).reshape(r * s * k, -1)
            for j, name in enumerate(region_columns(self.scenario)):
                cols[name] = reg[:, j]
        return pd.DataFrame(cols)

    def to_xarray(self):
        """The time series as an xarray ``Dataset`` with dimensions ``run``, ``time`` (s)
        and ``task`` (coordinates: run indices, sample times, task names):
        ``robot_fraction``, ``puck_fraction`` and ``collected`` (run, time, task), ``alive``
        (run, time), ``switches`` (run, window_start: state changes per switch window), and
        with ``region_robots`` also ``region_robots`` (run, time, task, region: the source
        names, then ``"outside_sources"``). ``attrs`` holds the resolved scenario as TOML
        (``scenario``) and the scalar entries of ``meta``. Needs xarray
        (``pip install -e ".[xarray]"``)."""
        xr = _optional_import("xarray", "Result.to_xarray")
        rtk = ("run", "time", "task")
        attrs: dict[str, Any] = {"scenario": dumps_toml(self.scenario)}
        attrs.update({k: v for k, v in self.meta.items()
                      if isinstance(v, (str, int, float)) and not isinstance(v, bool)})
        data = {
            "robot_fraction": (rtk, np.asarray(self.robot_fraction)),
            "puck_fraction": (rtk, np.asarray(self.puck_fraction)),
            "collected": (rtk, np.asarray(self.collected)),
            "alive": (("run", "time"), np.asarray(self.alive)),
            "switches": (("run", "window_start"), np.asarray(self.switches)),
        }
        coords = {
            "run": np.arange(self.runs),
            "time": np.asarray(self.times),
            "task": [str(x) for x in self.scenario.tasks.names],
            "window_start": np.asarray(self.window_starts),
        }
        if self.region_robots is not None:
            data["region_robots"] = (rtk + ("region",), np.asarray(self.region_robots))
            coords["region"] = [src.name for src in self.scenario.pucks.sources] + [
                "outside_sources"]
        return xr.Dataset(data, coords=coords, attrs=attrs)

    # -- internals -------------------------------------------------------------------------

    def _check_shapes(self) -> None:
        """Fail with a clear message if the arrays disagree with each other on R, S, K, W."""
        r, s, k = np.shape(self.robot_fraction)
        w = np.shape(self.window_starts)[0]
        expected = {
            "times": (s,),
            "puck_fraction": (r, s, k),
            "alive": (r, s),
            "collected": (r, s, k),
            "window_starts": (w,),
            "switches": (r, w),
            "observations": (r,),
            "pucks_seen": (r,),
            "robots_seen": (r,),
        }
        if self.sightings is not None:
            expected["sightings"] = (r, k, len(SIGHTINGS_COLUMNS))
        if self.region_robots is not None:
            expected["region_robots"] = (r, s, k, len(region_columns(self.scenario)))
        for name, shape in expected.items():
            got = tuple(np.shape(getattr(self, name)))
            if got != shape:
                raise ValueError(f"Result.{name} has shape {got}, expected {shape}")
        if k != self.scenario.n_tasks:
            raise ValueError(
                f"Result.robot_fraction has {k} tasks, scenario.tasks.names has "
                f"{self.scenario.n_tasks}"
            )

    def _timeseries_csv(self) -> str:
        r, s, k = np.shape(self.robot_fraction)
        n = r * s * k
        run_col = _repeat_tokens([str(i) for i in range(r)], s * k, 1)
        time_col = _repeat_tokens(_tokens(np.asarray(self.times)), k, r)
        task_col = [_csv_field(str(x)) for x in self.scenario.tasks.names] * (r * s)
        alive_col = _repeat_tokens(_tokens(np.asarray(self.alive)), k, 1)
        cols = [
            run_col,
            time_col,
            task_col,
            _tokens(np.asarray(self.robot_fraction)),
            _tokens(np.asarray(self.puck_fraction)),
            alive_col,
            _tokens(np.asarray(self.collected)),
        ]
        header = TIMESERIES_HEADER
        if self.region_robots is not None:
            reg = np.asarray(self.region_robots).reshape(n, -1)
            cols += [_tokens(reg[:, j]) for j in range(reg.shape[1])]
            header += region_columns(self.scenario)
        assert all(len(c) == n for c in cols)
        return _csv_text(header, cols)

    def _switches_csv(self) -> str:
        r, w = np.shape(self.switches)
        cols = [
            _repeat_tokens([str(i) for i in range(r)], w, 1),
            _tokens(np.asarray(self.window_starts)) * r,
            _tokens(np.asarray(self.switches)),
        ]
        return _csv_text(SWITCHES_HEADER, cols)

    def _observations_csv(self) -> str:
        cols = [
            [str(i) for i in range(self.runs)],
            _tokens(np.asarray(self.observations)),
            _tokens(np.asarray(self.pucks_seen)),
            _tokens(np.asarray(self.robots_seen)),
        ]
        return _csv_text(OBSERVATIONS_HEADER, cols)

    def _sightings_csv(self) -> str:
        a = np.asarray(self.sightings)
        r, k, c = a.shape
        names = list(self.scenario.tasks.names)
        cols = [[str(i) for i in range(r) for _ in range(k)], names * r]
        cols += [_tokens(a[:, :, j]) for j in range(c)]
        return _csv_text(("run", "task") + SIGHTINGS_COLUMNS, cols)


TIMESERIES_HEADER = (
    "run",
    "time",
    "task",
    "robot_fraction",
    "puck_fraction",
    "alive",
    "collected",
)
SWITCHES_HEADER = ("run", "window_start", "switches")


def region_columns(scenario: Scenario) -> tuple[str, ...]:
    """The ``timeseries.csv`` columns of ``Result.region_robots`` for a scenario: one per
    puck source (``robots_in_<name>``), then ``robots_outside_sources``; none without
    sources. Why columns, not rows: every other column keeps its meaning and its row."""
    if not scenario.pucks.sources:
        return ()
    return tuple(f"robots_in_{src.name}" for src in scenario.pucks.sources) + (
        "robots_outside_sources",)


def _header_of(path: Path) -> str:
    """The first line of a text file (its CSV header), without the line break."""
    with open(path, encoding="utf-8", newline="") as f:
        return f.readline().rstrip("\r\n")
OBSERVATIONS_HEADER = ("run", "observations", "pucks_seen", "robots_seen")
#: Columns of ``Result.sightings`` (last axis) and of ``sightings.csv`` after run and task.
SIGHTINGS_COLUMNS = ("observations", "pucks_seen", "own_pucks_seen", "robots_seen",
                     "own_robots_seen") + tuple(
    f"{h}_{w}_{stat}" for h in ("puck", "robot") for w in ("w5", "w10", "w20", "w50", "full")
    for stat in ("n", "own_sum", "own_sum_squares"))


def _read_sightings(path: Path, names: list[str], runs: int) -> np.ndarray | None:
    """``Result.sightings`` from ``sightings.csv`` (None when the file is absent)."""
    if not path.exists():
        return None
    cols = _read_csv(path, ("run", "task") + SIGHTINGS_COLUMNS)
    k = len(names)
    if len(cols[0]) != runs * k or list(cols[1]) != names * runs:
        raise ValueError(f"{path}: expected {runs} runs x the tasks {names}, one row each")
    _check_runs(path, cols[0], runs, k)
    return np.stack([_parse(c) for c in cols[2:]], axis=-1).reshape(runs, k, -1)


def concat(results: list[Result]) -> Result:
    """Join Results of the same scenario along the run axis.

    The scenarios must be equal apart from ``run.runs`` (the new one is the first's with
    ``runs`` set to the total), and ``times`` and ``window_starts`` must be equal. The meta of
    the first Result is kept (copied). Why: batches of runs made separately (e.g. on several
    workers) become one Result for metrics and figures.
    """
    if not results:
        raise ValueError("concat needs at least one Result")
    first = results[0]
    ref = copy.deepcopy(first.scenario)
    ref.run.runs = 0
    for i, res in enumerate(results[1:], start=1):
        other = copy.deepcopy(res.scenario)
        other.run.runs = 0
        if other != ref:
            raise ValueError(f"concat: results[{i}].scenario differs from results[0].scenario")
        if not np.array_equal(res.times, first.times):
            raise ValueError(f"concat: results[{i}].times differ from results[0].times")
        if not np.array_equal(res.window_starts, first.window_starts):
            raise ValueError(
                f"concat: results[{i}].window_starts differ from results[0].window_starts"
            )
    scenario = copy.deepcopy(first.scenario)
    scenario.run.runs = sum(res.runs for res in results)

    def cat(name: str) -> np.ndarray:
        return np.concatenate([np.asarray(getattr(res, name)) for res in results], axis=0)

    return Result(
        scenario=scenario,
        times=np.array(first.times, copy=True),
        robot_fraction=cat("robot_fraction"),
        puck_fraction=cat("puck_fraction"),
        alive=cat("alive"),
        collected=cat("collected"),
        window_starts=np.array(first.window_starts, copy=True),
        switches=cat("switches"),
        observations=cat("observations"),
        pucks_seen=cat("pucks_seen"),
        robots_seen=cat("robots_seen"),
        meta=copy.deepcopy(first.meta),
        sightings=(cat("sightings") if all(res.sightings is not None for res in results)
                   else None),
        region_robots=(cat("region_robots") if all(res.region_robots is not None
                                                    for res in results) else None),
    )


def _tokens(a: np.ndarray) -> list[str]:
    """Flatten (C order) to text: shortest exact repr for floats, plain digits for integers.

    ``repr`` of a Python float always contains '.', 'e', 'inf' or 'nan', so :func:`_parse` can
    tell the kinds apart again; repr is the shortest text that reads back to the same double.
    """
    if a.dtype.kind in "iub":
        return [str(int(x)) for x in a.ravel().tolist()]
    if a.dtype.kind == "f":
        return list(map(repr, a.astype(np.float64, copy=False).ravel().tolist()))
    raise TypeError(f"cannot write an array of dtype {a.dtype} to CSV")


def _repeat_tokens(tokens: list[str], each: int, times: int) -> list[str]:
    """Repeat every token ``each`` times in place, then the whole list ``times`` times."""
    if each == 1:
        inner = tokens
    else:
        inner = [t for t in tokens for _ in range(each)]
    return inner * times


def _parse(tokens: list[str]) -> np.ndarray:
    """Inverse of :func:`_tokens`: int64 if every token is an integer literal, else float64."""
    if "".join(tokens).replace("-", "").replace("+", "").isdigit():
        return np.array(tokens, dtype=np.int64)
    return np.array(tokens, dtype=np.float64)


def _csv_field(text: str) -> str:
    """One CSV field, quoted (RFC 4180) only when it holds a comma, quote or line break."""
    if any(c in text for c in ',"\r\n'):
        return '"' + text.replace('"', '""') + '"'
    return text


def _csv_text(header: tuple[str, ...], cols: list[list[str]]) -> str:
    lines = [",".join(map(_csv_field, header))]
    lines.extend(map(",".join, zip(*cols, strict=True)))
    return "\n".join(lines) + "\n"


def _read_csv(path: Path, header: tuple[str, ...]) -> list[list[str]]:
    """Columns of a CSV written by :func:`_csv_text`, after checking its header.

    Files without quotes (the usual case) are split in one go, several times faster than
    :mod:`csv` on 10^5 rows; quoted fields (task names with commas) go through ``csv``.
    """
    text = path.read_bytes().decode("utf-8")  # no newline translation: "\r" in a name stays
    width = len(header)
    if '"' in text:
        rows = list(csv.reader(io.StringIO(text, newline="")))
        if not rows or tuple(rows[0]) != header:
            got = ",".join(rows[0]) if rows else ""
            raise ValueError(f"{path}: header is {got!r}, expected {','.join(header)!r}")
        for i, row in enumerate(rows[1:], start=2):
            if len(row) != width:
                raise ValueError(f"{path}: line {i} has {len(row)} fields, expected {width}")
        return [list(c) for c in zip(*rows[1:], strict=True)] or [[] for _ in header]
    text = text.replace("\r\n", "\n")
    first, _, body = text.partition("\n")
    if tuple(first.split(",")) != header:
        raise ValueError(f"{path}: header is {first!r}, expected {','.join(header)!r}")
    body = body.removesuffix("\n")
    if not body:
        return [[] for _ in header]
    lines = body.count("\n") + 1
    flat = body.replace("\n", ",").split(",")
    if len(flat) != lines * width:
        raise ValueError(f"{path}: {len(flat)} fields in {lines} rows, expected {width} per row")
    return [flat[j::width] for j in range(width)]


def _check_runs(path: Path, run_col: list[str], runs: int, per_run: int) -> None:
    """The run column must be 0..runs-1, each repeated ``per_run`` times, in order."""
    expected = _repeat_tokens([str(i) for i in range(runs)], per_run, 1)
    if run_col != expected:
        raise ValueError(f"{path}: run column is not 0..{runs - 1} in blocks of {per_run} rows")



def _optional_import(module: str, what: str):
    """Import an optional dependency, or fail with the extra that installs it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(f"{what} needs {module}: pip install -e \".[xarray]\" (or pip install "
                          f"{module})") from err

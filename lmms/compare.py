"""The three levels of model side by side, and the history-length trade-off.

:func:`compare` runs one scenario at all three levels - embodied (Taichi kernels,
:func:`lmms.runner.simulate`), stochastic well-mixed (SimPy, :func:`lmms.models.des.simulate_des`)
and macroscopic (mean-field master equation, :func:`lmms.models.ode.simulate_ode`) - after
calibrating the two well-mixed levels' observation model on a short embodied run
(:mod:`lmms.calibrate`) unless the scenario already has a ``[model]`` table. It writes
``compare.json`` (per level: wall time, switches per robot-hour, steady state and convergence
time per phase; RMS differences of the mean red share between the levels) and
``compare.png``.

:func:`tradeoff` uses the macroscopic model (fast) to draw what the paper describes in words:
short histories adapt fast but switch often, long ones switch rarely but converge slowly and
overshoot. It sweeps the history length, maps overshoot over (history length x ratio of pucks to
robots seen per observation), checks the map against the DES at two points and overlays
embodied points from saved ``lmms reproduce`` results. It writes ``tradeoff.json`` and
``tradeoff.png``.

Definitions (all on the across-run mean of the red robot share; times in seconds):

- RMS difference between two levels: ``sqrt(mean((a(t) - b(t))^2))`` over the sample times
  the two share (all of them for one scenario: ``0, sample_interval, ..., duration``).
- Steady state and convergence time per phase: :func:`lmms.metrics.phase_stats` (last quarter
  of the phase) and :func:`lmms.metrics.phase_convergence` (mean-series version: 200-s
  trailing average within +-0.05 of the steady state for good).
- Overshoot after a change (phases 1, 2, ...): the change moves the steady state from
  ``s_prev`` (previous phase) to ``s`` (this phase), direction ``d = sign(s - s_prev)``. With
  ``m(t)`` the 200-s trailing moving average of the mean series within the phase,
  ``overshoot = max(0, max_t d (m(t) - s))`` (a share of robots) and
  ``overshoot_ratio = overshoot / |s - s_prev|`` (0: no overshoot; 1: it swings as far past the
  new level as the change itself). ``undershoot``: ``max(0, max -d (m(t) - s))`` after the
  overshoot's peak (the ring back). The moving average keeps sampling noise out of the
  maximum for the DES and embodied levels; for the ODE it changes little. A noisy mean
  series still biases the maximum upward (a few hundredths of a share for 20 runs of 20
  robots): the DES check reports a bootstrap interval over runs.
- Switches per robot-hour: :func:`lmms.metrics.switches_per_robot_hour` (whole run).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from lmms import metrics
from lmms.result import Result, _json_text, atomic_write
from lmms.scenario import Scenario, ScenarioError, dumps_toml, validate

#: The three levels, in the order they are run and reported.
LEVELS: tuple[str, ...] = ("embodied", "des", "ode")
#: Pairs whose RMS difference ``compare.json`` reports (key "a-b").
RMS_PAIRS: tuple[tuple[str, str], ...] = (("embodied", "ode"), ("des", "ode"),
                                          ("embodied", "des"))
#: Moving-average window for overshoot, seconds (the convergence metric's window).
OVERSHOOT_WINDOW_S: float = metrics.MEAN_WINDOW_S
#: Default ratios (pucks seen / robots seen per observation) of the overshoot map; the
#: scenario's own ratio is added.
DEFAULT_RATIOS: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0, 8.0)
#: Default largest number of history lengths the ODE sweep evaluates (a longer range is
#: subsampled, log-spaced).
DEFAULT_POINTS: int = 30
#: Largest number of history lengths on the overshoot map's axis (taken from the sweep).
HEATMAP_HISTORIES: int = 9
#: DES runs per check point of the overshoot map.
DEFAULT_DES_RUNS: int = 20
#: An overshoot ratio above this counts as "overshoots" when classifying map cells.
OVERSHOOT_THRESHOLD: float = 0.1


def _say(fn: Callable[[str], None] | None, msg: str) -> None:
    if fn is not None:
        fn(msg)


def _finite(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def _red_mean(res: Result) -> np.ndarray:
    return np.asarray(res.robot_fraction, dtype=np.float64)[:, :, 0].mean(axis=0)


def _check_models(sc: Scenario) -> None:
    """Fail (ScenarioError) unless the well-mixed models can run ``sc``."""
    from lmms.models.common import check_two_tasks

    try:
        check_two_tasks(sc)
    except ValueError as err:
        raise ScenarioError(str(err)) from None


# --------------------------------------------------------------------------------------------
# Transient metrics shared by compare and tradeoff
# --------------------------------------------------------------------------------------------


def _overshoot_from_series(times: np.ndarray, series: np.ndarray, sc: Scenario,
                           steady: list[float]) -> list[dict[str, Any]]:
    """Overshoot per change phase (module docstring) of one mean series."""
    out = []
    ph = metrics.phases(sc)
    for i in range(1, len(ph)):
        start, end, _ = ph[i]
        s, s_prev = steady[i], steady[i - 1]
        row: dict[str, Any] = {"phase": i, "start": float(start), "end": float(end),
                               "overshoot": None, "overshoot_ratio": None, "undershoot": None,
                               "undershoot_ratio": None, "peak_time": None}
        if not (math.isfinite(s) and math.isfinite(s_prev)):
            out.append(row)
            continue
        t, ma = metrics.trailing_moving_average(times, series, start, end, OVERSHOOT_WINDOW_S)
        if t.size == 0:
            out.append(row)
            continue
        step = s - s_prev
        d = 1.0 if step >= 0 else -1.0
        excess = d * (ma - s)
        k = int(np.argmax(excess))
        over = max(0.0, float(excess[k]))
        under = max(0.0, float(np.max(-excess[k:])))
        row.update(overshoot=over, undershoot=under, peak_time=float(t[k] - start))
        if abs(step) >= 0.02:
            row.update(overshoot_ratio=over / abs(step), undershoot_ratio=under / abs(step))
        out.append(row)
    return out


def transient_metrics(res: Result) -> dict[str, Any]:
    """Steady states, convergence times, overshoot and switching rate of one Result.

    ``{"history", "runs", "switches_per_robot_hour", "steady_state": [per phase],
    "convergence_time": [per phase, None = never], "changes": [per change phase: overshoot,
    overshoot_ratio, undershoot, undershoot_ratio, peak_time, convergence_time],
    "overshoot_ratio": mean over the changes (None if none measurable)}``.
    """
    red = res.scenario.tasks.names[0]
    stats = metrics.phase_stats(res)
    conv = metrics.phase_convergence(res)
    steady = [float(s["robot_fraction_mean"][red]) for s in stats]
    changes = _overshoot_from_series(np.asarray(res.times, dtype=np.float64), _red_mean(res),
                                     res.scenario, steady)
    for row in changes:
        row["convergence_time"] = conv[row["phase"]]["convergence_time"]
    ratios = [c["overshoot_ratio"] for c in changes if c["overshoot_ratio"] is not None]
    return {
        "history": int(res.scenario.controller.puck_history),
        "runs": int(res.runs),
        "switches_per_robot_hour": _finite(metrics.switches_per_robot_hour(res)),
        "steady_state": [_finite(x) for x in steady],
        "convergence_time": [c["convergence_time"] for c in conv],
        "changes": changes,
        "overshoot_ratio": float(np.mean(ratios)) if ratios else None,
    }


# --------------------------------------------------------------------------------------------
# compare
# --------------------------------------------------------------------------------------------


@dataclass
class CompareReport:
    """What :func:`compare` returns: the (calibrated) scenario, one Result per level, the
    content of ``compare.json`` and the files written."""

    out: Path
    scenario: Scenario
    results: dict[str, Result]
    data: dict[str, Any]
    files: list[Path] = field(default_factory=list)


def rms_difference(a: Result, b: Result) -> float:
    """RMS difference of the across-run mean red share of two Results, over the sample times
    they share (seconds, matched to 1e-6 s). NaN when they share none."""
    ta = np.round(np.asarray(a.times, dtype=np.float64), 6)
    tb = np.round(np.asarray(b.times, dtype=np.float64), 6)
    _, ia, ib = np.intersect1d(ta, tb, assume_unique=True, return_indices=True)
    if ia.size == 0:
        return float("nan")
    d = _red_mean(a)[ia] - _red_mean(b)[ib]
    return float(np.sqrt(np.mean(d * d)))


def level_summary(res: Result) -> dict[str, Any]:
    """One level's entry of ``compare.json``."""
    red = res.scenario.tasks.names[0]
    stats = metrics.phase_stats(res)
    conv = metrics.phase_convergence(res)
    out = {
        "wall_seconds": float(res.meta.get("wall_seconds", float("nan"))),
        "runs": int(res.runs),
        "switches_per_robot_hour": _finite(metrics.switches_per_robot_hour(res)),
        "steady_state": [_finite(s["robot_fraction_mean"][red]) for s in stats],
        "steady_state_std": [_finite(s["robot_fraction_std"][red]) for s in stats],
        "convergence_time": [c["convergence_time"] for c in conv],
        "objects_per_observation": metrics.objects_per_observation(res),
    }
    if "observation_model" in res.meta:
        out["observation_model"] = res.meta["observation_model"]
    if "method" in res.meta:
        out["method"] = res.meta["method"]
    return out


def compare(sc: Scenario, *, runs: int | None = None, seed: int | None = None,
            out: str | os.PathLike[str] = "lmms-results/compare",
            calibration_runs: int | None = None, calibration_duration: float | None = None,
            threads: int | None = None, progress: bool | None = None,
            say: Callable[[str], None] | None = None) -> CompareReport:
    """Run ``sc`` at the three levels and write ``compare.json`` and ``compare.png`` to ``out``.

    ``runs`` and ``seed`` (default: the scenario's) apply to the embodied and DES levels (the
    ODE is one deterministic "run"). Unless ``sc`` has a ``[model]`` table, the observation
    model is first calibrated (:func:`lmms.calibrate.run_calibration`, ``calibration_runs`` x
    ``calibration_duration`` s, defaults 4 x 2000 s) with seed ``seed + 1`` so that the
    calibration runs are not the comparison's first runs. Also written: ``scenario.toml`` (the
    scenario compared, with its ``[model]`` table) and one result directory per level
    (``embodied/``, ``des/``, ``ode/``). ``say``: a callable for progress messages.
    Bad input raises :class:`ScenarioError` before any simulation.
    """
    from lmms import calibrate as cal_
    from lmms.models.des import simulate_des
    from lmms.models.ode import simulate_ode
    from lmms.runner import simulate

    t0 = time.perf_counter()
    sc = sc.copy()
    if runs is not None:
        sc.run.runs = runs
    if seed is not None:
        sc.run.seed = seed
    if threads is not None:
        sc.run.threads = threads
    validate(sc)
    _check_models(sc)
    c_runs = cal_.DEFAULT_RUNS if calibration_runs is None else calibration_runs
    c_dur = cal_.DEFAULT_DURATION if calibration_duration is None else calibration_duration
    c_seed = (sc.run.seed + 1) % 2**32
    calibration: dict[str, Any] | None = None
    if sc.model.is_empty():
        cal_.calibration_scenario(sc, c_runs, c_dur, c_seed)  # check before simulating
        _say(say, f"calibrating: {c_runs} embodied runs x {c_dur:g} s ...")
        cal = cal_.run_calibration(sc, c_runs, c_dur, c_seed, progress=progress)
        sc = cal.scenario
        calibration = {"calibrated": True, **cal.as_dict()}
        m = cal.model
        _say(say, f"calibrated in {cal.wall_seconds:.1f} s: one observation every "
             f"{m.interval_mean:.2f} s, {m.pucks_mean:.2f} pucks and {m.robots_mean:.2f} "
             "robots seen per observation")
    else:
        calibration = {"calibrated": False, "model": {
            k: getattr(sc.model, k) for k in ("interval_mean", "interval_cv", "pucks_mean",
                                              "robots_mean")}}
    n, dur = sc.run.runs, sc.run.duration
    results: dict[str, Result] = {}
    _say(say, f"embodied: {n} runs x {dur:g} s ...")
    results["embodied"] = simulate(sc, progress=progress)
    _say(say, f"embodied: {results['embodied'].meta['wall_seconds']:.1f} s; DES: {n} runs ...")
    results["des"] = simulate_des(sc)
    _say(say, f"DES: {results['des'].meta['wall_seconds']:.1f} s; ODE ...")
    results["ode"] = simulate_ode(sc)
    _say(say, f"ODE: {results['ode'].meta['wall_seconds']:.2f} s")

    levels = {name: level_summary(res) for name, res in results.items()}
    rms = {f"{a}-{b}": _finite(rms_difference(results[a], results[b])) for a, b in RMS_PAIRS}
    rates = [levels[k]["switches_per_robot_hour"] for k in LEVELS]
    ratio = (max(rates) / min(rates) if all(r is not None and r > 0 for r in rates)
             else None)
    data = {
        "scenario": {
            "robots": sc.robots.count, "pucks": sc.pucks.count, "arena_area": sc.arena.area,
            "puck_history": sc.controller.puck_history,
            "robot_history": sc.controller.robot_history,
            "duration": sc.run.duration, "runs": sc.run.runs, "seed": sc.run.seed,
            "phases": [{"start": s, "end": e, "target_red": tg[0]}
                       for s, e, tg in metrics.phases(sc)],
        },
        "calibration": calibration,
        "levels": levels,
        "rms": rms,
        "switch_rate_max_over_min": ratio,
        "wall_seconds": None,
    }
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = [atomic_write(out / "scenario.toml", dumps_toml(sc))]
    for name, res in results.items():
        files.append(res.save(out / name))
    files.append(plot_compare(results, out / "compare.png", rms))
    data["wall_seconds"] = time.perf_counter() - t0
    files.append(atomic_write(out / "compare.json", _json_text(metrics._jsonable(data))))
    return CompareReport(out=out, scenario=sc, results=results, data=data, files=files)


_COLOURS = {"embodied": "tab:blue", "des": "tab:orange", "ode": "tab:green"}
_LABELS = {"embodied": "embodied", "des": "stochastic (DES)", "ode": "macroscopic (ODE)"}


def plot_compare(results: dict[str, Result], path: str | os.PathLike[str],
                 rms: dict[str, float | None] | None = None) -> Path:
    """``compare.png``: top, the red puck share and each level's mean red robot share with a
    +-1 std band across runs (where a level has several runs); bottom, each level's mean
    switches per ``switch_window``."""
    from lmms.plots import _new_figure, _save_png

    fig = _new_figure(9.0, 7.0)
    ax, ax2 = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    first = next(iter(results.values()))
    red = first.scenario.tasks.names[0]
    t = np.asarray(first.times, dtype=np.float64)
    ax.plot(t, np.asarray(first.puck_fraction)[:, :, 0].mean(axis=0), color="tab:red",
            linestyle="--", linewidth=1.5, label=f"{red} pucks")
    for name, res in results.items():
        tt = np.asarray(res.times, dtype=np.float64)
        rf = np.asarray(res.robot_fraction, dtype=np.float64)[:, :, 0]
        mean, std = metrics.mean_std(rf)
        c = _COLOURS.get(name)
        lab = f"{_LABELS.get(name, name)}"
        if res.runs > 1:
            ax.fill_between(tt, mean - std, mean + std, color=c, alpha=0.15, linewidth=0)
            lab += f" (mean ± 1 std, {res.runs} runs)"
        ax.plot(tt, mean, color=c, linewidth=1.0, label=lab)
        w = float(res.scenario.run.switch_window)
        x = np.asarray(res.window_starts, dtype=np.float64) + w
        sw, _ = metrics.mean_std(np.asarray(res.switches, dtype=np.float64))
        ax2.plot(x, sw, color=c, linewidth=0.7, alpha=0.8, label=_LABELS.get(name, name))
    sc = first.scenario
    title = (f"{sc.robots.count} robots, H = {sc.controller.puck_history}")
    if rms:
        title += "; RMS " + ", ".join(f"{k} {v:.3f}" for k, v in rms.items() if v is not None)
    ax.set_title(title, fontsize="medium")
    ax.set_ylim(0.0, 1.0)
    ax.set_ylabel(f"Fraction {red}")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize="small")
    ax2.set_ylabel(f"State changes per {sc.run.switch_window:g} s")
    ax2.set_xlabel("Simulation Time (seconds)")
    ax2.set_ylim(bottom=0.0)
    ax2.grid(True, alpha=0.3)
    fig.tight_layout()
    return _save_png(fig, path)


# --------------------------------------------------------------------------------------------
# tradeoff
# --------------------------------------------------------------------------------------------


def parse_history_spec(text: str) -> list[int]:
    """History lengths from ``A:B`` (every integer from A to B), ``A:B:STEP`` or a comma list
    ``H,H,...``; sorted, distinct, each >= 1. Raises :class:`ScenarioError` naming the bad
    part."""
    s = str(text).strip()
    bad = (f"--histories must be A:B, A:B:STEP or a comma list of integers >= 1 "
           f"(e.g. 1:200 or 10,30,100), got {text!r}")
    try:
        if ":" in s:
            parts = [int(p) for p in s.split(":")]
            if len(parts) not in (2, 3):
                raise ScenarioError(bad)
            a, b = parts[0], parts[1]
            step = parts[2] if len(parts) == 3 else 1
            if step < 1 or b < a:
                raise ScenarioError(f"--histories {text!r}: need A <= B and STEP >= 1")
            hs = list(range(a, b + 1, step))
        else:
            hs = [int(p) for p in s.split(",")]
    except ValueError:
        raise ScenarioError(bad) from None
    if not hs:
        raise ScenarioError(bad)
    if min(hs) < 1:
        raise ScenarioError(f"--histories {text!r}: history lengths must be >= 1 "
                            "(controller.puck_history, controller.robot_history)")
    return sorted(set(hs))


def subsample_histories(hs: Sequence[int], points: int) -> list[int]:
    """At most ``points`` of ``hs`` (sorted), roughly log-spaced, always with both ends.
    Why: the ODE's cost grows with H (~3 s per 30 000-s run at H = 200 on 2 cores), so a
    1:200 sweep evaluates a log grid, dense at small H where the metrics change fastest."""
    hs = sorted(set(int(h) for h in hs))
    if points < 2:
        raise ScenarioError(f"--points must be >= 2, got {points}")
    if len(hs) <= points:
        return hs
    arr = np.asarray(hs, dtype=np.float64)
    chosen: set[int] = set()
    n = points
    while len(chosen) < points and n <= 4 * points:
        targets = np.geomspace(arr[0], arr[-1], n)
        idx = np.abs(np.log(arr[None, :]) - np.log(targets[:, None])).argmin(axis=1)
        chosen = {hs[i] for i in idx}
        n += 1
    return sorted(chosen)[:points] if len(chosen) > points else sorted(chosen)


def _with_history(sc: Scenario, h: int) -> Scenario:
    s = sc.copy()
    s.controller.puck_history = int(h)
    s.controller.robot_history = int(h)
    return s


def _ode_point(sc: Scenario, h: int, pucks_mean: float, robots_mean: float) -> dict[str, Any]:
    """ODE transient metrics at history ``h`` with the given sightings per observation (a
    top-level function, so that worker processes can run it)."""
    from lmms.models.common import ObservationModel
    from lmms.models.ode import simulate_ode

    s = _with_history(sc, h)
    om = ObservationModel.from_scenario(s).with_overrides(pucks=pucks_mean, robots=robots_mean)
    t0 = time.perf_counter()
    res = simulate_ode(s, obs_model=om)
    m = transient_metrics(res)
    m["wall_seconds"] = time.perf_counter() - t0
    return m


def _des_point(sc: Scenario, h: int, pucks_mean: float, robots_mean: float, runs: int,
               seed: int, boot: int = 200) -> dict[str, Any]:
    """DES transient metrics at one point, with a bootstrap (over runs) of the overshoot
    ratio: 2.5/16/84/97.5 % percentiles."""
    from lmms.models.common import ObservationModel
    from lmms.models.des import simulate_des

    s = _with_history(sc, h)
    om = ObservationModel.from_scenario(s).with_overrides(pucks=pucks_mean, robots=robots_mean)
    t0 = time.perf_counter()
    res = simulate_des(s, runs=runs, seed=seed, obs_model=om)
    wall = time.perf_counter() - t0
    m = transient_metrics(res)
    m["wall_seconds"] = wall
    rng = np.random.default_rng([seed, 0x626F6F74])
    rf = np.asarray(res.robot_fraction)
    vals = []
    if runs > 1:
        for _ in range(boot):
            idx = rng.integers(0, runs, runs)
            series = rf[idx, :, 0].mean(axis=0)
            steady = []
            for start, end, _ in metrics.phases(s):
                mask = metrics.last_quarter_mask(res.times, start, end)
                steady.append(float(series[mask].mean()) if mask.any() else float("nan"))
            ch = _overshoot_from_series(np.asarray(res.times), series, s, steady)
            r = [c["overshoot_ratio"] for c in ch if c["overshoot_ratio"] is not None]
            if r:
                vals.append(float(np.mean(r)))
    if vals:
        m["overshoot_ratio_percentiles"] = {
            p: float(np.percentile(vals, float(p))) for p in ("2.5", "16", "84", "97.5")}
    else:
        m["overshoot_ratio_percentiles"] = None
    return m


@dataclass
class TradeoffReport:
    """What :func:`tradeoff` returns: the content of ``tradeoff.json`` and the files."""

    out: Path
    data: dict[str, Any]
    files: list[Path] = field(default_factory=list)


def _run_tasks(fn, tasks: list[tuple], workers: int) -> list[Any]:
    """``[fn(*t) for t in tasks]``, in ``workers`` spawned processes when > 1 (each task is
    ``(scenario, history, ...)``)."""
    if workers <= 1 or len(tasks) < 2:
        return [fn(*t) for t in tasks]
    # Longest first (the cost grows with the history length, task[1]): a short tail.
    order = sorted(range(len(tasks)), key=lambda i: -float(tasks[i][1]))
    with ProcessPoolExecutor(max_workers=min(workers, len(tasks)),
                             mp_context=get_context("spawn")) as pool:
        futs = {i: pool.submit(fn, *tasks[i]) for i in order}
        return [futs[i].result() for i in range(len(tasks))]


def load_embodied(path: str | os.PathLike[str]) -> list[Result]:
    """The result directories of a saved ``lmms reproduce`` output (``DIR/H*/``) or of one
    result directory, loaded (:func:`lmms.experiments.find_result_dirs`)."""
    from lmms.experiments import find_result_dirs

    out = []
    for d in find_result_dirs([path]):
        try:
            out.append(Result.load(d))
        except (ValueError, KeyError, OSError) as err:
            raise ScenarioError(f"{d}: cannot load result: {err}") from None
    return out


def _same_schedule(a: Scenario, b: Scenario) -> bool:
    return (a.run.duration == b.run.duration and a.schedule == b.schedule
            and a.tasks.initial_puck_fractions == b.tasks.initial_puck_fractions
            and a.robots.count == b.robots.count)


def tradeoff(sc: Scenario | None, histories: Sequence[int], *,
             out: str | os.PathLike[str] = "lmms-results/tradeoff",
             points: int = DEFAULT_POINTS, ratios: Sequence[float] = DEFAULT_RATIOS,
             reproduce: str | os.PathLike[str] | None = None,
             des_runs: int = DEFAULT_DES_RUNS, seed: int | None = None,
             workers: int | None = None,
             say: Callable[[str], None] | None = None) -> TradeoffReport:
    """The history-length trade-off from the ODE, with DES checks and embodied overlays.

    ``sc``: the base scenario (its histories are replaced; default: the scenario of the first
    ``reproduce`` result, else the paper preset). Its observation model is its ``[model]``
    table where set, else the geometry (run ``lmms calibrate`` first for measured rates).
    ``histories``: the lengths to sweep (puck = robot history), subsampled to at most
    ``points`` log-spaced values. ``ratios``: pucks / robots seen per observation for the
    overshoot map, at the scenario's total sightings per observation (the scenario's own
    ratio is added). ``reproduce``: a saved ``lmms reproduce`` output whose ``H*/`` results
    are overlaid. ``des_runs``, ``seed``: the DES check (two map points). ``workers``:
    processes for the ODE sweep (default: CPU count). Writes ``tradeoff.json`` and
    ``tradeoff.png`` to ``out``.
    """
    from lmms.models.common import ObservationModel

    t0 = time.perf_counter()
    notes: list[str] = []
    embodied = load_embodied(reproduce) if reproduce is not None else []
    if sc is None:
        if embodied:
            sc = embodied[0].scenario.copy()
            notes.append(f"base scenario: that of {reproduce} (its [model] table or geometry)")
        else:
            sc = Scenario.paper()
    sc = validate(sc.copy())
    _check_models(sc)
    if len(metrics.phases(sc)) < 2:
        raise ScenarioError("tradeoff needs at least one schedule event inside the run (a "
                            "change of puck shares to adapt to); schedule.events is empty")
    if sc.robots.count < 2:
        raise ScenarioError(f"robots.count = {sc.robots.count}: tradeoff needs >= 2 robots "
                            "(a robot history to fill)")
    if isinstance(des_runs, bool) or not isinstance(des_runs, int) or des_runs < 1:
        raise ScenarioError(f"--des-runs must be an integer >= 1, got {des_runs!r}")
    ratios = [float(r) for r in ratios]
    if not ratios or any(not (math.isfinite(r) and r > 0) for r in ratios):
        raise ScenarioError(f"--ratios must be positive numbers, got {list(ratios)!r}")
    seed = int(sc.run.seed if seed is None else seed)
    hs_all = sorted(set(int(h) for h in histories))
    if not hs_all or hs_all[0] < 1:
        raise ScenarioError(f"history lengths must be integers >= 1, got {list(histories)!r}")
    hs = subsample_histories(hs_all, points)
    if len(hs) < len(hs_all):
        notes.append(f"ODE sweep subsampled: {len(hs)} of the {len(hs_all)} history lengths "
                     f"{hs_all[0]}..{hs_all[-1]}, log-spaced (its cost grows with H)")
    for res in embodied:
        if not _same_schedule(res.scenario, sc):
            notes.append(f"embodied H={res.scenario.controller.puck_history}: its scenario "
                         "(robots, duration or schedule) differs from the sweep's")
    om = ObservationModel.from_scenario(sc)
    mu_p, mu_r = om.pucks_mean, om.robots_mean
    if not (mu_p > 0 and mu_r > 0):
        raise ScenarioError("tradeoff needs pucks and robots seen per observation > 0 "
                            f"(model.pucks_mean = {mu_p!r}, model.robots_mean = {mu_r!r})")
    total = mu_p + mu_r
    base_ratio = mu_p / mu_r
    all_ratios = sorted(set(ratios) | {base_ratio})
    heat_h = subsample_histories(hs, HEATMAP_HISTORIES)
    workers = int(workers if workers is not None else min(os.cpu_count() or 1, 8))

    # one ODE task per distinct (H, pucks, robots); the sweep is the map's base-ratio row
    def mus(r: float) -> tuple[float, float]:
        return (mu_p, mu_r) if r == base_ratio else (total * r / (1 + r), total / (1 + r))

    keys: list[tuple[int, float, float]] = [(h, mu_p, mu_r) for h in hs]
    for r in all_ratios:
        for h in heat_h:
            k = (h, *mus(r))
            if k not in keys:
                keys.append(k)
    _say(say, f"ODE: {len(keys)} points ({len(hs)} history lengths, map {len(heat_h)} x "
         f"{len(all_ratios)}) on {min(workers, len(keys))} worker(s) ...")
    t_ode = time.perf_counter()
    vals = _run_tasks(_ode_point, [(sc, *k) for k in keys], workers)
    ode_wall = time.perf_counter() - t_ode
    table = dict(zip(keys, vals, strict=True))
    sweep = [table[(h, mu_p, mu_r)] for h in hs]
    heat = [[table[(h, *mus(r))]["overshoot_ratio"] for h in heat_h] for r in all_ratios]

    # DES check: near H = 10 at the scenario's ratio, and the strongest predicted overshoot
    h_a = min(heat_h, key=lambda h: abs(math.log(h / 10.0)))
    cand = [(v if v is not None else -1.0, h, r) for r, row in zip(all_ratios, heat, strict=True)
            for h, v in zip(heat_h, row, strict=True) if h <= 100 and (h, r) != (h_a, base_ratio)]
    checks_at = [(h_a, base_ratio)]
    if cand:
        _, h_b, r_b = max(cand)
        checks_at.append((h_b, r_b))
    _say(say, f"DES check at {len(checks_at)} points x {des_runs} runs ...")
    des_vals = _run_tasks(_des_point, [(sc, h, *mus(r), des_runs, seed) for h, r in checks_at],
                          workers if len(checks_at) > 1 else 1)
    checks = []
    for (h, r), dv in zip(checks_at, des_vals, strict=True):
        ov = table[(h, *mus(r))]
        pred = ov["overshoot_ratio"]
        pct = dv.get("overshoot_ratio_percentiles")
        meas = dv["overshoot_ratio"]
        within = (None if pred is None or pct is None
                  else bool(pct["2.5"] <= pred <= pct["97.5"]))
        cls_ode = None if pred is None else pred > OVERSHOOT_THRESHOLD
        cls_des = None if meas is None else meas > OVERSHOOT_THRESHOLD
        checks.append({
            "history": h, "ratio": r, "pucks_mean": mus(r)[0], "robots_mean": mus(r)[1],
            "des_runs": des_runs,
            "ode": _brief(ov), "des": _brief(dv),
            "des_overshoot_ratio_percentiles": pct,
            "ode_within_des_95": within,
            "same_class": None if cls_ode is None or cls_des is None else cls_ode == cls_des,
        })

    emb = [dict(_brief(transient_metrics(res)), source=str(res.meta.get("level", "embodied")))
           for res in sorted(embodied, key=lambda r: r.scenario.controller.puck_history)]
    data = {
        "scenario": {
            "robots": sc.robots.count, "pucks": sc.pucks.count, "arena_area": sc.arena.area,
            "duration": sc.run.duration,
            "phases": [{"start": s, "end": e, "target_red": tg[0]}
                       for s, e, tg in metrics.phases(sc)],
        },
        "observation_model": om.as_dict(),
        "histories_requested": [hs_all[0], hs_all[-1], len(hs_all)],
        "histories": hs,
        "subsampled": len(hs) < len(hs_all),
        "ode": [dict(_brief(m), wall_seconds=m["wall_seconds"]) for m in sweep],
        "heatmap": {
            "histories": heat_h, "ratios": all_ratios, "base_ratio": base_ratio,
            "total_sightings": total, "metric": "overshoot_ratio",
            "threshold": OVERSHOOT_THRESHOLD, "overshoot_ratio": heat,
        },
        "des_check": checks,
        "embodied": emb,
        "notes": notes,
        "ode_wall_seconds": ode_wall,
        "wall_seconds": None,
    }
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = [plot_tradeoff(data, out / "tradeoff.png")]
    data["wall_seconds"] = time.perf_counter() - t0
    files.append(atomic_write(out / "tradeoff.json", _json_text(metrics._jsonable(data))))
    return TradeoffReport(out=out, data=data, files=files)


def _brief(m: dict[str, Any]) -> dict[str, Any]:
    """The per-point numbers of ``tradeoff.json``."""
    ch = m["changes"]
    return {
        "history": m["history"],
        "runs": m["runs"],
        "switches_per_robot_hour": m["switches_per_robot_hour"],
        "steady_state": m["steady_state"],
        "convergence_time": [c["convergence_time"] for c in ch],
        "overshoot": [c["overshoot"] for c in ch],
        "overshoot_ratio_per_change": [c["overshoot_ratio"] for c in ch],
        "undershoot_ratio_per_change": [c["undershoot_ratio"] for c in ch],
        "overshoot_ratio": m["overshoot_ratio"],
    }


def plot_tradeoff(data: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """``tradeoff.png``: convergence time, overshoot ratio and switching rate against history
    length (ODE lines, embodied markers), and the ODE's overshoot map over (history length x
    pucks/robots seen per observation) with the DES check points."""
    from lmms.plots import _new_figure, _save_png

    fig = _new_figure(12.0, 9.0)
    (a1, a2), (a3, a4) = fig.subplots(2, 2)
    hs = np.asarray(data["histories"], dtype=np.float64)
    phases = data["scenario"]["phases"]
    markers = ["o", "s", "^", "D", "v"]

    def arr(rows, key, i=None):
        vals = [(r[key][i] if i is not None else r[key]) for r in rows]
        return np.array([np.nan if v is None else v for v in vals], dtype=np.float64)

    emb = data["embodied"]
    eh = np.array([e["history"] for e in emb], dtype=np.float64)
    for i in range(len(phases) - 1):
        ph = phases[i + 1]
        lab = f"change at {ph['start']:g} s -> {ph['target_red']:g}"
        length = ph["end"] - ph["start"]
        y = arr(data["ode"], "convergence_time", i)
        line = a1.plot(hs, np.where(np.isnan(y), length, y), linewidth=1.2,
                       label=f"ODE, {lab}")
        c = line[0].get_color()
        never = np.isnan(y)
        if never.any():
            a1.plot(hs[never], np.full(never.sum(), length), "x", color=c)
        a2.plot(hs, arr(data["ode"], "overshoot_ratio_per_change", i), color=c, linewidth=1.2,
                label=f"ODE, {lab}")
        if emb:
            ye = arr(emb, "convergence_time", i)
            a1.plot(eh, np.where(np.isnan(ye), length, ye), markers[i % 5], color=c,
                    markerfacecolor="none", label=f"embodied, {lab}")
            a2.plot(eh, arr(emb, "overshoot_ratio_per_change", i), markers[i % 5], color=c,
                    markerfacecolor="none", label=f"embodied, {lab}")
    a1.set_ylabel("Convergence time (s); x: never (drawn at the phase length)")
    a2.set_ylabel("Overshoot / size of the change")
    a3.plot(hs, arr(data["ode"], "switches_per_robot_hour"), color="tab:green", linewidth=1.2,
            label="ODE")
    if emb:
        a3.plot(eh, arr(emb, "switches_per_robot_hour"), "o", color="tab:blue",
                markerfacecolor="none", label="embodied")
    for c in data["des_check"]:
        if c["ratio"] == data["heatmap"]["base_ratio"]:
            a3.plot([c["history"]], [c["des"]["switches_per_robot_hour"]], "s",
                    color="tab:orange", label="DES")
    a3.set_ylabel("Switches per robot-hour")
    for ax in (a1, a2, a3):
        ax.set_xscale("log")
        ax.set_xlabel("History length H (puck = robot)")
        ax.grid(True, alpha=0.3, which="both")
        ax.legend(fontsize="x-small")
    a3.set_yscale("log")
    a1.set_ylim(bottom=0.0)
    a2.set_ylim(bottom=0.0)

    hm = data["heatmap"]
    z = np.array([[np.nan if v is None else v for v in row] for row in hm["overshoot_ratio"]],
                 dtype=np.float64)
    hh = np.asarray(hm["histories"], dtype=np.float64)
    rr = np.asarray(hm["ratios"], dtype=np.float64)
    mesh = a4.pcolormesh(np.arange(len(hh) + 1), np.arange(len(rr) + 1), z, cmap="magma",
                         shading="flat", vmin=0.0)
    fig.colorbar(mesh, ax=a4, label="ODE overshoot / size of the change")
    a4.set_xticks(np.arange(len(hh)) + 0.5, [f"{h:g}" for h in hh])
    a4.set_yticks(np.arange(len(rr)) + 0.5,
                  [f"{r:.2g}" + (" (scenario)" if r == hm["base_ratio"] else "") for r in rr])
    a4.set_xlabel("History length H")
    a4.set_ylabel("Pucks / robots seen per observation")
    for c in data["des_check"]:
        x = list(hh).index(c["history"]) + 0.5
        y = list(rr).index(c["ratio"]) + 0.5
        ode_v, des_v = c["ode"]["overshoot_ratio"], c["des"]["overshoot_ratio"]
        txt = (f"ODE {ode_v:.2f}\nDES {des_v:.2f}" if ode_v is not None and des_v is not None
               else "n/a")
        a4.text(x, y, txt, ha="center", va="center", fontsize="x-small", color="tab:cyan",
                fontweight="bold")
    a4.set_title(f"Overshoot map (ODE; {hm['total_sightings']:.2f} sightings per "
                 "observation)", fontsize="small")
    a1.set_title("Convergence after each change", fontsize="small")
    a2.set_title("Overshoot after each change", fontsize="small")
    a3.set_title("Switching rate (whole run)", fontsize="small")
    fig.tight_layout()
    return _save_png(fig, path)

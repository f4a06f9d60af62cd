"""Metrics of a :class:`~lmms.result.Result`: how well and how fast the swarm divides its labour.

Everything here is plain numpy on the arrays of a ``Result`` (axes: run R, sample S, task K);
no plotting, no simulation. Times are in seconds. Functions take any object with a Result's
arrays (:class:`ResultLike`); this module never imports :mod:`lmms.result`, which uses
:func:`summary` for a result directory's ``summary.json``.

Phases
    A scenario's run is cut into phases at every schedule event (of any kind): the boundaries
    are 0, each ``sc.schedule.events[i].time`` and ``sc.run.duration``. A phase's target is the
    *target division* of the puck shares in force (:func:`target_shares`:
    ``T_i = w_i P_i / sum_k w_k P_k`` with ``tasks.weights``, the puck shares themselves for
    equal weights): phase 0's from ``sc.tasks.initial_puck_fractions``, phase i >= 1's from the
    shares in force after event i-1 (``puck_fractions`` events set them, the others keep them).
    A phase's *recovery time* is its convergence time (below): how long the swarm takes to
    settle after the event.

Steady state
    The division of labour a phase settles to is measured over the phase's *last quarter*
    (samples with ``end - (end - start) / 4 <= t <= end``): long enough after the change for the
    transient to be gone in the paper's 10 000-s phases, and long enough to average the noise.

Convergence (the definition used throughout the project)
    For a phase that starts at a change (phase index >= 1; phase 0 is reported too, for
    completeness), ``steady`` is the across-run mean of the red (task 0) robot fraction over the
    last quarter of the phase. ``convergence_time(times, series, start, end, steady, window, tol)``
    is the time from ``start`` until the trailing moving average of ``series`` enters
    ``steady +- tol`` and stays there until the end of the phase; ``None`` if never. The trailing
    moving average at sample time t is the mean of the samples with times in
    ``(t - window, t]`` intersected with ``[start, end]`` (only samples within the phase).
    With K > 2 tasks no single task stands for the division: ``series`` and ``steady`` are
    then per task (shape (S, K) and (K,)) and the moving average must be inside the band for
    *every* task (its largest deviation within ``tol``). With two tasks the shares are
    complementary, so task 0's deviation is the other's and task 0 alone is used.

    - Mean-series version: ``series`` is the across-run mean of the red robot fraction,
      ``window`` = 200 s, ``tol`` = 0.05.
    - Per-run version: each run's own red robot fraction, ``window`` = 500 s, ``tol`` = 0.1,
      with the same across-run ``steady``; the mean and std of the convergence time are taken
      over the runs that converged, and their count is reported.

Standard deviations across runs use ddof = 1 when there are at least two values, else 0.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from lmms.io import jsonable
from lmms.rule import target_division
from lmms.scenario import EVENT_ACTIONS
from lmms.schedule import shares_in_force

if TYPE_CHECKING:
    from lmms.scenario import Scenario


class ResultLike(Protocol):
    """The fields of a :class:`lmms.result.Result` that the metrics read (shapes as there)."""

    scenario: Scenario
    times: np.ndarray
    robot_fraction: np.ndarray
    alive: np.ndarray
    switches: np.ndarray
    observations: np.ndarray
    pucks_seen: np.ndarray
    robots_seen: np.ndarray

#: Mean-series convergence: moving-average window (s) and band half-width (fraction).
MEAN_WINDOW_S = 200.0
MEAN_TOL = 0.05
#: Per-run convergence: moving-average window (s) and band half-width (fraction).
RUN_WINDOW_S = 500.0
RUN_TOL = 0.1

#: Slack added to band comparisons so that a value exactly on the band edge counts as inside
#: despite floating-point rounding in the moving average.
_EPS = 1e-12


def target_shares(sc: Scenario, puck_shares) -> list[float]:
    """The division of labour the rule aims at for ``puck_shares`` under the scenario's task
    weights (:func:`lmms.rule.target_division`; the shares unchanged for equal weights)."""
    return target_division(puck_shares, sc.tasks.task_weights())


def phases(sc: Scenario) -> list[tuple[float, float, list[float]]]:
    """Cut a scenario's run into phases at its schedule events (of any kind).

    Returns ``(start_s, end_s, target_shares)`` per phase, in time order. Boundaries are 0,
    each event time and ``sc.run.duration``; a phase's target is the target division
    (:func:`target_shares`) of the puck shares in force (:func:`lmms.schedule.shares_in_force`:
    the initial fractions, then each ``puck_fractions`` event's; a failure, an addition or a
    new puck count keeps them).
    Phases of zero (or negative) length, from an event at t = 0 or at/after the end of the
    run, are dropped: they hold no samples to measure.
    """
    return [(start, end, target) for start, end, target, _ in _phases(sc)]


def _phases(sc: Scenario) -> list[tuple[float, float, list[float], str]]:
    """:func:`phases` with the TOML name of the event that starts each phase ("start" for
    the first)."""
    duration = float(sc.run.duration)
    events = sorted(sc.schedule.events, key=lambda e: float(e.time))
    bounds = [0.0] + [float(e.time) for e in events] + [duration]
    sc_sorted = sc.copy()
    sc_sorted.schedule.events = events
    targets = [target_shares(sc, p) for p in shares_in_force(sc_sorted)]
    kinds = ["start"] + [EVENT_ACTIONS[type(e)] for e in events]
    out: list[tuple[float, float, list[float], str]] = []
    for i, target in enumerate(targets):
        start, end = bounds[i], min(bounds[i + 1], duration)
        if end > start:
            out.append((start, end, target, kinds[i]))
    return out


def last_quarter_mask(times: np.ndarray, start: float, end: float) -> np.ndarray:
    """Boolean mask of the samples in the last quarter of ``[start, end]`` (seconds).

    Selects ``end - (end - start) / 4 <= t <= end``: where a phase's steady state is measured.
    """
    t = np.asarray(times, dtype=np.float64)
    return (t >= end - (end - start) / 4.0) & (t <= end)


def mean_std(values: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Mean and across-run standard deviation along ``axis``.

    The std uses ddof = 1 when there are at least two values along ``axis`` (an unbiased
    estimate of the spread between runs), else 0 (a single run has no spread).
    """
    a = np.asarray(values, dtype=np.float64)
    n = a.shape[axis]
    if n == 0:
        shape = a.shape[:axis] + a.shape[axis + 1 :]
        return np.full(shape, np.nan), np.full(shape, np.nan)
    return a.mean(axis=axis), a.std(axis=axis, ddof=1 if n > 1 else 0)


def _run_phase_means(result: ResultLike, start: float, end: float) -> np.ndarray:
    """Per-run robot fraction averaged over the phase's last quarter, shape (R, K)."""
    mask = last_quarter_mask(result.times, start, end)
    rf = np.asarray(result.robot_fraction, dtype=np.float64)
    if not mask.any():
        return np.full((rf.shape[0], rf.shape[2]), np.nan)
    return rf[:, mask, :].mean(axis=1)


def phase_stats(result: ResultLike) -> list[dict[str, Any]]:
    """Steady-state division of labour, alive robots and recovery per phase.

    For each phase: ``{"start", "end", "event", "target": {task: share},
    "robot_fraction_mean": {task: x}, "robot_fraction_std": {task: x}, "alive_mean",
    "recovery_time", "recovery_time_mean", "recovery_time_std", "recovered_runs"}``. Each run's
    robot fraction is averaged over the phase's last quarter; the mean and std (ddof = 1 when
    R > 1, else 0) are across runs. Fractions are shares of alive robots; times are seconds.
    ``event``: what started the phase ("start", or the event's TOML action: "puck_fractions",
    "fail", "add", "pucks"). ``alive_mean``: alive robots over the last quarter, mean over
    runs. ``recovery_*``: the phase's convergence times (:func:`phase_convergence`: the
    mean-series time, and the per-run mean, std and count of runs that settled), i.e. how
    long the swarm took to settle again after the event. Why: the paper judges the mechanism
    by how close the settled robot shares come to the puck shares, and how much runs differ;
    a failure study reads how long the swarm takes to recover and how many robots are left.
    """
    names = list(result.scenario.tasks.names)
    alive = np.asarray(result.alive, dtype=np.float64)
    conv = phase_convergence(result)
    out: list[dict[str, Any]] = []
    for (start, end, target, kind), c in zip(_phases(result.scenario), conv, strict=True):
        mean, std = mean_std(_run_phase_means(result, start, end), axis=0)
        mask = last_quarter_mask(result.times, start, end)
        alive_mean = float(alive[:, mask].mean()) if mask.any() and alive.size else math.nan
        out.append(
            {
                "start": float(start),
                "end": float(end),
                "event": kind,
                "target": {n: float(x) for n, x in zip(names, target, strict=True)},
                "robot_fraction_mean": {n: float(mean[k]) for k, n in enumerate(names)},
                "robot_fraction_std": {n: float(std[k]) for k, n in enumerate(names)},
                "alive_mean": alive_mean,
                "recovery_time": c["convergence_time"],
                "recovery_time_mean": c["convergence_time_mean"],
                "recovery_time_std": c["convergence_time_std"],
                "recovered_runs": c["converged_runs"],
            }
        )
    return out


def switches_per_robot_hour(result: ResultLike) -> float:
    """Foraging-state changes per alive robot per hour of simulated time, averaged over runs.

    Per run: total switches / (mean alive robots * duration / 3600). Why: it is the paper's
    Fig. 2 cost of adaptation, normalised so that swarms of different sizes and runs of
    different lengths compare. Runs with no alive robots are left out; NaN if none remain.
    """
    rate = per_robot_hour(result, result.switches)
    return float("nan") if rate is None else rate


def per_robot_hour(result: ResultLike, counts: np.ndarray) -> float | None:
    """Events per alive robot and hour of simulated time, mean over runs: per run r, the sum
    of ``counts[r]`` (any shape after the run axis) / (mean alive robots * duration / 3600).
    Runs with no alive robots are left out; ``None`` if none remain."""
    duration = float(result.scenario.run.duration)
    counts = np.asarray(counts, dtype=np.float64)
    alive = np.asarray(result.alive, dtype=np.float64)
    rates = []
    for r in range(counts.shape[0]):
        robot_hours = (alive[r].mean() if alive[r].size else 0.0) * duration / 3600.0
        if robot_hours > 0:
            rates.append(counts[r].sum() / robot_hours)
    return float(np.mean(rates)) if rates else None


def pucks_per_robot_hour(result: ResultLike) -> dict[str, float | None]:
    """Pucks collected per robot-hour, overall and per task, mean over runs.

    ``"all"``: every puck collected / alive robot-hours (:func:`per_robot_hour`); each task
    name: pucks of that task's type collected / robot-hours spent foraging that task (per
    run: the mean over samples of the robots on it times the duration; runs with none on it
    are left out; None where no run is left). Why: in an arena where a task's pucks lie in
    one room, what a robot on that task achieves (travel, search) is the cost of the
    division of labour that steady states do not show."""
    collected = np.asarray(result.collected, dtype=np.float64)
    out: dict[str, float | None] = {"all": per_robot_hour(result, collected)}
    duration = float(result.scenario.run.duration)
    on_task = (np.asarray(result.robot_fraction, dtype=np.float64)
               * np.asarray(result.alive, dtype=np.float64)[..., None])
    for k, name in enumerate(result.scenario.tasks.names):
        rates = []
        for r in range(collected.shape[0]):
            hours = (on_task[r, :, k].mean() if on_task.shape[1] else 0.0) * duration / 3600.0
            if hours > 0:
                rates.append(collected[r, :, k].sum() / hours)
        out[name] = float(np.mean(rates)) if rates else None
    return out


def mean_time_between_grasps(result: ResultLike) -> dict[str, float | None]:
    """Mean time between two grasps of one robot, seconds, overall and per task: 3 600 /
    :func:`pucks_per_robot_hour` (None where no puck was collected). Why: the foraging
    cycle's length (search, servo, grasp), which walls and patchy sources stretch."""
    return {k: (3600.0 / v if v else None) for k, v in pucks_per_robot_hour(result).items()}


def objects_per_observation(result: ResultLike) -> dict[str, float]:
    """Mean number of pucks and of robots seen per observation, over all runs.

    ``{"pucks": total pucks seen / total observations, "robots": ...}``; 0 for both when no
    observation was made. Why: the paper reports about two objects seen per observation, a check
    that the camera model gives the histories the information the paper's robots had.
    """
    obs = float(np.sum(result.observations))
    if obs <= 0:
        return {"pucks": 0.0, "robots": 0.0}
    return {
        "pucks": float(np.sum(result.pucks_seen)) / obs,
        "robots": float(np.sum(result.robots_seen)) / obs,
    }


def trailing_moving_average(
    times: np.ndarray, series: np.ndarray, start: float, end: float, window: float
) -> tuple[np.ndarray, np.ndarray]:
    """Trailing moving average of ``series`` within the phase ``[start, end]``.

    Returns ``(t, ma)`` for the samples with ``start <= t <= end``; ``ma`` at t is the mean of
    the samples with times in ``(t - window, t]`` and in ``[start, end]`` (seconds; a
    ``series`` of shape (S, K) is averaged column by column). Samples
    before the phase are excluded so that the previous phase's level does not leak in.
    """
    t_all = np.asarray(times, dtype=np.float64)
    x_all = np.asarray(series, dtype=np.float64)
    inside = (t_all >= start) & (t_all <= end)
    t = t_all[inside]
    x = x_all[inside]
    if t.size == 0:
        return t, x
    csum = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0)])
    hi = np.arange(1, t.size + 1)
    lo = np.searchsorted(t, t - window, side="right")
    n = (hi - lo).reshape((-1,) + (1,) * (x.ndim - 1))
    return t, (csum[hi] - csum[lo]) / n


def convergence_time(
    times: np.ndarray,
    series: np.ndarray,
    start: float,
    end: float,
    steady: float | np.ndarray,
    window: float,
    tol: float,
) -> float | None:
    """Seconds from ``start`` until ``series`` settles at ``steady +- tol`` for good.

    The trailing moving average (see :func:`trailing_moving_average`, ``window`` seconds) must
    enter the band ``|ma - steady| <= tol`` and stay in it for every later sample up to ``end``
    (``series`` of shape (S, K) with ``steady`` of shape (K,): in the band for every column);
    the answer is the time of that last entry minus ``start``. ``None`` if the moving average is
    outside the band at the end of the phase (never settles) or the phase has no samples.
    Why: the paper's observation that longer histories converge more slowly after a change.
    """
    steady_arr = None if steady is None else np.asarray(steady, dtype=np.float64)
    if steady_arr is None or not np.all(np.isfinite(steady_arr)):
        return None
    t, ma = trailing_moving_average(times, series, start, end, window)
    if t.size == 0:
        return None
    dev = np.abs(ma - steady_arr)
    if dev.ndim == 2:  # one column per task: the largest deviation decides
        dev = dev.max(axis=1)
    inside = dev <= tol + _EPS
    if not inside[-1]:
        return None
    outside = np.flatnonzero(~inside)
    first = 0 if outside.size == 0 else int(outside[-1]) + 1
    return float(t[first] - start)


def phase_convergence(result: ResultLike) -> list[dict[str, Any]]:
    """Convergence of the division of labour per phase (module docstring definition): of
    the red (task 0) robot fraction with two tasks, of every task's fraction with K > 2.

    Per phase: ``convergence_time`` (mean-series version, seconds or None),
    ``convergence_time_mean`` and ``convergence_time_std`` (per-run version, over the runs that
    converged; None when none did; std ddof = 1 when two or more converged, else 0) and
    ``converged_runs`` (their count). Also ``start`` and ``end`` of the phase, in seconds.
    """
    times = np.asarray(result.times, dtype=np.float64)
    rf = np.asarray(result.robot_fraction, dtype=np.float64)
    # two tasks: task 0 alone (the other's share is its complement); K > 2: every task
    tasks = slice(None) if rf.shape[2] > 2 else 0
    red = rf[:, :, tasks]
    mean_series = red.mean(axis=0) if red.shape[0] else np.full(red.shape[1:], np.nan)
    out: list[dict[str, Any]] = []
    for start, end, _ in phases(result.scenario):
        run_means = _run_phase_means(result, start, end)[:, tasks]
        steady = (run_means.mean(axis=0) if run_means.shape[0]
                  else np.full(run_means.shape[1:], np.nan))
        t_mean = convergence_time(times, mean_series, start, end, steady, MEAN_WINDOW_S, MEAN_TOL)
        per_run = [
            convergence_time(times, red[r], start, end, steady, RUN_WINDOW_S, RUN_TOL)
            for r in range(red.shape[0])
        ]
        done = np.array([x for x in per_run if x is not None], dtype=np.float64)
        if done.size:
            m, s = mean_std(done)
            c_mean, c_std = float(m), float(s)
        else:
            c_mean = c_std = None
        out.append(
            {
                "start": float(start),
                "end": float(end),
                "convergence_time": t_mean,
                "convergence_time_mean": c_mean,
                "convergence_time_std": c_std,
                "converged_runs": int(done.size),
            }
        )
    return out


def summary(result: ResultLike) -> dict[str, Any]:
    """The headline numbers of a Result, as plain JSON-serialisable values.

    ``{"phases": phase_stats(result), "switches_per_robot_hour": x,
    "objects_per_observation": {"pucks": x, "robots": x}, "pucks_per_robot_hour": {"all": x,
    task: x, ...}, "mean_time_between_grasps_s": {"all": x, task: x, ...}}``. Non-finite
    numbers (e.g. a phase with no samples in its last quarter) become None so the output is
    strict JSON.
    """
    return jsonable(
        {
            "phases": phase_stats(result),
            "switches_per_robot_hour": switches_per_robot_hour(result),
            "objects_per_observation": objects_per_observation(result),
            "pucks_per_robot_hour": pucks_per_robot_hour(result),
            "mean_time_between_grasps_s": mean_time_between_grasps(result),
        }
    )

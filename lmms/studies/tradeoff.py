"""The history-length trade-off, from the macroscopic model.

:func:`tradeoff` uses the macroscopic model (fast) to draw what the paper describes in words:
short histories adapt fast but switch often, long ones switch rarely but converge slowly and
overshoot. It sweeps the history length, maps overshoot over (history length x ratio of pucks to
robots seen per observation), checks the map against the DES at two points and overlays
embodied points from saved ``lmms reproduce`` results. It writes ``tradeoff.json`` and
``tradeoff.png``.

Definitions (all on the across-run mean of the red robot share; times in seconds):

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

import contextlib
import math
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lmms import metrics
from lmms.io import atomic_write, finite, json_text, jsonable
from lmms.result import Result
from lmms.scenario import Scenario, ScenarioError, validate
from lmms.studies.common import check_well_mixed, find_result_dirs, mean_red_share, notify
from lmms.studies.sweep import Piece, check_executor, dask_client, run_pieces

if TYPE_CHECKING:
    from lmms.models.common import ObservationModel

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


# --------------------------------------------------------------------------------------------
# Transient metrics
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
    changes = _overshoot_from_series(np.asarray(res.times, dtype=np.float64), mean_red_share(res),
                                     res.scenario, steady)
    for row in changes:
        row["convergence_time"] = conv[row["phase"]]["convergence_time"]
    ratios = [c["overshoot_ratio"] for c in changes if c["overshoot_ratio"] is not None]
    return {
        "history": int(res.scenario.controller.puck_history),
        "runs": int(res.runs),
        "switches_per_robot_hour": finite(metrics.switches_per_robot_hour(res)),
        "steady_state": [finite(x) for x in steady],
        "convergence_time": [c["convergence_time"] for c in conv],
        "changes": changes,
        "overshoot_ratio": float(np.mean(ratios)) if ratios else None,
    }


# --------------------------------------------------------------------------------------------
# Input and the points of the sweep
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
    Why: the ODE's cost grows with H (~70 s per 30 000-s run at H = 200 on 2 cores:
    benchmarks/README.md, "Models"), so a 1:200 sweep evaluates a log grid, dense at small H
    where the metrics change fastest."""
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


def _run_tasks(fn, tasks: list[tuple], workers: int, client: Any = None) -> list[Any]:
    """``[fn(*t) for t in tasks]``, in ``workers`` spawned processes when > 1 (each task is
    ``(scenario, history, ...)``); with a Dask ``client`` (:func:`lmms.studies.sweep.
    dask_client`), as Dask tasks on its cluster instead, longest first, each task one piece
    (:func:`lmms.studies.sweep.run_pieces`). The values are the same either way."""
    if client is not None:
        order = sorted(range(len(tasks)), key=lambda i: -float(tasks[i][1]))
        pieces = [Piece(f"{fn.__name__.strip('_').replace('_', ' ')} H={tasks[i][1]}", fn,
                        tuple(tasks[i]), tag=i) for i in order]
        values, _ = run_pieces(pieces, client=client)
        out: list[Any] = [None] * len(tasks)
        for piece, v in zip(pieces, values, strict=True):
            out[piece.tag] = v
        return out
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
    result directory, loaded (:func:`lmms.studies.common.find_result_dirs`)."""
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


# --------------------------------------------------------------------------------------------
# The study
# --------------------------------------------------------------------------------------------


@dataclass
class _Sweep:
    """The ODE points of a trade-off study: the sweep's history lengths at the scenario's
    sightings per observation (``pucks_mean``, ``robots_mean``), and the overshoot map over
    (``heat_h`` x ``ratios``) at the scenario's total sightings per observation."""

    hs: list[int]
    heat_h: list[int]
    ratios: list[float]
    pucks_mean: float
    robots_mean: float

    @property
    def total(self) -> float:
        return self.pucks_mean + self.robots_mean

    @property
    def base_ratio(self) -> float:
        return self.pucks_mean / self.robots_mean

    def mus(self, r: float) -> tuple[float, float]:
        """Pucks and robots seen per observation at the ratio ``r`` (the scenario's own at
        its own ratio)."""
        if r == self.base_ratio:
            return (self.pucks_mean, self.robots_mean)
        return (self.total * r / (1 + r), self.total / (1 + r))

    def keys(self) -> list[tuple[int, float, float]]:
        """One ODE task per distinct (H, pucks, robots); the sweep is the map's base-ratio
        row."""
        keys = [(h, self.pucks_mean, self.robots_mean) for h in self.hs]
        for r in self.ratios:
            for h in self.heat_h:
                k = (h, *self.mus(r))
                if k not in keys:
                    keys.append(k)
        return keys


def _base_scenario(sc: Scenario | None, embodied: list[Result],
                   reproduce: str | os.PathLike[str] | None, notes: list[str]) -> Scenario:
    """The validated scenario the trade-off sweeps: ``sc``, else that of the first embodied
    result, else the paper preset; it must have a change to adapt to and >= 2 robots."""
    if sc is None:
        if embodied:
            sc = embodied[0].scenario.copy()
            notes.append(f"base scenario: that of {reproduce} (its [model] table or geometry)")
        else:
            sc = Scenario.paper()
    sc = validate(sc.copy())
    check_well_mixed(sc)
    if len(metrics.phases(sc)) < 2:
        raise ScenarioError("tradeoff needs at least one schedule event inside the run (a "
                            "change of puck shares to adapt to); schedule.events is empty")
    if sc.robots.count < 2:
        raise ScenarioError(f"robots.count = {sc.robots.count}: tradeoff needs >= 2 robots "
                            "(a robot history to fill)")
    return sc


def _check_des_runs_and_ratios(des_runs: int, ratios: Sequence[float]) -> list[float]:
    """``ratios`` as floats, after checking them and ``des_runs`` (ScenarioError)."""
    if isinstance(des_runs, bool) or not isinstance(des_runs, int) or des_runs < 1:
        raise ScenarioError(f"--des-runs must be an integer >= 1, got {des_runs!r}")
    ratios = [float(r) for r in ratios]
    if not ratios or any(not (math.isfinite(r) and r > 0) for r in ratios):
        raise ScenarioError(f"--ratios must be positive numbers, got {list(ratios)!r}")
    return ratios


def _sweep_histories(histories: Sequence[int], points: int,
                     notes: list[str]) -> tuple[list[int], list[int]]:
    """The requested history lengths (sorted, distinct) and the at most ``points`` of them
    the ODE sweep evaluates."""
    hs_all = sorted(set(int(h) for h in histories))
    if not hs_all or hs_all[0] < 1:
        raise ScenarioError(f"history lengths must be integers >= 1, got {list(histories)!r}")
    hs = subsample_histories(hs_all, points)
    if len(hs) < len(hs_all):
        notes.append(f"ODE sweep subsampled: {len(hs)} of the {len(hs_all)} history lengths "
                     f"{hs_all[0]}..{hs_all[-1]}, log-spaced (its cost grows with H)")
    return hs_all, hs


def _plan_sweep(om: ObservationModel, hs: list[int], ratios: list[float]) -> _Sweep:
    """The sweep at the observation model ``om``'s sightings and the map over ``ratios`` (the
    scenario's own ratio added) and up to :data:`HEATMAP_HISTORIES` of ``hs``."""
    mu_p, mu_r = om.pucks_mean, om.robots_mean
    if not (mu_p > 0 and mu_r > 0):
        raise ScenarioError("tradeoff needs pucks and robots seen per observation > 0 "
                            f"(model.pucks_mean = {mu_p!r}, model.robots_mean = {mu_r!r})")
    all_ratios = sorted(set(ratios) | {mu_p / mu_r})
    return _Sweep(hs=hs, heat_h=subsample_histories(hs, HEATMAP_HISTORIES), ratios=all_ratios,
                  pucks_mean=mu_p, robots_mean=mu_r)


def _ode_sweep(sc: Scenario, plan: _Sweep, workers: int, say: Callable[[str], None] | None,
               client: Any = None
               ) -> tuple[dict[tuple[int, float, float], dict[str, Any]], float]:
    """The ODE's transient metrics at every point of ``plan`` (:func:`_ode_point`, on
    ``workers`` processes, or on the Dask ``client``'s cluster) by (H, pucks, robots), and
    the sweep's wall time (s)."""
    keys = plan.keys()
    notify(say, f"ODE: {len(keys)} points ({len(plan.hs)} history lengths, map "
           f"{len(plan.heat_h)} x {len(plan.ratios)}) on {min(workers, len(keys))} "
           "worker(s) ...")
    t_ode = time.perf_counter()
    vals = _run_tasks(_ode_point, [(sc, *k) for k in keys], workers, client)
    return dict(zip(keys, vals, strict=True)), time.perf_counter() - t_ode


def _des_check_points(plan: _Sweep, heat: list[list[float | None]]) -> list[tuple[int, float]]:
    """The DES check points (H, ratio): near H = 10 at the scenario's ratio, and the map's
    strongest predicted overshoot at H <= 100."""
    base_ratio = plan.base_ratio
    h_a = min(plan.heat_h, key=lambda h: abs(math.log(h / 10.0)))
    cand = [(v if v is not None else -1.0, h, r)
            for r, row in zip(plan.ratios, heat, strict=True)
            for h, v in zip(plan.heat_h, row, strict=True)
            if h <= 100 and (h, r) != (h_a, base_ratio)]
    checks_at = [(h_a, base_ratio)]
    if cand:
        _, h_b, r_b = max(cand)
        checks_at.append((h_b, r_b))
    return checks_at


def _des_checks(sc: Scenario, plan: _Sweep, table: dict[tuple[int, float, float], Any],
                checks_at: list[tuple[int, float]], des_runs: int, seed: int, workers: int,
                say: Callable[[str], None] | None, client: Any = None
                ) -> list[dict[str, Any]]:
    """Run the DES at ``checks_at`` and compare each with the ODE's prediction there."""
    notify(say, f"DES check at {len(checks_at)} points x {des_runs} runs ...")
    des_vals = _run_tasks(_des_point,
                          [(sc, h, *plan.mus(r), des_runs, seed) for h, r in checks_at],
                          workers if len(checks_at) > 1 else 1, client)
    checks = []
    for (h, r), dv in zip(checks_at, des_vals, strict=True):
        ov = table[(h, *plan.mus(r))]
        pred = ov["overshoot_ratio"]
        pct = dv.get("overshoot_ratio_percentiles")
        meas = dv["overshoot_ratio"]
        within = (None if pred is None or pct is None
                  else bool(pct["2.5"] <= pred <= pct["97.5"]))
        cls_ode = None if pred is None else pred > OVERSHOOT_THRESHOLD
        cls_des = None if meas is None else meas > OVERSHOOT_THRESHOLD
        checks.append({
            "history": h, "ratio": r, "pucks_mean": plan.mus(r)[0],
            "robots_mean": plan.mus(r)[1],
            "des_runs": des_runs,
            "ode": _brief(ov), "des": _brief(dv),
            "des_overshoot_ratio_percentiles": pct,
            "ode_within_des_95": within,
            "same_class": None if cls_ode is None or cls_des is None else cls_ode == cls_des,
        })
    return checks


def tradeoff(sc: Scenario | None, histories: Sequence[int], *,
             out: str | os.PathLike[str] = "lmms-results/tradeoff",
             points: int = DEFAULT_POINTS, ratios: Sequence[float] = DEFAULT_RATIOS,
             reproduce: str | os.PathLike[str] | None = None,
             des_runs: int = DEFAULT_DES_RUNS, seed: int | None = None,
             workers: int | None = None,
             say: Callable[[str], None] | None = None, executor: str = "local",
             scheduler: str | None = None) -> TradeoffReport:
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

    ``executor="dask"``: every ODE point and DES check is a piece run as a Dask task
    (:func:`lmms.studies.sweep.run_pieces`), on the scheduler at ``scheduler`` or on a
    LocalCluster of ``workers`` single-threaded processes (default: all cores), both rounds on
    one cluster; the numbers are those of the local executor (``tradeoff.json`` adds
    ``executor`` and ``cluster``).
    """
    from lmms.models.common import ObservationModel

    t0 = time.perf_counter()
    if executor != "local" or scheduler:
        check_executor(executor, scheduler, workers)  # before anything runs
    notes: list[str] = []
    embodied = load_embodied(reproduce) if reproduce is not None else []
    sc = _base_scenario(sc, embodied, reproduce, notes)
    ratios = _check_des_runs_and_ratios(des_runs, ratios)
    seed = int(sc.run.seed if seed is None else seed)
    hs_all, hs = _sweep_histories(histories, points, notes)
    for res in embodied:
        if not _same_schedule(res.scenario, sc):
            notes.append(f"embodied H={res.scenario.controller.puck_history}: its scenario "
                         "(robots, duration or schedule) differs from the sweep's")
    om = ObservationModel.from_scenario(sc)
    plan = _plan_sweep(om, hs, ratios)
    cluster_workers = workers  # a LocalCluster's size with executor="dask"
    workers = int(workers if workers is not None else min(os.cpu_count() or 1, 8))

    with contextlib.ExitStack() as stack:
        client = cluster = None
        if executor == "dask":
            client, cluster = stack.enter_context(dask_client(scheduler, cluster_workers))
            workers = int(cluster["threads"])
        table, ode_wall = _ode_sweep(sc, plan, workers, say, client)
        sweep = [table[(h, plan.pucks_mean, plan.robots_mean)] for h in hs]
        heat = [[table[(h, *plan.mus(r))]["overshoot_ratio"] for h in plan.heat_h]
                for r in plan.ratios]
        checks = _des_checks(sc, plan, table, _des_check_points(plan, heat), des_runs, seed,
                             workers, say, client)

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
            "histories": plan.heat_h, "ratios": plan.ratios, "base_ratio": plan.base_ratio,
            "total_sightings": plan.total, "metric": "overshoot_ratio",
            "threshold": OVERSHOOT_THRESHOLD, "overshoot_ratio": heat,
        },
        "des_check": checks,
        "embodied": emb,
        "notes": notes,
        "ode_wall_seconds": ode_wall,
        "wall_seconds": None,
    }
    if executor == "dask":
        data.update(executor=executor, cluster=cluster)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = [plot_tradeoff(data, out / "tradeoff.png")]
    data["wall_seconds"] = time.perf_counter() - t0
    files.append(atomic_write(out / "tradeoff.json", json_text(jsonable(data))))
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


def _column(rows: list[dict[str, Any]], key: str, i: int | None = None) -> np.ndarray:
    """``rows[*][key]`` (or ``rows[*][key][i]``) as floats, NaN for ``None``."""
    vals = [(r[key][i] if i is not None else r[key]) for r in rows]
    return np.array([np.nan if v is None else v for v in vals], dtype=np.float64)


def _draw_changes(a1, a2, data: dict[str, Any]) -> None:
    """Convergence time (``a1``) and overshoot ratio (``a2``) after each change against H:
    ODE lines, embodied markers."""
    hs = np.asarray(data["histories"], dtype=np.float64)
    phases = data["scenario"]["phases"]
    markers = ["o", "s", "^", "D", "v"]
    emb = data["embodied"]
    eh = np.array([e["history"] for e in emb], dtype=np.float64)
    for i in range(len(phases) - 1):
        ph = phases[i + 1]
        lab = f"change at {ph['start']:g} s -> {ph['target_red']:g}"
        length = ph["end"] - ph["start"]
        y = _column(data["ode"], "convergence_time", i)
        line = a1.plot(hs, np.where(np.isnan(y), length, y), linewidth=1.2,
                       label=f"ODE, {lab}")
        c = line[0].get_color()
        never = np.isnan(y)
        if never.any():
            a1.plot(hs[never], np.full(never.sum(), length), "x", color=c)
        a2.plot(hs, _column(data["ode"], "overshoot_ratio_per_change", i), color=c,
                linewidth=1.2, label=f"ODE, {lab}")
        if emb:
            ye = _column(emb, "convergence_time", i)
            a1.plot(eh, np.where(np.isnan(ye), length, ye), markers[i % 5], color=c,
                    markerfacecolor="none", label=f"embodied, {lab}")
            a2.plot(eh, _column(emb, "overshoot_ratio_per_change", i), markers[i % 5], color=c,
                    markerfacecolor="none", label=f"embodied, {lab}")
    a1.set_ylabel("Convergence time (s); x: never (drawn at the phase length)")
    a2.set_ylabel("Overshoot / size of the change")


def _draw_switching(a3, data: dict[str, Any]) -> None:
    """Switches per robot-hour against H: ODE line, embodied markers, DES check points at
    the scenario's ratio."""
    hs = np.asarray(data["histories"], dtype=np.float64)
    emb = data["embodied"]
    eh = np.array([e["history"] for e in emb], dtype=np.float64)
    a3.plot(hs, _column(data["ode"], "switches_per_robot_hour"), color="tab:green",
            linewidth=1.2, label="ODE")
    if emb:
        a3.plot(eh, _column(emb, "switches_per_robot_hour"), "o", color="tab:blue",
                markerfacecolor="none", label="embodied")
    for c in data["des_check"]:
        if c["ratio"] == data["heatmap"]["base_ratio"]:
            a3.plot([c["history"]], [c["des"]["switches_per_robot_hour"]], "s",
                    color="tab:orange", label="DES")
    a3.set_ylabel("Switches per robot-hour")


def _draw_overshoot_map(fig, a4, data: dict[str, Any]) -> None:
    """The ODE's overshoot ratio over (H x pucks/robots seen per observation), annotated at
    the DES check points."""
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


def plot_tradeoff(data: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """``tradeoff.png``: convergence time, overshoot ratio and switching rate against history
    length (ODE lines, embodied markers), and the ODE's overshoot map over (history length x
    pucks/robots seen per observation) with the DES check points."""
    from lmms.plots import new_figure, save_png

    fig = new_figure(12.0, 9.0)
    (a1, a2), (a3, a4) = fig.subplots(2, 2)
    _draw_changes(a1, a2, data)
    _draw_switching(a3, data)
    for ax in (a1, a2, a3):
        ax.set_xscale("log")
        ax.set_xlabel("History length H (puck = robot)")
        ax.grid(True, alpha=0.3, which="both")
        ax.legend(fontsize="x-small")
    a3.set_yscale("log")
    a1.set_ylim(bottom=0.0)
    a2.set_ylim(bottom=0.0)
    _draw_overshoot_map(fig, a4, data)
    a1.set_title("Convergence after each change", fontsize="small")
    a2.set_title("Overshoot after each change", fontsize="small")
    a3.set_title("Switching rate (whole run)", fontsize="small")
    fig.tight_layout()
    return save_png(fig, path)

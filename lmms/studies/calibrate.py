"""Calibration: measure, in a short embodied simulation, what the two well-mixed levels need.

The stochastic (``models/des.py``) and macroscopic (``models/ode.py``) levels replace space by
an :class:`~lmms.models.common.ObservationModel`: how often a robot observes and how many pucks
and robots it sees per observation. Without calibration these come from the geometry (the 2-m
odometry trigger at cruise speed; the camera cone's mean area inside the arena times the puck
and robot densities; see :mod:`lmms.models.common`). The embodied robots differ from that
idealisation: they stall and turn in place while avoiding (longer intervals), and they servo
towards pucks (more pucks in view than a random heading gives). :func:`calibrate` runs the
embodied model briefly and stores what it measured in the scenario's ``[model]`` table
(:class:`lmms.scenario.ModelConfig`), so a calibrated scenario file carries it and both
simpler levels use it (:meth:`ObservationModel.from_scenario` reads ``sc.model``).

What is measured, from the totals every embodied :class:`~lmms.result.Result` holds
(:func:`measure`):

- ``interval_mean`` = robot-seconds / observations, with robot-seconds = sum over runs of the
  mean number of alive robots times ``run.duration``: the inverse of the per-robot
  observation rate. (The first observation of a run comes after the first 2 m; this biases
  the estimate by about half an interval per robot and run, ~0.2 % for 2000 s.)
- ``pucks_mean`` = pucks seen / observations and ``robots_mean`` = robots seen /
  observations.
- ``interval_cv``: the kernels accumulate, per environment, the count, sum and sum of
  squares of the intervals between each robot's consecutive observations (exact integers, in
  ticks); the embodied runner reports their pooled mean and coefficient of variation in
  ``Result.meta`` (``observation_interval_mean_s``, ``observation_interval_cv``). The CV is
  taken from there; a Result without it (e.g. built by hand) leaves ``interval_cv`` unset,
  i.e. the default :data:`~lmms.models.common.DEFAULT_INTERVAL_CV` = 0.2. Only the DES uses
  it.

- the task-conditional sighting model (:func:`conditional_sightings`), from the kernels'
  totals by observer task (``Result.sightings``): ``pucks_other_rate``, ``pucks_own_extra``,
  ``robots_own_bias``, and the correlation of history entries ``pucks_repeat``,
  ``pucks_repeat_decay`` (and for robots) from how the spread of the own-colour count grows
  over windows of 5, 10, 20, 50 and H entries (:func:`_repeats`). :func:`sightings_table`
  lists what each task's robots saw, for a person to check.

Defaults: :data:`DEFAULT_RUNS` = 4 runs x :data:`DEFAULT_DURATION` = 2000 s (about 20 000
observations for the paper's 20 robots: standard errors well below 1 %); ``puck_fractions``
events at or after the calibration's duration are dropped for the calibration run only (the
puck shares barely change what a robot sees).

Swarm events (``fail``, ``add``, ``pucks``) are dropped from the calibration run whatever their
time: the model measured is that of the scenario's *initial* swarm (``robots.count`` robots,
``pucks.count`` pucks), which is what the well-mixed levels take a ``[model]`` table to mean -
they rescale it by density after each such event (:func:`lmms.models.common.density_scaled`).
Measuring across a failure would average over swarm sizes and then be rescaled again.

Noisy sensing: the embodied camera drops and misreports objects itself, so a calibrated
``pucks_mean`` / ``robots_mean`` already holds ``sensors.camera_detect_probability`` (the
well-mixed levels do not apply it again to calibrated values); misreported colours do not
change the counts, and the well-mixed levels apply ``camera_misclassify_probability``
themselves.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from lmms.models.common import chain_inflation, chain_repeat, correlated_inflation
from lmms.resources import check_fits
from lmms.result import Result
from lmms.runner import choose_driver
from lmms.scenario import ModelConfig, ProportionChange, Scenario, ScenarioError, validate

#: Default number of embodied runs of a calibration.
DEFAULT_RUNS: int = 4
#: Default simulated seconds per calibration run.
DEFAULT_DURATION: float = 2000.0


@dataclass
class Calibration:
    """What :func:`run_calibration` returns: the calibrated copy of the scenario, the model it
    holds, the embodied Result it was measured on, and the wall time (seconds)."""

    scenario: Scenario
    model: ModelConfig
    result: Result
    wall_seconds: float

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary: the measured model and how it was measured."""
        sc = self.result.scenario
        return {
            "model": {k: getattr(self.model, k) for k in
                      ("interval_mean", "interval_cv", "pucks_mean", "robots_mean",
                       "pucks_other_rate", "pucks_own_extra", "robots_own_bias",
                       "pucks_repeat", "robots_repeat", "pucks_repeat_decay",
                       "robots_repeat_decay")},
            "sightings_by_task": sightings_table(self.result),
            "runs": int(sc.run.runs),
            "duration": float(sc.run.duration),
            "seed": int(sc.run.seed),
            "observations": int(np.sum(self.result.observations)),
            "wall_seconds": float(self.wall_seconds),
        }


def measure(result: Result) -> ModelConfig:
    """The observation statistics of an embodied Result, from its totals (module docstring).

    Returns a :class:`ModelConfig` with ``interval_mean``, ``pucks_mean`` and ``robots_mean``
    set, and ``interval_cv`` from ``result.meta["observation_interval_cv"]`` when the Result
    carries it (else ``None``). Raises
    :class:`ScenarioError` when the Result holds no observation (nothing to measure).
    """
    obs = float(np.sum(result.observations))
    if not obs > 0:
        raise ScenarioError("calibration: the embodied runs made no observation (robots that "
                            "never travel controller.observation_distance); nothing to measure")
    duration = float(result.scenario.run.duration)
    alive = np.asarray(result.alive, dtype=np.float64)
    robot_seconds = float(sum((a.mean() if a.size else 0.0) * duration for a in alive))
    if not robot_seconds > 0:
        raise ScenarioError("calibration: no robot was alive during the embodied runs")
    return ModelConfig(
        interval_mean=robot_seconds / obs,
        interval_cv=_cv(result.meta.get("observation_interval_cv")),
        pucks_mean=float(np.sum(result.pucks_seen)) / obs,
        robots_mean=float(np.sum(result.robots_seen)) / obs,
        **conditional_sightings(result),
    )


def exposures(result: Result) -> dict[str, np.ndarray]:
    """What a robot on each task had around it while it observed, per task ``(K,)``,
    averaged over the samples with the number of robots on that task as weight (robots on a
    task observe at the same rate, so this weights by its observations): ``q_own`` the share of
    pucks of its own type, ``own_others`` the other alive robots on its task, ``other_robots``
    the alive robots on the other tasks."""
    rf = np.asarray(result.robot_fraction, dtype=np.float64)
    alive = np.asarray(result.alive, dtype=np.float64)[..., None]
    n_task = rf * alive                                       # (R, S, K) robots per task
    pf = np.asarray(result.puck_fraction, dtype=np.float64)
    w = n_task.sum(axis=(0, 1))
    safe = np.where(w > 0, w, 1.0)
    k = n_task.shape[-1]
    # (observer task, object type): puck shares and other alive robots per task around it
    shares = np.einsum("rts,rtk->sk", n_task, pf) / safe[:, None]
    others = np.einsum("rts,rtk->sk", n_task, n_task) / safe[:, None] - np.eye(k)
    return {
        "q_own": np.diag(shares).copy(),
        "own_others": (n_task * np.maximum(n_task - 1.0, 0.0)).sum(axis=(0, 1)) / safe,
        "other_robots": (n_task * (alive - n_task)).sum(axis=(0, 1)) / safe,
        "puck_shares": shares,
        "robots_around": np.maximum(others, 0.0),
    }


def conditional_sightings(result: Result) -> dict[str, float]:
    """The task-conditional sighting model (:class:`~lmms.models.common.ObservationModel`
    ``pucks_other_rate``, ``pucks_own_extra``, ``robots_own_bias``) from the embodied
    ``Result.sightings`` totals by observer task and the shares around the observers
    (:func:`exposures`); ``{}`` when the Result has no sightings or too few to fit them.

    ``pucks_other_rate`` alpha = pucks of other types seen / sum over observations of their
    share (pooled over tasks); ``pucks_own_extra`` beta: the least-squares fit, over tasks
    weighted by observations, of the own-type pucks seen per observation minus ``alpha
    q_own`` to ``beta (1 - exp(-alpha q_own))``; ``robots_own_bias``: own-task robots seen per
    own-task other robot around, over the same for the other tasks' robots."""
    sig = result.sightings
    if sig is None:
        return {}
    tot = np.asarray(sig, dtype=np.float64).sum(axis=0)           # (K, 5)
    obs, pucks, own_p, robots, own_r = tot[:, :5].T
    ex = exposures(result)
    q = ex["q_own"]
    other_expo = float(np.dot(obs, 1.0 - q))
    if not (obs.sum() > 0 and other_expo > 0):
        return {}
    alpha = float((pucks - own_p).sum()) / other_expo
    g = 1.0 - np.exp(-alpha * q)
    gg = float(np.dot(obs, g * g))
    beta = max(float(np.dot(g, own_p - alpha * q * obs)) / gg, 0.0) if gg > 0 else 0.0
    own_expo = float(np.dot(obs, ex["own_others"]))
    oth_expo = float(np.dot(obs, ex["other_robots"]))
    own_rate = own_r.sum() / own_expo if own_expo > 0 else 0.0
    oth_rate = (robots - own_r).sum() / oth_expo if oth_expo > 0 else 0.0
    bias = float(own_rate / oth_rate) if own_rate > 0 and oth_rate > 0 else 1.0
    out = {"pucks_other_rate": alpha, "pucks_own_extra": beta, "robots_own_bias": bias}
    if tot.shape[1] >= 35:
        out.update(_repeats(tot, result, out))
    return out


#: The window lengths of ``Result.sightings``' spread counts (kernels/sampling.py), then H.
SPREAD_WINDOWS: tuple[int, ...] = (5, 10, 20, 50)

repeat_inflation = chain_inflation
repeat_from_inflation = chain_repeat


def _repeats(tot: np.ndarray, result: Result, cond: dict) -> dict[str, float]:
    """``pucks_repeat`` / ``robots_repeat`` rho and ``*_repeat_decay`` r of the correlation
    ``rho r^(k-1)`` of history entries ``k`` apart, fitted to how much more the count of the
    observer's own colour varies than independent entries would make it, over each window of
    the newest w entries of its full histories (``Result.sightings``: w = 5, 10, 20, 50 below
    H, and H): the factor ``F(w) = var / (w p (1 - p))``, ``p`` the window's mean own share,
    pooled over tasks (weights: full observations), is fitted by
    :func:`~lmms.models.common.correlated_inflation` (least squares on ``F - 1``; a grid
    over r, rho in closed form). For the robot history the part the swarm's drifting
    composition explains, ``w (w - 1) V_w`` (:func:`_own_share_drift`; the well-mixed levels
    have it themselves), is taken off first. One window only (H <= 5): r = rho, the chain
    (:func:`~lmms.models.common.chain_repeat`). Without data: 0."""
    from lmms.models.common import ObservationModel

    sc = result.scenario
    om = ObservationModel(1.0, 0.0, 0.0, 0.0, **cond)
    n_win = len(SPREAD_WINDOWS) + 1
    out: dict[str, float] = {}
    for kind, h, base in (("pucks", sc.controller.puck_history, 5),
                          ("robots", sc.controller.robot_history, 5 + 3 * n_win)):
        ws, fs = [], []
        for wi, w in enumerate(list(SPREAD_WINDOWS) + [h]):
            if wi < len(SPREAD_WINDOWS) and w >= h:
                continue
            n, s1, s2 = (tot[:, base + 3 * wi + j] for j in range(3))
            ok = n > 1
            if not ok.any():
                continue
            mean = s1[ok] / n[ok]
            var = np.maximum(s2[ok] / n[ok] - mean * mean, 0.0)
            p = mean / w
            indep = w * p * (1.0 - p)
            if kind == "robots":
                indep = indep + w * (w - 1) * _own_share_drift(result, om, w)[ok]
            den = float(np.dot(n[ok], indep))
            if den > 0:
                ws.append(int(w))
                fs.append(float(np.dot(n[ok], var)) / den)
        rho, decay = _fit_correlation(ws, fs)
        out[f"{kind}_repeat"] = rho
        out[f"{kind}_repeat_decay"] = decay
    return out


def _fit_correlation(ws: list[int], fs: list[float]) -> tuple[float, float]:
    """(rho, decay) of :func:`~lmms.models.common.correlated_inflation` fitted to the
    factors ``fs`` measured over windows ``ws`` (see :func:`_repeats`)."""
    if not ws:
        return 0.0, 0.0
    if len(ws) == 1:
        c = chain_repeat(fs[0], ws[0])
        return c, c
    y = np.asarray(fs) - 1.0
    best = (np.inf, 0.0, 0.0)
    for r in np.linspace(0.0, 0.995, 400):
        g = np.array([correlated_inflation(1.0, float(r), w) - 1.0 for w in ws])
        gg = float(g @ g)
        rho = min(max(float(g @ y) / gg, 0.0), 0.95) if gg > 0 else 0.0
        err = float(np.sum((rho * g - y) ** 2))
        if err < best[0]:
            best = (err, rho, float(r))
    return best[1], best[2]


def _own_share_drift(result: Result, om, entries: int | None = None) -> np.ndarray:
    """Per observer task ``(K,)``: the variance over time (samples weighted by the robots on
    the task) of the chance that a robot it sees is on its own task, averaged first over the
    span of ``entries`` robot history entries (default the whole history; ``entries / robots
    seen per observation`` observations)."""
    rf = np.asarray(result.robot_fraction, dtype=np.float64)
    alive = np.asarray(result.alive, dtype=np.float64)
    n_task = rf * alive[..., None]
    k = n_task.shape[-1]
    obs = float(np.sum(result.observations))
    robots = float(np.sum(result.robots_seen)) / obs if obs > 0 else 0.0
    duration = float(result.scenario.run.duration)
    per_obs = duration * float(alive.mean()) / obs if obs > 0 else 0.0
    h = result.scenario.controller.robot_history if entries is None else entries
    span_s = h / robots * per_obs if robots > 0 else 0.0
    width = max(int(round(span_s / float(result.scenario.run.sample_interval))), 1)
    out = np.zeros(k)
    for s in range(k):
        own = om.robots_own_bias * np.maximum(n_task[..., s] - 1.0, 0.0)
        other = np.maximum(alive - n_task[..., s], 0.0)
        tot = own + other
        share = np.where(tot > 0, own / np.where(tot > 0, tot, 1.0), 0.0)   # (R, S)
        if share.shape[1] >= width:
            ker = np.ones(width) / width
            share = np.stack([np.convolve(row, ker, mode="valid") for row in share])
            wts = np.stack([np.convolve(row, ker, mode="valid") for row in n_task[..., s]])
        else:
            wts = n_task[..., s]
        wsum = wts.sum()
        if wsum > 0:
            m = float((wts * share).sum() / wsum)
            out[s] = float((wts * (share - m) ** 2).sum() / wsum)
    return out


def sightings_table(result: Result) -> list[dict[str, float]]:
    """Per observer task, what its robots saw per observation in the embodied Result (for a
    person to check the task-conditional model against): observations, pucks of its own type
    and of the other types, robots on its task and on the others, and the shares around it
    (:func:`exposures`). Empty without ``Result.sightings``."""
    if result.sightings is None:
        return []
    tot = np.asarray(result.sightings, dtype=np.float64).sum(axis=0)
    ex = exposures(result)
    rows = []
    for k, name in enumerate(result.scenario.tasks.names):
        obs, pucks, own_p, robots, own_r = tot[k, :5]
        d = max(obs, 1.0)
        rows.append({"task": name, "observations": int(obs),
                     "own_pucks_per_obs": own_p / d, "other_pucks_per_obs": (pucks - own_p) / d,
                     "own_robots_per_obs": own_r / d,
                     "other_robots_per_obs": (robots - own_r) / d,
                     "own_puck_share": float(ex["q_own"][k]),
                     "own_task_others": float(ex["own_others"][k]),
                     "other_task_robots": float(ex["other_robots"][k])})
        if tot.shape[1] >= 35:
            full = 3 * len(SPREAD_WINDOWS)
            for pre, base, h in (
                    ("puck_history", 5, result.scenario.controller.puck_history),
                    ("robot_history", 5 + full + 3, result.scenario.controller.robot_history)):
                n_, s1, s2 = tot[k, base + full:base + full + 3]
                m = s1 / max(n_, 1.0)
                rows[-1][f"{pre}_own_mean"] = m / h
                rows[-1][f"{pre}_own_var"] = max(s2 / max(n_, 1.0) - m * m, 0.0)
                rows[-1][f"{pre}_binomial_var"] = h * (m / h) * (1.0 - m / h)
    return rows


def _cv(value) -> float | None:
    return float(value) if value is not None and float(value) > 0 else None


def calibration_scenario(sc: Scenario, runs: int = DEFAULT_RUNS,
                         duration: float = DEFAULT_DURATION, seed: int | None = None,
                         threads: int | None = None) -> Scenario:
    """The validated scenario of the calibration runs: a copy of ``sc`` with ``runs``,
    ``duration`` (s), ``seed`` (default: ``sc``'s) and ``threads`` set, the ``puck_fractions``
    events at or after ``duration`` and every swarm event (``fail``, ``add``, ``pucks``)
    dropped (module docstring). Raises :class:`ScenarioError` on bad input, a world that
    does not fit here included (:func:`lmms.resources.check_fits`)."""
    cal = sc.copy()
    for name, value in (("runs", runs), ("seed", seed), ("threads", threads)):
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ScenarioError(f"calibration {name} must be an integer, got {value!r}")
        setattr(cal.run, name, int(value))
    if isinstance(duration, bool) or not isinstance(duration, (int, float)):
        raise ScenarioError(f"calibration duration must be a number of seconds, got "
                            f"{duration!r}")
    cal.run.duration = float(duration)
    cal.schedule.events = [e for e in cal.schedule.events
                           if isinstance(e, ProportionChange) and e.time < cal.run.duration]
    try:
        validate(cal)
        check_fits(cal, driver=choose_driver(cal, cal.run.runs))
        return cal
    except ScenarioError as err:
        raise ScenarioError(f"calibration: {err}") from None


def run_calibration(sc: Scenario, runs: int = DEFAULT_RUNS, duration: float = DEFAULT_DURATION,
                    seed: int | None = None, *, threads: int | None = None,
                    progress: bool | None = None) -> Calibration:
    """Run ``runs`` embodied runs of ``duration`` seconds of ``sc`` and measure its
    observation model (:func:`measure`); return the :class:`Calibration`.

    The calibrated scenario is a copy of ``sc`` (its own duration, runs, seed and schedule
    unchanged) whose ``model`` holds the measured ``interval_mean``, ``pucks_mean`` and
    ``robots_mean`` and, when measured, ``interval_cv`` (else ``sc.model.interval_cv``).
    """
    from lmms.runner import simulate

    validate(sc)
    cal = calibration_scenario(sc, runs, duration, seed, threads)
    t0 = time.perf_counter()
    res = simulate(cal, progress=progress)
    wall = time.perf_counter() - t0
    model = measure(res)
    if model.interval_cv is None:
        model = replace(model, interval_cv=sc.model.interval_cv)
    out = sc.copy()
    out.model = model
    validate(out)
    return Calibration(scenario=out, model=model, result=res, wall_seconds=wall)


def calibrate(sc: Scenario, runs: int = DEFAULT_RUNS, duration: float = DEFAULT_DURATION,
              seed: int | None = None, *, threads: int | None = None,
              progress: bool | None = None) -> Scenario:
    """A copy of ``sc`` with its ``[model]`` table filled from a short embodied simulation
    (``runs`` x ``duration`` s, seed ``seed``, default the scenario's): see
    :func:`run_calibration` and the module docstring."""
    return run_calibration(sc, runs, duration, seed, threads=threads,
                           progress=progress).scenario

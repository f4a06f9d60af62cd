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
                      ("interval_mean", "interval_cv", "pucks_mean", "robots_mean")},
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
    )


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

"""Helpers shared by the stochastic (``des``) and macroscopic (``ode``) models.

Both models replace the embodied world by a *well-mixed* one: a robot's observation is a number
of pucks and a number of robots, whose colours are drawn from the current global shares. What an
observation looks like on average is an :class:`ObservationModel`; its defaults come from the
scenario's geometry (:meth:`ObservationModel.from_scenario`), except where the scenario's
``[model]`` table (``sc.model``, filled by ``lmms calibrate`` from a short embodied run) sets
a value:

- **interval** between two observations of one robot: ``controller.observation_distance /
  robots.cruise_speed`` (2 m at 0.3 m/s: 6.67 s). The embodied robot is slower on average
  (it turns in place while avoiding), so this is a lower bound; the interval is gamma distributed
  with coefficient of variation :data:`DEFAULT_INTERVAL_CV` (an assumption: driving is nearly
  regular, avoidance manoeuvres add jitter).
- **camera cone area** ``A_cam``: the cone of half-angle ``camera_fov/2`` and radius
  ``camera_range`` covers ``(fov/360) * pi * range^2`` (13.1 m^2 for 60 deg, 5 m) in an open
  plane. In the circular arena part of it lies behind the wall; :func:`camera_visible_area`
  averages the part inside the arena over a robot position uniform on the disc and a heading
  uniform in angle (quadrature, deterministic). For the paper's arena (radius 10.01 m) this
  gives 10.33 m^2, i.e. 79 % of the open-plane cone (a Monte Carlo check agrees to 0.1 %).
  Occlusion by other robots, the robots' own footprint and the heading bias near walls (robots
  turn away from them) are ignored.
- **pucks seen** per observation: Poisson with mean ``A_cam * pucks.count / arena.area``
  (1.64 for the paper's 50 pucks in 315 m^2);
- **robots seen**: Poisson with mean ``A_cam * (N - 1) / arena.area`` (0.62 for 20 robots).

The paper reports "2 pucks and robots" per observation on average; the defaults (1.64 + 0.62)
land near it (DESIGN.md's reference models, with occlusion and wall effects, saw ~1.4 + ~0.6).

Noisy sensing (``[sensors]``): with ``camera_detect_probability`` ``p_d`` each object in the
cone is recorded with probability ``p_d``, independently, so a Poisson(``mu``) count thins to
Poisson(``p_d mu``): the geometric ``pucks_mean`` and ``robots_mean`` are multiplied by ``p_d``.
A calibrated ``[model]`` value is taken as measured (the embodied camera already drops what it
misses), so ``p_d`` is *not* applied to it. With ``camera_misclassify_probability`` ``m`` a
recorded object's colour is reported as the other one (two types) w.p. ``m``: an object red
w.p. ``q`` is recorded red w.p. ``q (1 - m) + (1 - q) m`` (:func:`observed_share`), for pucks and
for robot beacons alike. Calibration measures counts, not colours, so ``m`` applies whether or
not the model is calibrated.

Odometry noise (``sensors.odometry_noise`` ``s``, the kernels' definition): at each observation
a robot draws z ~ U(-sqrt 3, sqrt 3) and its next observation comes after a true distance of
``observation_distance / (1 + s z)``. The geometric interval is therefore scaled by the factor
F = 1 / (1 + s z), independent of the rest of the interval's variation, with
E[F] = ln((1 + sqrt3 s) / (1 - sqrt3 s)) / (2 sqrt3 s) and E[F^2] = 1 / (1 - 3 s^2)
(:func:`odometry_factors`): mean x E[F], and (1 + CV^2) x E[F^2] / E[F]^2 - 1 for the squared
CV. A calibrated interval is measured with the noise, so it is taken as it is.

Task-conditional sightings (``[model]`` ``pucks_other_rate`` alpha, ``pucks_own_extra`` beta,
``robots_own_bias`` b, set together by ``lmms calibrate``; without them everything above holds
unchanged): what a robot sees depends on its own task, because it servos towards pucks of its
colour and robots on one task gather near the same pucks. A robot on task s sees, per
observation, Poisson-many pucks of each type k with mean ``alpha q_k`` (``q`` the current true
puck shares), plus ``beta (1 - exp(-alpha q_s))`` of its own type (the extra the servoing
brings: it grows with the chance that a puck of its colour is in view and saturates),
:meth:`ObservationModel.puck_means`; of the robots it sees (``robots_mean`` per
observation) each is on task k in proportion to the other alive robots on k, those on its own
task weighted by b (:meth:`ObservationModel.robot_weights`). Both follow the shares after a
change, a failure or an addition (alpha scales with the puck count, :func:`density_scaled`).
Optional correlations (``pucks_repeat`` rho, ``pucks_repeat_decay`` r; the same for robots):
history entries k apart are correlated ``rho r^(k-1)``, so the own-colour count of a history
of H entries varies :func:`correlated_inflation` times more than independent draws; both
models draw (DES) or push (ODE) a chain in which each entry repeats the one before it w.p.
c, with c chosen per H to give that spread (:meth:`ObservationModel.repeat_chain`,
:func:`chain_inflation`).

Schedules: the red-puck share is ``tasks.initial_puck_fractions[0]`` until the first
``puck_fractions`` event's ``time`` and that event's ``puck_fractions[0]`` from its ``time`` on
(right-continuous); the other events (``fail``, ``add``, ``pucks``) keep the shares. Task
index 0 is "red", 1 is "green" in the paper; both models take any number K >= 2 of tasks, the
weights and the decision function of :mod:`lmms.rule` (K = 2: their original code, the rule
tabulated on own-colour counts; K > 2: see each model).

Swarm events (``fail``, ``add``, ``pucks``) change the densities the observation model was
built for: the observation model of a scenario describes its *initial* swarm (``robots.count``
robots, ``pucks.count`` pucks; a calibrated ``robots_mean`` is the number of *other* robots
seen at that count), and :func:`density_scaled` rescales it - pucks seen in proportion to the
puck count, robots seen in proportion to the number of other alive robots, ``alive - 1`` (a
stopped robot's beacon is dark, so at the well-mixed levels "stop" and "remove" are the same:
the robot leaves the world others see). The interval between observations is kept (the
embodied robots avoid each other a little less in a thinner swarm; not modelled). Both models
apply a swarm event at the first physics tick at or after its time (:func:`event_apply_time`),
as the embodied runner does, and after a sample due at that instant, so ``Result.alive``
matches the embodied rule sample for sample.
"""

from __future__ import annotations

import ctypes
import glob
import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from functools import lru_cache

import numpy as np

from lmms import rule
from lmms.scenario import Event, ProportionChange, Scenario
from lmms.schedule import target_counts

#: Default coefficient of variation of the time between two observations of one robot
#: (assumption; see the module docstring).
DEFAULT_INTERVAL_CV = 0.2
#: The fields of the task-conditional sighting model (set together or not at all).
CONDITIONAL_FIELDS = ("pucks_other_rate", "pucks_own_extra", "robots_own_bias")
#: Optional with them: the correlation of successive history entries.
REPEAT_FIELDS = ("pucks_repeat", "robots_repeat", "pucks_repeat_decay", "robots_repeat_decay")


@dataclass(frozen=True)
class ObservationModel:
    """What one observation of one robot looks like in a well-mixed world.

    ``interval_mean``: mean time between two observations of one robot, seconds.
    ``interval_cv``: coefficient of variation of that time (std / mean); 0 = periodic. The
    stochastic model draws gamma-distributed intervals with this CV.
    ``pucks_mean``: mean number of pucks seen per observation (Poisson).
    ``robots_mean``: mean number of other robots seen per observation (Poisson).

    The *task-conditional* part (all three set, or all ``None`` for the plain well-mixed
    model; see "Task-conditional sightings" in the module docstring):
    ``pucks_other_rate`` (alpha): pucks of a type the observer does not forage seen per
    observation, per unit share of that type; ``pucks_own_extra`` (beta): the extra pucks of
    its own type seen (servoing), so that a robot on task s sees
    ``alpha q_s + beta (1 - exp(-alpha q_s))`` of type s and ``alpha q_k`` of each other type k
    (Poisson); ``robots_own_bias``: how much likelier a robot on the observer's own task is
    seen than one on another task (ratio of per-robot sighting rates); the count of robots
    seen stays ``robots_mean``. Optional with them: ``pucks_repeat`` / ``robots_repeat``, the
    correlation of two successive puck / robot history entries (the same object seen again,
    a robot in a patch of one colour), and ``*_repeat_decay`` r: entries ``k`` apart are
    correlated ``repeat * r^(k-1)`` (``None``: ``r = repeat``, the chain in which each entry
    repeats the one before it w.p. ``repeat``); ``None`` = uncorrelated.
    :meth:`repeat_chain` turns them into the chain both models draw for a history length.
    """

    interval_mean: float
    interval_cv: float
    pucks_mean: float
    robots_mean: float
    pucks_other_rate: float | None = None
    pucks_own_extra: float | None = None
    robots_own_bias: float | None = None
    pucks_repeat: float | None = None
    robots_repeat: float | None = None
    pucks_repeat_decay: float | None = None
    robots_repeat_decay: float | None = None

    def __post_init__(self) -> None:
        cond = [getattr(self, n) for n in CONDITIONAL_FIELDS]
        if any(v is None for v in cond) and not all(v is None for v in cond):
            raise ValueError(f"ObservationModel: {', '.join(CONDITIONAL_FIELDS)} must be set "
                             f"together (or all None), got {cond!r}")
        for name in ("interval_mean", "interval_cv", "pucks_mean", "robots_mean") + (
                CONDITIONAL_FIELDS if self.conditional else ()):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"ObservationModel.{name} = {v!r}: must be a finite number")
        if self.interval_mean <= 0:
            raise ValueError(
                f"ObservationModel.interval_mean = {self.interval_mean!r}: must be > 0 seconds"
            )
        for name in REPEAT_FIELDS:
            v = getattr(self, name)
            if v is not None and not (self.conditional and 0.0 <= v < 1.0 and
                                      math.isfinite(v)):
                raise ValueError(f"ObservationModel.{name} = {v!r}: must be in [0, 1) and "
                                 "needs the task-conditional fields")
        for name in ("interval_cv", "pucks_mean", "robots_mean") + (
                CONDITIONAL_FIELDS if self.conditional else ()):
            if getattr(self, name) < 0:
                raise ValueError(f"ObservationModel.{name} = {getattr(self, name)!r}: must be >= 0")

    def repeat_chain(self, kind: str, h: int) -> float:
        """The repeat probability c of the chain (each entry repeats the one before it w.p.
        c) whose own-colour count over ``h`` entries spreads as the measured correlations
        say (:func:`correlated_inflation`, :func:`chain_repeat`) for the ``"pucks"`` or
        ``"robots"`` history of length ``h``; 0 without correlations. With no decay set it is
        the ``repeat`` itself, at any ``h``."""
        rho = getattr(self, f"{kind}_repeat") if self.conditional else None
        if not rho:
            return 0.0
        decay = getattr(self, f"{kind}_repeat_decay")
        if decay is None:
            return float(rho)
        return chain_repeat(correlated_inflation(float(rho), float(decay), int(h)), int(h))

    @property
    def conditional(self) -> bool:
        """True when the task-conditional sighting model is set (module docstring)."""
        return self.pucks_other_rate is not None

    def puck_means(self, q: np.ndarray, s: int) -> np.ndarray:
        """Mean pucks of each type ``(K,)`` a robot on task ``s`` sees per observation when
        the true puck shares are ``q`` ``(K,)``: ``alpha q_k``, plus ``beta (1 - exp(-alpha
        q_s))`` for its own type ``s`` (task-conditional model only)."""
        a, b = float(self.pucks_other_rate), float(self.pucks_own_extra)
        q = np.asarray(q, dtype=np.float64)
        out = a * q
        out[s] += b * (1.0 - math.exp(-a * float(q[s])))
        return out

    def robot_weights(self, others: np.ndarray, s: int) -> np.ndarray:
        """Relative chance ``(K,)`` that a robot seen by a robot on task ``s`` is on each task,
        given the other alive robots per task ``others`` ``(K,)`` (the observer excluded): the
        counts, the own task's times ``robots_own_bias``; normalised (zeros if none)."""
        w = np.asarray(others, dtype=np.float64).copy()
        w[s] *= float(self.robots_own_bias)
        tot = w.sum()
        return w / tot if tot > 0 else w

    @property
    def rate(self) -> float:
        """Observations per second per robot (``1 / interval_mean``): the ODE's epsilon."""
        return 1.0 / self.interval_mean

    @classmethod
    def from_scenario(cls, sc: Scenario, *, interval_cv: float | None = None,
                      use_model: bool = True, conditional: bool = True) -> ObservationModel:
        """The observation model of scenario ``sc``: each field from its ``[model]`` table
        (``sc.model``, e.g. written by ``lmms calibrate``) where set, else the geometric
        default of the module docstring.

        ``interval_cv``: overrides both ``sc.model.interval_cv`` and
        :data:`DEFAULT_INTERVAL_CV`. ``use_model=False``: ignore ``sc.model`` (pure
        geometry). ``conditional=False``: leave out the task-conditional fields of
        ``sc.model`` (the plain well-mixed model, today's numbers). The geometric
        ``pucks_mean`` and ``robots_mean`` are multiplied by
        ``sensors.camera_detect_probability`` (module docstring); calibrated ones are not.
        The model is the scenario's *initial* swarm's; :func:`density_scaled` gives it for
        another alive count or puck count.
        """
        speed = float(sc.robots.cruise_speed)
        if speed <= 0:
            raise ValueError(f"robots.cruise_speed = {speed!r}: must be > 0 m/s")
        if sc.arena.area <= 0:
            raise ValueError(f"arena.area = {sc.arena.area!r}: must be > 0 m^2")
        area = camera_visible_area(sc)
        geo = {
            "interval_mean": float(sc.controller.observation_distance) / speed,
            "interval_cv": DEFAULT_INTERVAL_CV,
            "pucks_mean": area * sc.pucks.count / sc.arena.area,
            "robots_mean": area * max(sc.robots.count - 1, 0) / sc.arena.area,
        }
        s_odo = float(getattr(sc.sensors, "odometry_noise", 0.0))
        if s_odo != 0.0:  # a noisy odometer stretches and spreads the intervals
            m1, m2 = odometry_factors(s_odo)
            cv2 = (1.0 + geo["interval_cv"] ** 2) * m2 / (m1 * m1) - 1.0
            geo["interval_mean"] *= m1
            geo["interval_cv"] = math.sqrt(max(cv2, 0.0))
        p_d = detect_probability(sc)
        if p_d != 1.0:  # objects the camera misses (not applied to calibrated values)
            geo["pucks_mean"] *= p_d
            geo["robots_mean"] *= p_d
        model = getattr(sc, "model", None)
        if use_model and model is not None:
            for name in geo:
                v = getattr(model, name, None)
                if v is not None:
                    geo[name] = float(v)
            if conditional and getattr(model, "pucks_other_rate", None) is not None:
                for name in CONDITIONAL_FIELDS + REPEAT_FIELDS:
                    v = getattr(model, name, None)
                    geo[name] = None if v is None else float(v)
        if interval_cv is not None:
            geo["interval_cv"] = float(interval_cv)
        return cls(**geo)

    def with_overrides(self, *, interval: float | None = None, pucks: float | None = None,
                       robots: float | None = None) -> ObservationModel:
        """A copy with the given means replaced (``None`` keeps the current value). Under the
        task-conditional model a new ``pucks`` mean scales ``pucks_other_rate`` and
        ``pucks_own_extra`` by ``pucks / pucks_mean`` too (the puck sightings, own-colour bias
        kept), so a sweep over the pucks seen per observation (``lmms tradeoff``) moves them."""
        kw = {}
        if interval is not None:
            kw["interval_mean"] = float(interval)
        if pucks is not None:
            kw["pucks_mean"] = float(pucks)
            if self.conditional and self.pucks_mean > 0:
                f = float(pucks) / self.pucks_mean
                kw["pucks_other_rate"] = self.pucks_other_rate * f
                kw["pucks_own_extra"] = self.pucks_own_extra * f
        if robots is not None:
            kw["robots_mean"] = float(robots)
        return replace(self, **kw)

    def as_dict(self) -> dict[str, float]:
        """Plain dict, for ``Result.meta`` (the task-conditional fields only when set)."""
        d = asdict(self)
        for name in CONDITIONAL_FIELDS + REPEAT_FIELDS:
            if d[name] is None:
                d.pop(name)
        return d


def chain_inflation(c: float, h: int) -> float:
    """Variance of the count of one colour in ``h`` successive entries of a two-state chain
    in which each entry repeats the one before it w.p. ``c`` (else a fresh draw), over the
    variance for independent entries: ``(1 + c)/(1 - c) - 2 c (1 - c^h) / (h (1 - c)^2)``
    (1 for ``c = 0``)."""
    if c <= 0.0 or h <= 1:
        return 1.0
    return (1.0 + c) / (1.0 - c) - 2.0 * c * (1.0 - c**h) / (h * (1.0 - c) ** 2)


def chain_repeat(f: float, h: int) -> float:
    """The ``c`` whose :func:`chain_inflation` at ``h`` entries is ``f`` (bisection; 0 for
    ``f <= 1``, at most 0.95)."""
    if not f > 1.0 or h <= 1:
        return 0.0
    lo, hi = 0.0, 0.95
    if chain_inflation(hi, h) <= f:
        return hi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if chain_inflation(mid, h) < f:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def correlated_inflation(rho: float, decay: float, h: int) -> float:
    """Variance factor of the own-colour count over ``h`` entries whose correlation at lag
    ``k`` is ``rho * decay^(k-1)``: ``1 + 2 sum_{k=1}^{h-1} (1 - k/h) rho decay^(k-1)``."""
    if h <= 1 or rho == 0.0:
        return 1.0
    k = np.arange(1, h, dtype=np.float64)
    return float(1.0 + 2.0 * np.sum((1.0 - k / h) * rho * decay ** (k - 1.0)))


def camera_visible_area(sc: Scenario) -> float:
    """Mean area (m^2) of the camera cone that lies inside the circular arena.

    Averaged over a robot centre uniform on the arena's disc and a heading uniform in angle.
    A ray leaving a point at radius ``r`` at angle ``a`` to the outward radial meets the wall at
    distance ``d = -r cos a + sqrt(R^2 - r^2 sin^2 a)``; the cone's area inside the arena is the
    integral over its rays of ``min(range, d)^2 / 2``. Averaged over a uniform heading, that is
    ``fov * E[min(range, d)^2 / 2]`` with ``a`` uniform, so only this mean needs quadrature.
    """
    return _visible_area(float(sc.arena.radius), float(sc.sensors.camera_range),
                         float(sc.sensors.camera_fov_deg))


@lru_cache(maxsize=64)
def _visible_area(radius: float, cam_range: float, fov_deg: float) -> float:
    fov = math.radians(min(max(fov_deg, 0.0), 360.0))
    n = 400
    u = (np.arange(n) + 0.5) / n                     # r^2 / R^2, uniform for a uniform point
    r = radius * np.sqrt(u)[:, None]
    a = (np.arange(n) + 0.5) / n * math.pi           # symmetric in a -> [0, pi] suffices
    d = -r * np.cos(a) + np.sqrt(np.maximum(radius**2 - (r * np.sin(a)) ** 2, 0.0))
    return float(fov * np.mean(0.5 * np.minimum(cam_range, d) ** 2))


# --------------------------------------------------------------------------------------------
# scenario checks and schedule


def measured_model(sc: Scenario) -> bool:
    """Does ``sc``'s ``[model]`` give the observation model's interval and sightings
    (``interval_mean``, ``pucks_mean``, ``robots_mean``: what ``lmms calibrate`` measures)?
    The well-mixed levels need them in any arena but the paper's empty circle (their
    geometric defaults are the open circle's)."""
    m = sc.model
    return all(getattr(m, k) is not None for k in ("interval_mean", "pucks_mean",
                                                     "robots_mean"))


def check_scenario(sc: Scenario, will_calibrate: bool = False) -> None:
    """Fail (ValueError) unless the scenario is one both models can run. An arena other
    than the paper's empty circle, or puck sources, need the observation model measured
    there (:func:`measured_model`), unless ``will_calibrate`` (the caller calibrates before
    running the models: ``lmms compare``). Puck sources are then seen well mixed: the shares
    of all pucks (:func:`lmms.schedule.shares_in_force`)."""
    if sc.n_tasks < 2:
        raise ValueError(f"tasks.names = {sc.tasks.names!r}: the DES and ODE models need at "
                         "least two tasks")
    for name, values in (("robots.initial_fractions", sc.robots.initial_fractions),
                         ("tasks.initial_puck_fractions", sc.tasks.initial_puck_fractions)):
        if len(values) != sc.n_tasks:
            raise ValueError(f"tasks.names = {sc.tasks.names!r} has {sc.n_tasks} tasks but "
                             f"{name} has {len(values)} entries")
    rule.get_rule(sc.controller.rule)
    walled = not sc.arena.is_default or bool(sc.pucks.sources)
    if walled and not will_calibrate and not measured_model(sc):
        what = (f"arena.shape = {sc.arena.shape!r} with {len(sc.arena.obstacles)} obstacles"
                if not sc.arena.is_default else
                f"pucks.sources ({len(sc.pucks.sources)} puck sources)")
        raise ValueError(
            f"{what}: the DES and ODE levels model any arena but the paper's empty circle "
            "only with the observation model measured there (model.interval_mean, "
            "pucks_mean, robots_mean): run lmms calibrate on the scenario first, or lmms "
            "compare, which calibrates")
    if sc.robots.count < 1:
        raise ValueError(f"robots.count = {sc.robots.count!r}: must be >= 1")
    for name in ("puck_history", "robot_history"):
        h = getattr(sc.controller, name)
        if not isinstance(h, int) or h < 1:
            raise ValueError(f"controller.{name} = {h!r}: must be an integer >= 1")
    for name in ("duration", "sample_interval", "switch_window"):
        v = getattr(sc.run, name)
        if not v > 0:
            raise ValueError(f"run.{name} = {v!r}: must be > 0 seconds")


def initial_red_count(sc: Scenario) -> int:
    """Robots foraging red at t = 0: ``round(robots.initial_fractions[0] * N)``."""
    return int(round(sc.robots.initial_fractions[0] * sc.robots.count))


def initial_task_counts(sc: Scenario) -> np.ndarray:
    """Robots foraging each task at t = 0, ``(K,)`` summing to N: the embodied level's split
    (largest remainder of ``initial_fractions * N``, :func:`lmms.schedule.target_counts`);
    for K = 2, ``round(f_0 N)`` on task 0 as before."""
    n = int(sc.robots.count)
    if sc.n_tasks == 2:
        r = initial_red_count(sc)
        return np.array([r, n - r], dtype=np.int64)
    return target_counts(n, sc.robots.initial_fractions)


def rule_kwargs(sc: Scenario, own: int) -> dict:
    """Keyword arguments of :func:`lmms.rule.switch_probability_counts` for a robot on task
    ``own`` of a K = 2 scenario: the rule's name, the own and the other task's weight."""
    w = sc.tasks.task_weights()
    return {"rule": sc.controller.rule, "own_weight": float(w[own]),
            "other_weight": float(w[1 - own])}


def schedule_phases(sc: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Phase start times ``(P,)`` (first is 0) and the puck fractions ``(P, K)`` of each phase.

    Only ``puck_fractions`` events start a phase here (the other events keep the shares).
    Events are applied in time order; an event at t <= 0 replaces the initial shares. With
    puck sources: the shares of all pucks (the sources' weighted by their counts,
    :func:`lmms.schedule.shares_in_force`), as a well-mixed world sees them.
    """
    if sc.pucks.sources:
        from lmms.schedule import shares_in_force

        shares = shares_in_force(sc)
        starts, fracs = [0.0], [shares[0]]
        for k, ev in enumerate(sc.schedule.events):  # validated: in time order, t > 0
            # a pucks event changes the sources' weights, so the shares of all pucks
            if isinstance(ev, ProportionChange) or shares[k + 1] != shares[k]:
                starts.append(float(ev.time))
                fracs.append(shares[k + 1])
        return np.asarray(starts), np.asarray(fracs)
    starts = [0.0]
    fracs = [list(map(float, sc.tasks.initial_puck_fractions))]
    changes = [e for e in sc.schedule.events if isinstance(e, ProportionChange)]
    for ev in sorted(changes, key=lambda e: e.time):
        f = list(map(float, ev.puck_fractions))
        if ev.time <= 0:
            fracs[0] = f
        elif ev.time == starts[-1]:
            fracs[-1] = f
        else:
            starts.append(float(ev.time))
            fracs.append(f)
    return np.asarray(starts), np.asarray(fracs)


def puck_fractions_at(sc: Scenario, times: np.ndarray) -> np.ndarray:
    """Puck fractions ``(S, K)`` at ``times`` (s), from the schedule (right-continuous)."""
    starts, fracs = schedule_phases(sc)
    idx = np.searchsorted(starts, np.asarray(times, dtype=float), side="right") - 1
    return fracs[np.clip(idx, 0, len(starts) - 1)]


def red_share_mean(starts: np.ndarray, red: np.ndarray, t0: float, t1: float) -> float:
    """Mean of the piecewise-constant red share (phases ``starts``, ``red``) over [t0, t1]."""
    if t1 <= t0:
        i = int(np.searchsorted(starts, t1, side="right")) - 1
        return float(red[max(i, 0)])
    ends = np.append(starts[1:], np.inf)
    overlap = np.clip(np.minimum(ends, t1) - np.maximum(starts, t0), 0.0, None)
    return float(np.dot(overlap, red) / (t1 - t0))


def sample_times(sc: Scenario) -> np.ndarray:
    """``0, dt, 2 dt, ..., <= duration`` with ``dt = run.sample_interval`` (seconds)."""
    dt = float(sc.run.sample_interval)
    n = int(math.floor(sc.run.duration / dt + 1e-9)) + 1
    return np.arange(n) * dt


def window_starts(sc: Scenario) -> np.ndarray:
    """Starts of the switch-count windows ``[s, s + switch_window)`` that fit in the run."""
    w = float(sc.run.switch_window)
    n = int(math.floor(sc.run.duration / w + 1e-9))
    return np.arange(n) * w


# --------------------------------------------------------------------------------------------
# swarm events and noisy sensing


def swarm_events(sc: Scenario) -> list[tuple[int, Event]]:
    """The schedule's events that change the swarm or the puck count (``fail``, ``add``,
    ``pucks``), with their index in ``sc.schedule.events`` (the key of their random stream,
    :func:`lmms.schedule.event_rng`), in time order; with puck sources a ``pucks`` event
    carries the new total of all pucks (the well-mixed levels see one pool)."""
    out = [(i, ev) for i, ev in enumerate(sc.schedule.events)
           if not isinstance(ev, ProportionChange)]
    if sc.pucks.sources:  # a pucks event's new total, whichever source it names
        from lmms.scenario import SetPuckCount, source_counts_in_force

        totals = [sum(c) for c in source_counts_in_force(sc)]
        out = [(i, replace(ev, count=totals[i + 1], source=None)
                if isinstance(ev, SetPuckCount) else ev) for i, ev in out]
    return out


def event_apply_time(sc: Scenario, t: float) -> float:
    """When an event due at ``t`` seconds takes effect: at the end of the first physics tick
    at or after ``t`` (``ceil(t / dt)`` ticks, the rule of the embodied runner, which advances
    its kernels up to the next event's tick), rounded to 1e-9 s so that it compares equal to a
    sample time it falls on. A sample due at that instant still sees the state before."""
    dt = float(sc.run.dt)
    return round(math.ceil(float(t) / dt - 1e-9) * dt, 9)


def odometry_factors(s: float) -> tuple[float, float]:
    """E[F] and E[F^2] of the interval factor F = 1 / (1 + s z), z ~ U(-sqrt 3, sqrt 3), of
    odometry noise ``s`` in [0, 1/sqrt 3) (module docstring); (1, 1) at ``s`` = 0."""
    if s == 0.0:
        return 1.0, 1.0
    a = math.sqrt(3.0) * s
    return math.log((1.0 + a) / (1.0 - a)) / (2.0 * a), 1.0 / (1.0 - a * a)


def detect_probability(sc: Scenario) -> float:
    """``sensors.camera_detect_probability`` (1 = every object in the cone recorded)."""
    return float(getattr(sc.sensors, "camera_detect_probability", 1.0))


def misclassify_probability(sc: Scenario) -> float:
    """``sensors.camera_misclassify_probability`` (0 = colours always right)."""
    return float(getattr(sc.sensors, "camera_misclassify_probability", 0.0))


def observed_shares(q: np.ndarray, m: float) -> np.ndarray:
    """Shares ``(..., K)`` recorded when objects are of each type w.p. ``q`` and a colour is
    misreported w.p. ``m`` as one of the other ``K - 1`` types uniformly (the kernels' camera):
    ``q (1 - m) + (1 - q) m / (K - 1)``; ``q`` itself for ``m = 0``."""
    q = np.asarray(q, dtype=np.float64)
    if m == 0.0:
        return q
    k = q.shape[-1]
    return q * (1.0 - m) + (1.0 - q) * m / (k - 1)


def observed_share(q, m: float):
    """Share recorded as red when objects are red w.p. ``q`` and a colour is misreported w.p.
    ``m`` (two types): ``q (1 - m) + (1 - q) m``. Exactly ``q`` for ``m = 0`` (scalar or
    array)."""
    if m == 0.0:
        return q
    return q * (1.0 - 2.0 * m) + m


def density_scaled(om: ObservationModel, sc: Scenario, alive: float,
                   pucks: float) -> ObservationModel:
    """``om`` (the observation model of ``sc``'s initial swarm: ``robots.count`` robots and
    ``pucks.count`` pucks) for a world of ``alive`` alive robots and ``pucks`` pucks.

    Pucks seen scale with the puck density, ``pucks / pucks.count``; robots seen with the
    number of *other* alive robots, ``(alive - 1) / (robots.count - 1)`` (``om.robots_mean``
    is the number of others seen at the initial count; a calibrated value too, as the
    calibration runs the initial swarm). A scenario that starts with one robot has no
    measured rate per other robot: the geometric one (camera area / arena area, times the
    detection probability) is used. ``alive`` may be a non-integer expected count (ODE).
    The interval is kept. Returns ``om`` itself when nothing changes (so that results of
    scenarios without swarm events do not move by a rounding).
    """
    n0, p0 = int(sc.robots.count), int(sc.pucks.count)
    if alive == n0 and pucks == p0:
        return om
    others = max(float(alive) - 1.0, 0.0)
    if n0 > 1:
        robots_mean = om.robots_mean * others / (n0 - 1)
    else:
        robots_mean = (camera_visible_area(sc) / sc.arena.area * detect_probability(sc)
                       * others)
    kw = {}
    if om.conditional:  # pucks seen per unit share scale with the puck density too
        kw["pucks_other_rate"] = om.pucks_other_rate * float(pucks) / p0
    return replace(om, pucks_mean=om.pucks_mean * float(pucks) / p0, robots_mean=robots_mean,
                   **kw)


# --------------------------------------------------------------------------------------------
# BLAS threads


@contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Run the body with numpy's OpenBLAS limited to one thread (for the calling thread only).

    The mean-field model multiplies many small matrices (~60-100 wide); a multi-threaded BLAS
    spends more time synchronising its threads than computing, and was measured 4-5x slower
    than one thread on the 2-core machine. Uses OpenBLAS's ``openblas_set_num_threads_local``
    (found in the library numpy loaded) and restores the previous value; a no-op where that
    symbol is not available (other BLAS, other platforms).
    """
    fn = _openblas_local_threads()
    if fn is None:
        yield
        return
    prev = fn(1)
    try:
        yield
    finally:
        fn(prev if prev > 0 else 0)


@lru_cache(maxsize=1)
def _openblas_local_threads():
    try:
        libs = glob.glob(os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs",
                                      "*openblas*"))
        libs += glob.glob(os.path.join(os.path.dirname(np.__file__), ".dylibs", "*openblas*"))
        for path in libs:
            lib = ctypes.CDLL(path)
            fn = getattr(lib, "openblas_set_num_threads_local", None)
            if fn is not None:
                fn.argtypes = [ctypes.c_int]
                fn.restype = ctypes.c_int
                return fn
    except OSError:
        return None
    return None

"""Schedule events at the ODE level (docs/explanation/mean-field.md, "Schedule events"):
the swarm events (``fail``, ``add``, ``pucks``) act on the two-task chain's cohorts between
two steps, and what the chain recorded at them (:class:`Mark`) gives the outputs at the
sample times (the red share, the expected alive count, the expected sightings).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lmms.models.common import ObservationModel, density_scaled
from lmms.models.ode.chain import SlotChain
from lmms.models.ode.cohort import Cohort
from lmms.models.ode.tables import binom_pmf
from lmms.scenario import RANDOM_TASK, AddRobots, Event, FailRobots, Scenario, SetPuckCount


@dataclass(frozen=True)
class Mark:
    """The chain just after a swarm event: when it took effect (s), after which step, the red
    share and expected alive robots then, the puck count and the entry rates in force, and
    (K > 2) the share of every task."""

    time: float
    step: int
    red: float
    alive: float
    pucks: int
    mu_p: float
    mu_r: float
    shares: tuple[float, ...] = ()


def apply_event(chain: SlotChain, ev: Event, j: int) -> None:
    """Apply swarm event ``ev`` to ``chain`` (one copy) after step ``j``.

    ``fail`` without a task: every cohort loses the same share of its robots (distributions
    kept); with a task, that task's rows of every cohort lose ``F / (N n_task)`` of their
    mass (slot profiles with it), ``F`` the expected failures (:func:`expected_failures`).
    ``add``: a new cohort with empty histories on the event's task (1/2 each for
    ``"random"``). ``pucks``: the new puck count. Then the entry rates are rescaled to the
    new densities (:func:`~lmms.models.common.density_scaled`)."""
    names = list(chain.sc.tasks.names)
    n_red = float(chain.n_red[0])
    dt = chain.dtype
    if isinstance(ev, FailRobots):
        share = n_red if ev.task is None or names.index(ev.task) == 0 else 1.0 - n_red
        lost = expected_failures(ev, chain.n, share)
        if ev.task is None:
            keep = 1.0 - lost / chain.n if chain.n > 0 else 0.0
            for c in chain.cohorts:
                c.weight = c.weight * keep
        elif lost > 0:
            s = names.index(ev.task)
            frac = min(lost / (chain.n * share), 1.0)
            for c in chain.cohorts:
                m_s = float(c.w[s].sum(dtype=np.float64))
                c.w[s] *= dt(1.0 - frac)
                c.z[s] *= dt(1.0 - frac)
                c.z[2 + s] *= dt(1.0 - frac)
                c.weight = c.weight * (1.0 - frac * m_s)
                total = float(c.w.sum(dtype=np.float64))
                if total > 0:
                    c.w = c.w * dt(1.0 / total)
                    c.z = c.z * dt(1.0 / total)
        chain.n = whole(chain.n - lost)
        chain.cohorts = [c for c in chain.cohorts if c.weight > 1e-12]
    elif isinstance(ev, AddRobots):
        red = 1.0 / len(names) if ev.task == RANDOM_TASK else \
            (1.0 if names.index(ev.task) == 0 else 0.0)
        chain.cohorts.append(Cohort(int(ev.count), red, j, 1, chain.h, dt))
        chain.n = whole(chain.n + int(ev.count))
    elif isinstance(ev, SetPuckCount):
        chain.pucks = int(ev.count)
    else:
        raise TypeError(f"not a swarm event: {ev!r}")
    for c in chain.cohorts:
        c.rebase(j, chain.mu_p, chain.mu_r)
        c.n_red = np.array([float(c.w[0].sum(dtype=np.float64))
                            / float(c.w.sum(dtype=np.float64))])
    chain.set_density(density_scaled(chain.om0, chain.sc, chain.n, chain.pucks), j)
    chain.n_red = chain.red_share()


def whole(x: float) -> float:
    """``x`` as an int when it is one to 1e-9 (expected alive counts stay integers where the
    schedule makes them certain)."""
    r = round(x)
    return int(r) if abs(x - r) < 1e-9 else float(x)


def expected_failures(ev: FailRobots, alive: float, share: float) -> float:
    """Expected number of robots a ``fail`` event takes from ``alive`` (expected) alive
    robots, ``share`` of which forage the event's task (ignored without a task).

    Without a task the eligible robots are all ``alive`` ones, so the count is
    ``ev.how_many(alive)`` exactly when ``alive`` is a whole number (it is, unless an earlier
    failure was restricted to a task). With a task the eligible robots are, under the
    mean-field closure (robots independent given the share), Binomial(``alive``, ``share``),
    and the result is ``E[ev.how_many(X)]`` (``alive * share`` for ``fraction = 1``). A
    non-integer ``alive`` interpolates linearly between its two neighbouring integers (as if
    the count were spread over them with that mean).
    """
    lo = int(math.floor(alive + 1e-9))
    f = alive - lo if alive - lo > 1e-9 else 0.0

    def at(m: int) -> float:
        if m <= 0:
            return 0.0
        if ev.task is None:
            return float(ev.how_many(m))
        k = np.arange(m + 1)
        pmf = binom_pmf(m, min(max(share, 0.0), 1.0))
        return float(np.dot(pmf, [ev.how_many(int(x)) for x in k]))

    out = at(lo) if f == 0.0 else (1.0 - f) * at(lo) + f * at(lo + 1)
    return whole(out)



def share_at(times: np.ndarray, tg: np.ndarray, ng: np.ndarray, marks: list[Mark],
             after: list[float] | None = None) -> np.ndarray:
    """A task's share at the sample ``times`` (s): linear interpolation between the chain's
    steps ``(tg, ng)``, piecewise between swarm events. A sample at an event's time still
    has the state before it (as in the embodied and DES levels); the next segment starts
    from the state just after it: ``after`` (one value per mark; default the marks' red
    share)."""
    if not marks:
        return np.interp(times, tg, ng)
    out = np.empty(len(times))
    bounds = [-math.inf] + [m.time for m in marks] + [math.inf]
    for k in range(len(marks) + 1):
        sel = (times > bounds[k]) & (times <= bounds[k + 1])
        if not sel.any():
            continue
        j_lo = 0 if k == 0 else marks[k - 1].step + 1
        j_hi = marks[k].step if k < len(marks) else len(tg) - 1
        xs, ys = tg[j_lo:j_hi + 1], ng[j_lo:j_hi + 1]
        if k > 0:
            xs = np.concatenate(([marks[k - 1].time], xs))
            ys = np.concatenate(([marks[k - 1].red if after is None else after[k - 1]], ys))
        out[sel] = np.interp(times[sel], xs, ys)
    return out


def alive_at(times: np.ndarray, n: int, marks: list[Mark]) -> np.ndarray:
    """Expected alive robots ``(1, S)`` at the sample ``times``: ``n``, then each event's
    count from the first sample after it. ``int64`` when every count is a whole number (the
    schedule makes the count certain: no earlier failure restricted to a task), else
    ``float64``."""
    vals = [float(n)] + [float(m.alive) for m in marks]
    idx = np.searchsorted([m.time for m in marks], times, side="left")
    alive = np.asarray(vals)[idx][None, :]
    if all(isinstance(m.alive, int) for m in marks):
        return alive.astype(np.int64)
    return alive


def expected_totals(sc: Scenario, om: ObservationModel, marks: list[Mark]
                     ) -> tuple[float, float, float]:
    """Expected observations, pucks seen and robots seen over the run: alive robots times
    time over ``interval_mean``, per stretch between swarm events, times that stretch's
    entry rates."""
    n = sc.robots.count
    t = [0.0] + [m.time for m in marks] + [float(sc.run.duration)]
    alive = [float(n)] + [float(m.alive) for m in marks]
    mu_p = [om.pucks_mean] + [m.mu_p for m in marks]
    mu_r = [om.robots_mean if n > 1 else 0.0] + [m.mu_r for m in marks]
    obs = pucks = robots = 0.0
    for k in range(len(alive)):
        o = alive[k] * max(t[k + 1] - t[k], 0.0) / om.interval_mean
        obs += o
        pucks += o * mu_p[k]
        robots += o * mu_r[k]
    return obs, pucks, robots

"""Probability tables the ODE level's models share: binomial and Poisson weights, the rule's
switch probabilities on the count grid, filling pushes and the puck share per chain step.

Every table here depends on a scenario's shape and rates only, so the callers compute each
once per run (or cache it: :func:`rule_tables`).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy.special import gammaln
from scipy.stats import poisson

from lmms import rule
from lmms.models.common import rule_kwargs, schedule_phases
from lmms.scenario import Scenario


@lru_cache(maxsize=512)
def _log_binom_coef(length: int) -> np.ndarray:
    k = np.arange(length + 1)
    return gammaln(length + 1) - gammaln(k + 1) - gammaln(length - k + 1)


def binom_pmf(length: int, p: float) -> np.ndarray:
    """Binomial(``length``, ``p``) pmf over ``0..length`` (exact 0 / 1 at ``p`` = 0 / 1)."""
    if p <= 0.0:
        out = np.zeros(length + 1)
        out[0] = 1.0
        return out
    if p >= 1.0:
        out = np.zeros(length + 1)
        out[-1] = 1.0
        return out
    k = np.arange(length + 1)
    return np.exp(_log_binom_coef(length) + k * math.log(p) + (length - k) * math.log1p(-p))


def poisson_weights(mu: float, tol: float = 1e-10) -> np.ndarray:
    """``pi_m`` for ``m = 0..M``: the Poisson(``mu``) pmf cut where the tail is below ``tol``,
    renormalised (``[1]`` for ``mu <= 0``)."""
    if mu <= 0:
        return np.ones(1)
    m_max = max(int(poisson.isf(tol, mu)) + 1, 1)
    w = poisson.pmf(np.arange(m_max + 1), mu)
    return w / w.sum()


def fill_matrix(h: int, d: int, q: float) -> np.ndarray:
    """``d`` pushes into a history of ``h`` entries that does not drop yet, each entry red
    w.p. ``q``: ``k -> k + Bin(d, q)`` as an ``(h+1, h+1)`` matrix (``new = M @ old``)."""
    m = np.zeros((h + 1, h + 1))
    pmf = binom_pmf(d, q)
    for i in range(d + 1):
        m += pmf[i] * np.eye(h + 1, k=-i)
    return m


def rule_kw(sc: Scenario) -> tuple[dict, dict]:
    """Rule arguments for a red and a green robot (K = 2): empty for the paper's rule with
    equal weights (the original calls), else :func:`~lmms.models.common.rule_kwargs`."""
    if sc.controller.rule == rule.DEFAULT_RULE and rule.is_uniform(sc.tasks.task_weights()):
        return {}, {}
    return rule_kwargs(sc, 0), rule_kwargs(sc, 1)


def rule_tables(hr: int, lr: int, hp: int, lp: int, kw: tuple[dict, dict] = ({}, {})
                ) -> np.ndarray:
    """Switch probabilities ``T[s, k_p, k_r]`` on the ``(H_p+1) x (H_r+1)`` grid for history
    lengths ``lp``, ``lr``: ``s = 0`` a red robot leaving red, ``s = 1`` a green one leaving
    green (:func:`lmms.rule.switch_probability_counts`, with the rule and weights ``kw`` of
    :func:`rule_kw`); 0 where ``k > L``."""
    kp = np.arange(hp + 1)[:, None]
    kr = np.arange(hr + 1)[None, :]
    valid = (kp <= lp) & (kr <= lr)
    kpv, krv = np.minimum(kp, lp), np.minimum(kr, lr)
    red = rule.switch_probability_counts(krv, lr, kpv, lp, **kw[0])
    green = rule.switch_probability_counts(lr - krv, lr, lp - kpv, lp, **kw[1])
    return np.stack([np.where(valid, red, 0.0), np.where(valid, green, 0.0)])


def schedule_per_step(sc: Scenario, t: np.ndarray, span: float, recorded=None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Red puck share at times ``t`` (s), at ``t - span`` and its mean over ``[t - span,
    t]`` (window clipped at 0), vectorised over ``t``. ``recorded``: a function of the red
    puck share giving the share an observer records (task-conditional model); the window
    mean is then that of the recorded share."""
    starts, fracs = schedule_phases(sc)
    red = fracs[:, 0] if recorded is None else np.array([recorded(float(x))
                                                          for x in fracs[:, 0]])
    ends = np.append(starts[1:], np.inf)

    def integral(x: np.ndarray) -> np.ndarray:
        return (np.clip(x[:, None] - starts[None, :], 0.0, ends - starts) * red).sum(axis=1)

    def at(x: np.ndarray) -> np.ndarray:
        return red[np.clip(np.searchsorted(starts, x, side="right") - 1, 0, len(red) - 1)]

    t0 = np.maximum(t - span, 0.0)
    width = t - t0
    mean = np.where(width > 0, (integral(t) - integral(t0)) / np.where(width > 0, width, 1.0),
                    at(t))
    return at(t), at(t0), mean

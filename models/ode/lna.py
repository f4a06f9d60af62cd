"""The linear-noise coupling: how much a robot's own task says about the others' red count
(docs/explanation/mean-field.md, approximation (b)), estimated from the chain's own response
to a small field and its task autocorrelation (:func:`lna_kappa`), and the drift of the
others' count over a robot history's span (:meth:`Lna.drift_inflation`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from lmms.models.common import ObservationModel
from lmms.models.ode.chain import TOL32, SlotChain
from lmms.models.ode.cohort import Cohort
from lmms.scenario import Scenario

#: The field perturbation (share of robots), the response runs' stop rule (the task
#: autocorrelation and the response both below this share of their start / peak) and longest
#: run (observations), and how long the chain settles first (spans of the two histories).
LNA_DELTA = 1e-3
LNA_STOP = 0.03
LNA_MAX = 4000
LNA_SETTLE = 5.0
#: The response runs are left out (:func:`lna` with ``skip``) where the settle run's slowest
#: mode decays, but by at most this factor over one span of the two histories (its red
#: share's changes fitted by a two-term recurrence over the last two spans,
#: :func:`settle_decay`; from this value to 1): the estimate is then above binomial and
#: would be discarded. Why this value: on the paper scenario over H = 20-100 and pucks /
#: robots seen per observation 0.5-8, every estimate at a decay of 0.78-0.91 was above 1.08
#: and every one at most 0.70 below 1.0 (docs/explanation/mean-field.md, "Cost"). Where the
#: settle run's oscillation grows (decay above 1: H >= ~88 there) the estimate is run: it is
#: then above 1 or below it (1.28 at H = 200, 0.88 at H = 150 with 4 pucks a robot seen).
LNA_SKIP_DECAY = 0.8


@dataclass(frozen=True)
class Snapshot:
    """The settle run of :func:`lna` after its step ``at``: the cohort (float64), the red
    share and running sum after every step ``0 .. at`` and the cumulative expected switches
    after every step (and before the last). The main run resumes from it where its first
    ``at`` steps are those of the settle run (:func:`~lmms.models.ode.run.run_chain`)."""

    at: int
    cohort: Cohort
    n_list: list[float]
    csum: list[float]
    cum: np.ndarray
    cum_prev: float
    qp: np.ndarray


@dataclass(frozen=True)
class Lna:
    """The linear-noise estimate of :func:`lna_kappa`: ``kappa``, and ``acf[tau]``, the
    autocovariance of the swarm's red count at a lag of ``tau`` observations over ``N n (1 -
    n)`` (``acf[0] = kappa``; empty when there is no estimate)."""

    kappa: float
    acf: np.ndarray
    settled: Snapshot | None = None
    #: the settle run's decay per span (:func:`settle_decay`; None where not measured) and
    #: whether the response runs were left out for it (``kappa`` is then ``inf``)
    decay: float | None = None
    skipped: bool = False

    def drift_inflation(self, n: float, h: int, mu: float) -> float:
        """How much more the red count of ``h`` robot-history entries (``mu`` per
        observation) spreads than independent entries because the others' red count
        drifts: ``1 + 2 sum_{k<h} (1 - k/h) corr(k)``, ``corr(k) = acf(k / mu) N / (N -
        1)^2`` the correlation of two entries ``k`` apart (share of the ``N - 1`` others;
        linear interpolation between lags)."""
        if len(self.acf) < 2 or h <= 1 or mu <= 0 or n < 2:
            return 1.0
        k = np.arange(1, h, dtype=np.float64)
        lag = np.minimum(k / mu, len(self.acf) - 1.0)
        corr = np.interp(lag, np.arange(len(self.acf)), self.acf) * n / (n - 1.0) ** 2
        return float(1.0 + 2.0 * np.sum((1.0 - k / h) * corr))


def lna_kappa(sc: Scenario, om: ObservationModel, margin: int = 3) -> float:
    """Linear-noise estimate of ``kappa = Var(R) / (N n (1 - n))``, the variance of the
    swarm's red count ``R`` over the binomial's (dimensionless), from the slot chain itself
    (docs/explanation/mean-field.md, approximation (b)); 0 where no robot sees another.

    The chain settles with the scenario's initial swarm and puck shares (no events) for
    :data:`LNA_SETTLE` spans of the two histories (``(H_r / mu_r + H_p / mu_p) tau``
    seconds), in float64. From there three copies of it step together (one chain of three
    copies: one pass of array operations per observation for all three) with the field (the
    red share the robots see) frozen at its value ``n``: one as it is, one with the field
    raised by :data:`LNA_DELTA` for the first step (the response ``chi_k``: change of a
    robot's chance to be red ``k`` observations later per unit of field), one conditioned
    on being red (the task autocorrelation ``rho_k = (P(red at k | red) - P(red at k)) / (1
    - n)``), until both have decayed below :data:`LNA_STOP` of their start / peak (at most
    :data:`LNA_MAX` observations). Robots independent given the field fluctuate as ``xi``
    with spectrum ``N n (1 - n) S(w)``, ``S`` the transform of ``rho``; each robot responds
    to the others, ``dR = xi + chi * dR``, so ``kappa = mean(S / |1 - chi(w)|^2) /
    mean(S)`` (the linear-noise, or random-phase, approximation). Why: the robots regulate
    the red count (``kappa < 1``), so a robot's own task says less about the others' than a
    total fixed at ``N n`` does (``kappa = 0``), and more than independent robots (``kappa
    = 1``)."""
    return lna(sc, om, margin).kappa


def lna(sc: Scenario, om: ObservationModel, margin: int = 3, keep: int = 0,
        precise: bool | None = True, skip: bool = False) -> Lna:
    """:func:`lna_kappa` with the red count's autocovariance (:class:`Lna`); ``keep > 0``:
    also the settle run's :class:`Snapshot` after step ``min(keep, its steps)`` (the
    settle run is the two-task chain with a fixed total from the start: a main run with
    that coupling resumes from it instead of stepping those observations again).
    ``precise``: the settle run's precision (as :class:`~lmms.models.ode.chain.SlotChain`;
    the main run's, so that the resumed steps are its own); the response runs are float64
    whatever it is (their differences of shares are ~1e-3 of a share). ``skip``: leave the
    response runs out where the settle run's decay per span is from
    :data:`LNA_SKIP_DECAY` to 1 (an estimate above binomial; ``kappa = inf``,
    ``skipped``)."""
    n = sc.robots.count
    if n < 2 or om.robots_mean <= 0 or om.pucks_mean <= 0:
        return Lna(0.0, np.zeros(0))
    pre = sc.copy()
    span = (sc.controller.robot_history / om.robots_mean
            + sc.controller.puck_history / om.pucks_mean) * om.interval_mean
    pre.schedule.events = []
    pre.run.duration = max(LNA_SETTLE * span, 2.0 * om.interval_mean)
    chain = SlotChain(pre, om, margin, precise)
    at = min(keep, chain.steps)
    cum = np.zeros(at + 1)
    snap = None
    for j in range(1, chain.steps + 1):
        chain.step(j)
        if j <= at:
            cum[j] = chain.cum
        if j == at:
            snap = _snapshot(chain, at, cum)
    n0 = float(chain.n_red[0])
    if not 1e-6 < n0 < 1.0 - 1e-6:
        return Lna(0.0, np.zeros(0), snap)
    decay = settle_decay(chain.n_list, span / om.interval_mean)
    if skip and LNA_SKIP_DECAY <= decay < 1.0:
        return Lna(math.inf, np.zeros(0), snap, decay, True)
    j = chain.steps   # stepping again at the last step: its puck share, full histories
    runs = _copies(chain, pre, om, margin, 3)
    runs.field = np.array([n0, n0 + LNA_DELTA, n0])
    c = runs.cohorts[0]
    s = runs.rows
    for row in (5, s + 5):      # copy 2: conditioned on being red (its green row emptied)
        c.z[row] = 0.0
    c.w[5] = 0.0
    runs._normalise()
    chi, rho = [], []
    peak = 0.0
    for _ in range(LNA_MAX):
        runs.step(j)
        runs.field = np.full(3, n0)
        ref, pert, cond = (float(x) for x in runs.n_red)
        chi.append((pert - ref) / LNA_DELTA)
        rho.append((cond - ref) / (1.0 - n0))
        peak = max(peak, abs(chi[-1]))
        if abs(rho[-1]) < LNA_STOP and abs(chi[-1]) < LNA_STOP * peak and len(chi) > 10:
            break
    chi_a, rho_a = np.asarray(chi), np.asarray(rho)
    return Lna(lna_ratio(chi_a, rho_a), lna_acf(chi_a, rho_a), snap, decay)


def settle_decay(series: list[float], span: float) -> float:
    """How much the slowest mode of a settling red-share ``series`` (one value a step)
    decays over ``span`` steps: ``|l|^span``, ``l`` the larger root of the two-term
    recurrence ``D_{k+1} = a1 D_k + a2 D_{k-1}`` fitted (least squares) to its changes over
    the last ``2 span`` steps (one complex pair or two real modes: the settle run's
    oscillation about its fixed point). 0 (measured as fast) where the series has stopped
    changing (changes below 1e-9), the fit is degenerate or misses a change by more than 5 %
    of the largest: the estimate is then run. Why: the linear-noise gain ``1 / |1 -
    chi|^2`` is large where the chain's own collective mode is weakly damped
    (:func:`lna_kappa`), so a slow decay tells that the estimate is above binomial before
    the response runs."""
    m = max(int(2 * span), 8)
    d = np.diff(np.asarray(series[-m - 1:], dtype=np.float64))
    if len(d) < 8 or np.abs(d).max() < 1e-9:
        return 0.0
    a = np.stack([d[1:-1], d[:-2]], axis=1)
    coef, _, rank, _ = np.linalg.lstsq(a, d[2:], rcond=None)
    if rank < 2 or np.abs(a @ coef - d[2:]).max() > 0.05 * np.abs(d).max():
        return 0.0
    root = float(np.abs(np.roots([1.0, -coef[0], -coef[1]])).max())
    if root <= 0.0:
        return 0.0
    return math.exp(min(span * math.log(root), 30.0))     # capped: a fast growth is ~1e13


def _snapshot(chain: SlotChain, at: int, cum: np.ndarray) -> Snapshot:
    """The one-cohort, one-copy ``chain`` after its step ``at`` (copies of its arrays)."""
    src = chain.cohorts[0]
    c = Cohort(src.weight, 0.0, src.j_base, 1, chain.h, chain.dtype)
    for name in Cohort.__slots__:
        setattr(c, name, getattr(src, name))
    c.w, c.z, c.n_red = src.w.copy(), src.z.copy(), src.n_red.copy()
    qp = chain.qp_task if chain.cond else chain.qp_new
    return Snapshot(at, c, list(chain.n_list), list(chain.csum), cum.copy(),
                    float(chain.cum_prev), np.array(qp[:at + 1]))


def _copies(chain: SlotChain, sc: Scenario, om: ObservationModel, margin: int,
            copies: int) -> SlotChain:
    """A float64 chain of ``copies`` copies of ``chain``'s (one-cohort, one-copy) state; on
    large grids it drops edge cells below :data:`~lmms.models.ode.chain.TOL32` as the
    float32 chain does (narrower windows; ``kappa`` moves by ~1e-5 relative at H = 100)."""
    out = SlotChain(sc, om, margin, True, copies)
    if out.trim:
        out.tol = TOL32
    src, dst = chain.cohorts[0], out.cohorts[0]
    for name in Cohort.__slots__:
        setattr(dst, name, getattr(src, name))
    s = 2
    dst.w = np.tile(src.w, (copies, 1, 1)).astype(out.dtype)
    dst.z = np.concatenate([np.tile(src.z[:s], (copies, 1, 1)),
                            np.tile(src.z[s:], (copies, 1, 1))]).astype(out.dtype)
    dst.n_red = np.tile(src.n_red, copies)
    out.n_red = dst.n_red
    out.cum = chain.cum
    return out


def lna_spectra(chi: np.ndarray, rho: np.ndarray, fft) -> tuple[np.ndarray, np.ndarray]:
    """``(S, |1 - chi(w)|^2)`` on the frequencies of ``fft`` (``np.fft.fft`` or ``rfft``) of
    a zero-padded array of at least ``8 m + 2`` points (``m = len(chi)``): ``S`` the
    transform of the autocorrelation ``1, rho_1, rho_2, ...`` (symmetric; clipped at 0 where
    its truncation makes it negative), ``chi(w)`` that of the response ``chi_1, chi_2, ...``
    (causal)."""
    m = len(chi)
    size = 1 << int(math.ceil(math.log2(8 * m + 2)))
    c = np.zeros(size)
    c[0] = 1.0
    c[1:m + 1] = rho
    c[size - m:] = rho[::-1]
    spec = np.maximum(fft(c).real, 0.0)
    x = np.zeros(size)
    x[1:m + 1] = chi
    return spec, np.abs(1.0 - fft(x)) ** 2


def lna_acf(chi: np.ndarray, rho: np.ndarray) -> np.ndarray:
    """The autocovariance of ``dR = xi + chi * dR`` over ``N n (1 - n)`` at lags ``0..4 m``
    observations (``m = len(chi)``), the inverse transform of ``S / |1 - chi(w)|^2`` (as
    :func:`lna_ratio`)."""
    spec, gain = lna_spectra(chi, rho, np.fft.fft)
    return np.fft.ifft(spec / gain).real[:4 * len(chi) + 1] / spec.mean()


def lna_ratio(chi: np.ndarray, rho: np.ndarray) -> float:
    """``mean(S / |1 - chi(w)|^2) / mean(S)`` over the frequencies of a zero-padded FFT
    (:func:`lna_spectra`). See :func:`lna_kappa`."""
    spec, gain = lna_spectra(chi, rho, np.fft.rfft)
    # rfft halves: weight the interior frequencies twice (the full transform's mean); the
    # padded size is even, so the last frequency (Nyquist) is counted once
    wts = np.full(len(spec), 2.0)
    wts[0] = 1.0
    wts[-1] = 1.0
    return float(np.dot(wts, spec / gain) / np.dot(wts, spec))


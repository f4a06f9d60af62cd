"""The rate equations (``method="rate"``, after Lerman, Jones, Galstyan & Mataric, IJRR
2006; docs/explanation/mean-field.md, "The rate equation"): each decision is taken as if the
histories were drawn afresh, binomially, from the window-averaged shares; a delay equation
integrated by the method of steps. Two tasks (:class:`RateRHS`) and K tasks with per-type
binomial marginals (:class:`RateRHSK`).
"""

from __future__ import annotations

import math
from bisect import bisect_right

import numpy as np
from scipy.integrate import solve_ivp

from lmms import rule
from lmms.models.common import (
    ObservationModel,
    initial_red_count,
    initial_task_counts,
    misclassify_probability,
    observed_share,
    observed_shares,
    red_share_mean,
    schedule_phases,
)
from lmms.models.ode.tables import binom_pmf, rule_kw
from lmms.scenario import Scenario


def robot_share_seen(nbar: float, n: int) -> tuple[float, float]:
    """Red share of the *other* robots as seen by a red and by a green robot, when the mean red
    share of all ``n`` robots is ``nbar``."""
    if n < 2:
        return 0.0, 0.0
    q_red = (n * nbar - 1.0) / (n - 1)
    q_green = n * nbar / (n - 1)
    return min(max(q_red, 0.0), 1.0), min(max(q_green, 0.0), 1.0)



class RateRHS:
    """Right-hand side of the rate equation, state ``y = (n, C, S)``: red share, its integral
    (for the delayed window mean) and the cumulative expected switches."""

    def __init__(self, sc: Scenario, om: ObservationModel) -> None:
        self.n = sc.robots.count
        self.hp, self.hr = sc.controller.puck_history, sc.controller.robot_history
        self.eps = 1.0 / om.interval_mean
        self.mu_p = om.pucks_mean
        self.mu_r = om.robots_mean if self.n > 1 else 0.0
        self.tp = self.hp / (self.mu_p * self.eps) if self.mu_p > 0 else math.inf
        self.tr = self.hr / (self.mu_r * self.eps) if self.mu_r > 0 else math.inf
        self.starts, fracs = schedule_phases(sc)
        self.red = fracs[:, 0]
        self.mis = misclassify_probability(sc)
        self.rule_kw = rule_kw(sc)
        self.tables: dict[tuple[int, int], np.ndarray] = {}
        self.segments: list[tuple[float, float, object]] = []   # (t0, t1, OdeSolution)
        self.seg_starts: list[float] = []

    def table(self, lr: int, lp: int) -> np.ndarray:
        """``T[s, k_r, k_p]`` for lengths ``lr``, ``lp`` (s = 0 red leaving, 1 green leaving)."""
        key = (lr, lp)
        t = self.tables.get(key)
        if t is None:
            kr = np.arange(lr + 1)[:, None]
            kp = np.arange(lp + 1)[None, :]
            t = np.stack([rule.switch_probability_counts(kr, lr, kp, lp, **self.rule_kw[0]),
                          rule.switch_probability_counts(lr - kr, lr, lp - kp, lp,
                                                         **self.rule_kw[1])])
            self.tables[key] = t
        return t

    def c_at(self, t: float) -> float:
        """``C(t)`` from the segments already solved (``t`` inside one of them)."""
        i = max(bisect_right(self.seg_starts, t) - 1, 0)
        return float(self.segments[i][2](t)[1])

    @staticmethod
    def _lengths(expected: float, h: int) -> list[tuple[int, float]]:
        """Integer lengths and weights interpolating a non-integer expected length."""
        x = min(float(h), expected)
        lo = int(math.floor(x))
        w = x - lo
        if w < 1e-12 or lo >= h:
            return [(lo, 1.0)]
        return [(lo, 1.0 - w), (lo + 1, w)]

    def averages(self, t: float, n_now: float, c_now: float) -> tuple[float, float]:
        """``(<f_RG>_red, <f_GR>_green)`` at time ``t``."""
        if self.mu_p <= 0 or self.mu_r <= 0:
            return 0.0, 0.0
        # window means
        t0p = max(t - self.tp, 0.0)
        pbar = red_share_mean(self.starts, self.red, t0p, t)
        if t <= 0:
            rbar = n_now
        elif t <= self.tr:
            rbar = c_now / t
        else:
            rbar = (c_now - self.c_at(t - self.tr)) / self.tr
        q_red, q_green = robot_share_seen(rbar, self.n)
        if self.mis:  # colours misreported (shares as recorded)
            pbar, q_red, q_green = (observed_share(x, self.mis) for x in (pbar, q_red, q_green))
        f_rg = f_gr = 0.0
        for lp, wp in self._lengths(self.mu_p * self.eps * t, self.hp):
            if lp == 0:
                continue
            bp = binom_pmf(lp, pbar)
            for lr, wr in self._lengths(self.mu_r * self.eps * t, self.hr):
                if lr == 0:
                    continue
                tab = self.table(lr, lp)
                f_rg += wp * wr * float(binom_pmf(lr, q_red) @ tab[0] @ bp)
                f_gr += wp * wr * float(binom_pmf(lr, q_green) @ tab[1] @ bp)
        return f_rg, f_gr

    def __call__(self, t: float, y: np.ndarray) -> np.ndarray:
        n_now = min(max(float(y[0]), 0.0), 1.0)
        f_rg, f_gr = self.averages(t, n_now, float(y[1]))
        out = (1.0 - n_now) * f_gr
        back = n_now * f_rg
        return np.array([self.eps * (out - back), n_now, self.n * self.eps * (out + back)])


def rate(sc: Scenario, om: ObservationModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integrate the rate equation; return a time grid, red share and cumulative switches."""
    rhs = RateRHS(sc, om)
    y0 = np.array([initial_red_count(sc) / sc.robots.count, 0.0, 0.0])
    t, ys = integrate_rate(rhs, y0, float(sc.run.duration), om.interval_mean)
    return t, ys[:, 0], ys[:, 2]


def integrate_rate(rhs, y0: np.ndarray, duration: float, interval_mean: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Integrate a rate equation ``rhs`` (:class:`RateRHS` or :class:`RateRHSK`) from
    ``y0`` over [0, ``duration``] s by the method of steps: segments at most T_r apart and
    cut at every kink of the delayed terms (phase starts, history fill times), each
    segment's dense solution kept in ``rhs.segments`` for the delays; steps no longer than
    one observation interval while the histories fill. Returns the output times (every
    ~5 s) and the states there."""
    cuts = {0.0, duration}
    step = min(rhs.tr, duration)
    if math.isfinite(step) and step > 0:
        cuts.update(np.arange(0.0, duration, step).tolist())
    for t in list(rhs.starts[1:]) + [rhs.tp, rhs.tr]:
        for u in (t, t + rhs.tp):
            if math.isfinite(u) and 0 < u < duration:
                cuts.add(float(u))
    cuts = sorted(cuts)
    y = y0
    t_out = [0.0]
    y_out = [y.copy()]
    fill_end = max(rhs.tp, rhs.tr) if math.isfinite(max(rhs.tp, rhs.tr)) else duration
    for t0, t1 in zip(cuts[:-1], cuts[1:], strict=True):
        max_step = interval_mean if t0 < fill_end else np.inf
        sol = solve_ivp(rhs, (t0, t1), y, method="RK45", rtol=1e-7, atol=1e-10,
                        dense_output=True, max_step=max_step)
        if not sol.success:
            raise RuntimeError(f"rate equation: solve_ivp failed on [{t0}, {t1}]: {sol.message}")
        rhs.segments.append((t0, t1, sol.sol))
        rhs.seg_starts.append(t0)
        y = sol.y[:, -1]
        ts = np.linspace(t0, t1, max(int(math.ceil((t1 - t0) / 5.0)), 1) + 1)[1:]
        t_out.extend(ts.tolist())
        y_out.extend(sol.sol(ts).T)
    return np.asarray(t_out), np.asarray(y_out)



# K > 2 tasks: the rate equation with per-type marginals
#
# The mean-field chain's state, (task, history contents), grows as H^(2(K-1)) with K types;
# for K > 2 the model is the rate equation (docs/explanation/mean-field.md) generalised to K shares:
# each decision draws fresh histories, and each type's count is taken on its own (marginal)
# binomial, Bin(L, share of that type), which is exact for each marginal but drops the
# correlations between the counts of different types (they are multinomial). With
# x_i = share on task i, the leave rate is
#
#     lambda_i = sum_{a, b} Bin(a; L_r, r_i^(i)) Bin(b; L_p, pbar_i) f(a / L_r, T_i(b))
#
# (``r_j^(i)``: task j's share among the robots a robot on i sees, itself excluded;
# ``pbar``: the window-mean puck shares as at K = 2; ``T_i(b) = w_i b / (w_i b + wbar_i
# (L_p - b))``, ``wbar_i`` the mean weight of a non-i puck under ``pbar``: exact for equal
# weights), and a leaver goes to ``j`` with probability proportional to its *expected* deficit
# ``E[max(T_j - R_j, 0)]`` over the same marginals (not the deficit of the very histories that
# made it leave: the closure's second approximation). Then
#
#     dx_j/dt = eps [ sum_{i != j} x_i lambda_i pi_{i->j} - x_j lambda_j ].
#
# What it gives up, beyond the K = 2 rate equation's (fresh histories at every decision: about
# twice the DES's switching rate and more overshoot): the multinomial correlations, and the
# link between why a robot left and where it goes. At K = 2 it is the K = 2 rate equation
# (tests/test_tasks.py compares them). Swarm events are refused (as by method="rate").



class RateRHSK:
    """Right-hand side of the K-task rate equation, state ``y = (x_0..x_{K-1}, C_0..C_{K-1},
    S)``: task shares, their integrals (window means) and the cumulative expected switches."""

    def __init__(self, sc: Scenario, om: ObservationModel) -> None:
        self.k = sc.n_tasks
        self.n = sc.robots.count
        self.hp, self.hr = sc.controller.puck_history, sc.controller.robot_history
        self.eps = 1.0 / om.interval_mean
        self.mu_p = om.pucks_mean
        self.mu_r = om.robots_mean if self.n > 1 else 0.0
        self.tp = self.hp / (self.mu_p * self.eps) if self.mu_p > 0 else math.inf
        self.tr = self.hr / (self.mu_r * self.eps) if self.mu_r > 0 else math.inf
        self.starts, self.fracs = schedule_phases(sc)
        self.mis = misclassify_probability(sc)
        self.fn = rule.get_rule(sc.controller.rule)
        self.w = np.asarray(sc.tasks.task_weights(), dtype=float)
        self.uniform = rule.is_uniform(self.w)
        self.segments: list[tuple[float, float, object]] = []
        self.seg_starts: list[float] = []

    def c_at(self, t: float) -> np.ndarray:
        """``C(t)`` (K,) from the segments already solved."""
        i = max(bisect_right(self.seg_starts, t) - 1, 0)
        return np.asarray(self.segments[i][2](t)[self.k:2 * self.k], dtype=float)

    def target(self, lp: int, j: int, pbar: np.ndarray) -> np.ndarray:
        """``T_j(b)`` for ``b = 0..lp`` puck entries of type j (weights: marginal closure)."""
        b = np.arange(lp + 1, dtype=float)
        if self.uniform:
            return b / lp
        rest = np.delete(pbar, j)
        wr = np.delete(self.w, j)
        wbar = float(np.dot(wr, rest) / rest.sum()) if rest.sum() > 0 else float(wr.mean())
        num = self.w[j] * b
        return num / (num + wbar * (lp - b))

    def rates(self, t: float, x: np.ndarray, c_now: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        """``(lambda (K,), pi (K, K))`` at time ``t``: leave rates per observation and
        destination probabilities (rows: from)."""
        k = self.k
        lam = np.zeros(k)
        pi = np.zeros((k, k))
        if self.mu_p <= 0 or self.mu_r <= 0:
            return lam, pi
        t0p = max(t - self.tp, 0.0)
        pbar = np.array([red_share_mean(self.starts, self.fracs[:, j], t0p, t)
                         for j in range(k)])
        if t <= 0:
            rbar = x
        elif t <= self.tr:
            rbar = c_now / t
        else:
            rbar = (c_now - self.c_at(t - self.tr)) / self.tr
        n = self.n
        if n < 2:
            return lam, pi
        # share of task j among the others seen by a robot on task i
        seen = np.clip((n * rbar[None, :] - np.eye(k)) / (n - 1), 0.0, 1.0)
        p_obs = observed_shares(pbar, self.mis)
        seen = observed_shares(seen, self.mis)
        for lp, wp in RateRHS._lengths(self.mu_p * self.eps * t, self.hp):
            if lp == 0:
                continue
            bp = [binom_pmf(lp, p_obs[j]) for j in range(k)]
            tj = [self.target(lp, j, p_obs) for j in range(k)]
            for lr, wr in RateRHS._lengths(self.mu_r * self.eps * t, self.hr):
                if lr == 0:
                    continue
                a = np.arange(lr + 1, dtype=float) / lr
                for i in range(k):
                    br = [binom_pmf(lr, seen[i, j]) for j in range(k)]
                    f = np.asarray(self.fn(a[:, None], tj[i][None, :]), dtype=float)
                    f = np.broadcast_to(f, (lr + 1, lp + 1))
                    lam_i = float(br[i] @ f @ bp[i])
                    dfc = np.array([0.0 if j == i else float(
                        br[j] @ np.maximum(tj[j][None, :] - a[:, None], 0.0) @ bp[j])
                        for j in range(k)])
                    tot = dfc.sum()
                    row = dfc / tot if tot > 0 else np.where(np.arange(k) == i, 0.0,
                                                             1.0 / (k - 1))
                    lam[i] += wp * wr * lam_i
                    pi[i] += wp * wr * row
        wsum = sum(wp for lp, wp in RateRHS._lengths(self.mu_p * self.eps * t, self.hp)
                   if lp > 0) * sum(wr for lr, wr in RateRHS._lengths(
                       self.mu_r * self.eps * t, self.hr) if lr > 0)
        if wsum > 0:
            pi /= wsum
        return lam, pi

    def __call__(self, t: float, y: np.ndarray) -> np.ndarray:
        k = self.k
        x = np.clip(y[:k], 0.0, 1.0)
        lam, pi = self.rates(t, x, y[k:2 * k])
        out = x * lam
        dx = self.eps * (out @ pi - out)
        return np.concatenate([dx, x, [self.n * self.eps * out.sum()]])


def rate_k(sc: Scenario, om: ObservationModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Integrate the K-task rate equation (method of steps as :func:`rate`); return a time
    grid (s), the shares ``(T, K)`` and the cumulative expected switches."""
    rhs = RateRHSK(sc, om)
    k = rhs.k
    x0 = initial_task_counts(sc) / sc.robots.count
    y0 = np.concatenate([x0, np.zeros(k), [0.0]])
    t, ys = integrate_rate(rhs, y0, float(sc.run.duration), om.interval_mean)
    return t, ys[:, :k], ys[:, 2 * k]


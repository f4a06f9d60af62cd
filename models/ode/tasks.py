"""More than two tasks at the mean-field level: the own-count chain (docs/explanation/
mean-field.md, "More than two tasks"). The two-task chain's state grows as H^(2(K-1)) with K
types, so for K > 2 the state per task is the robots on it over their own colour's puck and
robot counts, with a split closure for where a leaver goes and with which counts.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy.special import gammaln

from lmms import rule
from lmms.models.common import (
    ObservationModel,
    initial_task_counts,
    misclassify_probability,
    observed_shares,
    puck_fractions_at,
)
from lmms.models.ode.tables import fill_matrix
from lmms.models.ode.urn import push_poly, urn_repeat
from lmms.scenario import Scenario

# K > 2 tasks: the mean-field chain over the own type's counts (default)
#
# The K = 2 chain's state per robot is (task s, own-colour puck count, own-colour robot
# count); a robot's leave decision needs nothing else (the rule is of its own task's shares).
# For K > 2 the same state is kept per task - ``w[s, a_p, a_r]``, the mass of robots on s
# with a_p entries of colour s in the puck history and a_r in the robot history - and each
# step is an observation as at K = 2 (urn pushes of the own colour with the current shares;
# filling histories take their expected entries), then the decision: mass ``w f_s`` leaves s.
# What the state cannot say is a leaver's counts of the task it goes to. The closure: the
# ``L - a`` other entries of its histories are split among the other types binomially with
# their shares over the history's span (the puck shares, and the robot shares seen), and the
# destination j is taken with probability proportional to j's deficit ``max(T_j - R_j, 0)``
# *of those counts* - so the arriving mass lands on j's grid where j's deficit was large, as
# at K = 2 (where the split is exact: b = L - a, and this is the K = 2 chain without its
# FIFO-aware drift). The deficits' normaliser sums the other tasks' expected deficits given
# ``a``. Given up: the counts of the non-own, non-destination types are not carried (each
# decision re-draws them binomially), the FIFO-aware drop (the urn's exponential memory),
# and, as at K = 2, spatial and finite-N correlations. Swarm events are refused.



def split_matrix(h: int, length: int, q: float) -> np.ndarray:
    """``B[a, b] = Bin(b; length - a, q)`` for ``a, b = 0..h`` (0 where ``a > length``)."""
    return split_matrices(h, length, np.array([q]))[0]


def split_matrices(h: int, length: int, q: np.ndarray) -> np.ndarray:
    """:func:`split_matrix` for every share of ``q`` ``(P,)`` at once, ``(P, h + 1, h +
    1)``, from the cached log binomial coefficients (one array expression for all)."""
    q = np.clip(np.asarray(q, dtype=np.float64), 0.0, 1.0)
    out = np.zeros((len(q), h + 1, h + 1))
    a = np.arange(min(length, h) + 1)
    n = length - a
    b = np.arange(h + 1)[None, None, :]
    inner = (q > 0.0) & (q < 1.0)
    if inner.any():
        qi = q[inner][:, None, None]
        with np.errstate(invalid="ignore", divide="ignore"):
            logp = _log_coef(h)[n][None] + b * np.log(qi) + (n[None, :, None] - b) * \
                np.log1p(-qi)
        out[np.ix_(np.flatnonzero(inner), a)] = np.where(b <= n[None, :, None],
                                                         np.exp(logp), 0.0)
    for i in np.flatnonzero(q <= 0.0):
        out[i, a, 0] = 1.0
    for i in np.flatnonzero(q >= 1.0):
        out[i, a, n] = 1.0
    return out


@lru_cache(maxsize=64)
def _log_coef(h: int) -> np.ndarray:
    """``log C(n, k)`` for ``n, k = 0..h`` (``-inf`` for ``k > n``)."""
    n = np.arange(h + 1)[:, None]
    k = np.arange(h + 1)[None, :]
    with np.errstate(invalid="ignore"):
        c = gammaln(n + 1) - gammaln(k + 1) - gammaln(np.maximum(n - k, 0) + 1)
    return np.where(k <= n, c, -np.inf)


class MeanFieldK:
    """The K-task own-count chain (section comment above); :meth:`run` returns the step
    times (s), the shares ``(steps + 1, K)`` and the cumulative expected switches."""

    def __init__(self, sc: Scenario, om: ObservationModel) -> None:
        self.sc, self.k, self.n = sc, sc.n_tasks, sc.robots.count
        self.hp, self.hr = sc.controller.puck_history, sc.controller.robot_history
        self.tau = om.interval_mean
        self.mu_p = om.pucks_mean
        self.mu_r = om.robots_mean if self.n > 1 else 0.0
        self.mis = misclassify_probability(sc)
        self.fn = rule.get_rule(sc.controller.rule)
        self.w_task = np.asarray(sc.tasks.task_weights(), dtype=float)
        self.uniform = rule.is_uniform(self.w_task)
        self.steps = int(math.floor(sc.run.duration / self.tau + 1e-9))
        self.t_grid = np.arange(self.steps + 1) * self.tau
        self.p_now = observed_shares(puck_fractions_at(sc, self.t_grid), self.mis)
        self.cond = om.conditional
        c_p = c_r = 0.0
        if self.cond:
            # the own type's recorded share per task (diagonal of the task-conditional model)
            self.bias = float(om.robots_own_bias)
            true = puck_fractions_at(sc, self.t_grid)
            own = np.empty_like(true)
            for row in np.unique(true, axis=0):
                at = (true == row).all(axis=1)
                for t in range(self.k):
                    m = om.puck_means(row, t)
                    own[at, t] = observed_shares(m / m.sum(), self.mis)[t] if m.sum() > 0 \
                        else 0.0
            self.p_own = own
            c_p = urn_repeat(om.repeat_chain("pucks", self.hp))
            c_r = urn_repeat(om.repeat_chain("robots", self.hr))
        else:
            self.p_own = self.p_now
        self.cp = push_poly(self.hp, self.mu_p, c_p) if self.mu_p > 0 else None
        self.cr = push_poly(self.hr, self.mu_r, c_r) if self.mu_r > 0 else None
        self.span_p = self.hp / self.mu_p if self.mu_p > 0 else math.inf
        self.span_r = self.hr / self.mu_r if self.mu_r > 0 else math.inf

    def seen(self, x: np.ndarray) -> np.ndarray:
        """``(K, K)``: share of task j among the others, as recorded by a robot on task s."""
        n, k = self.n, self.k
        if n < 2:
            return np.zeros((k, k))
        if self.cond:  # the observer's own task weighted by robots_own_bias
            cnt = np.clip(n * x[None, :] - np.eye(k), 0.0, None)
            cnt = cnt * np.where(np.eye(k) > 0, self.bias, 1.0)
            tot = cnt.sum(axis=1, keepdims=True)
            return observed_shares(np.divide(cnt, tot, out=np.zeros_like(cnt), where=tot > 0),
                                   self.mis)
        return observed_shares(np.clip((n * x[None, :] - np.eye(k)) / (n - 1), 0.0, 1.0),
                               self.mis)

    def target(self, length: int, j: int, p_bar: np.ndarray) -> np.ndarray:
        """``T_j(b)``, ``b = 0..H_p`` (0 past ``length``), weights by the marginal closure."""
        b = np.arange(self.hp + 1, dtype=float)
        if self.uniform:
            t = b / length
        else:
            rest, wr = np.delete(p_bar, j), np.delete(self.w_task, j)
            wbar = float(np.dot(wr, rest) / rest.sum()) if rest.sum() > 0 else float(wr.mean())
            num = self.w_task[j] * b
            den = num + wbar * (length - b)
            t = np.divide(num, den, out=np.zeros_like(num), where=den > 0)
        return np.where(b <= length, t, 0.0)

    @staticmethod
    def _window(values: list[np.ndarray], span: float) -> np.ndarray:
        """Mean of the last ``span`` (observations) entries of ``values``."""
        m = max(1, min(len(values), int(round(span)) if math.isfinite(span) else len(values)))
        return np.mean(values[-m:], axis=0)

    def run(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k, hp, hr = self.k, self.hp, self.hr
        x0 = initial_task_counts(self.sc) / self.n
        w = np.zeros((k, hp + 1, hr + 1))
        w[:, 0, 0] = x0
        xs, cums = [x0.copy()], [0.0]
        seen_hist: list[np.ndarray] = []
        p_hist: list[np.ndarray] = []
        lp = lr = 0
        cum = 0.0
        ap = np.arange(hp + 1, dtype=float)
        for j in range(1, self.steps + 1):
            x = xs[-1]
            q_p = self.p_own[j]
            seen = self.seen(x)
            p_hist.append(self.p_now[j])
            seen_hist.append(seen)
            lp_new = min(hp, round(j * self.mu_p))
            lr_new = min(hr, round(j * self.mu_r))
            for s in range(k):
                if lp == hp and self.cp is not None:
                    w[s] = np.tensordot(q_p[s] ** np.arange(len(self.cp)), self.cp, 1) @ w[s]
                elif lp_new > lp:
                    w[s] = fill_matrix(hp, lp_new - lp, q_p[s]) @ w[s]
                if lr == hr and self.cr is not None:
                    m_r = np.tensordot(seen[s, s] ** np.arange(len(self.cr)), self.cr, 1)
                    w[s] = w[s] @ m_r.T
                elif lr_new > lr:
                    w[s] = w[s] @ fill_matrix(hr, lr_new - lr, seen[s, s]).T
            lp, lr = lp_new, lr_new
            if lp > 0 and lr > 0:
                p_bar = self._window(p_hist, self.span_p)
                s_bar = self._window(seen_hist, self.span_r)
                ar = np.arange(hr + 1, dtype=float) / lr
                valid = (ap[:, None] <= lp) & (ar[None, :] <= 1.0)
                tj = [self.target(lp, i, p_bar) for i in range(k)]
                g = [np.where(valid, np.maximum(tj[i][:, None] - ar[None, :], 0.0), 0.0)
                     for i in range(k)]
                arrive = np.zeros_like(w)
                rest_p = np.maximum(1.0 - p_bar, 1e-12)
                rest_r = np.maximum(1.0 - np.diag(s_bar), 1e-12)
                pairs = [(s, i) for s in range(k) for i in range(k) if i != s]
                bp_all = split_matrices(hp, lp, [p_bar[i] / rest_p[s] for s, i in pairs])
                br_all = split_matrices(hr, lr, [s_bar[s, i] / rest_r[s] for s, i in pairs])
                for s in range(k):
                    f = np.asarray(self.fn(ar[None, :], tj[s][:, None]), dtype=float)
                    leave = w[s] * np.where(valid, np.broadcast_to(f, w[s].shape), 0.0)
                    w[s] -= leave
                    cum += self.n * float(leave.sum())
                    others = [i for i in range(k) if i != s]
                    bp = {i: bp_all[pairs.index((s, i))] for i in others}
                    br = {i: br_all[pairs.index((s, i))] for i in others}
                    e = {i: bp[i] @ g[i] @ br[i].T for i in others}
                    tot = sum(e.values())
                    ok = tot > 1e-15
                    m = np.divide(leave, tot, out=np.zeros_like(leave), where=ok)
                    flat = np.where(ok, 0.0, leave) / (k - 1)
                    for i in others:
                        arrive[i] += g[i] * (bp[i].T @ m @ br[i])
                        if flat.any():
                            arrive[i] += bp[i].T @ flat @ br[i]
                w += arrive
            total = float(w.sum())
            if total > 0:
                w /= total
            xs.append(w.sum(axis=(1, 2)))
            cums.append(cum)
        return self.t_grid, np.asarray(xs), np.asarray(cums)

"""The mean-field chain for two tasks: the master equation of one robot's task and history
contents under the slot closure, advanced one observation (``tau`` seconds) at a time
(docs/explanation/mean-field.md, "The chain").

State, per cohort (:class:`Cohort`): the joint mass ``w[row, k_p, k_r]`` of the task rows
(``2 E``: task 0 "red" and 1 "green" of each of ``E`` copies; ``E = 1`` except in the
linear-noise runs, :mod:`lmms.models.ode.lna`) over a common window ``[lo, hi)`` of both red
counts, and the slot block ``z`` (:mod:`lmms.models.ode.slots`) of both histories: rows
``0 .. 2E - 1`` the puck history, ``2E .. 4E - 1`` the robot history of the same task rows.
A step is: the pushes of both histories (one block, the joint mass moved by the product of
their transitions, which commute: they act on different counts), the decisions (mass ``f_s
w`` moves to the other task, each cell's slot profile with it), renormalisation and the
trim of the window.
"""

from __future__ import annotations

import math

import numpy as np

from lmms.models.common import (
    ObservationModel,
    chain_inflation,
    chain_repeat,
    initial_red_count,
    misclassify_probability,
    observed_share,
    puck_fractions_at,
)
from lmms.models.ode import slots
from lmms.models.ode.cohort import Cohort
from lmms.models.ode.tables import rule_kw, rule_tables, schedule_per_step
from lmms.models.ode.urn import urn_repeat
from lmms.scenario import Scenario

#: Mass below which a cell at the edge of the occupied window is dropped (large grids).
TOL = 1e-13
#: On grids of more than :data:`TRIM_CELLS` cells per task the chain computes in float32 and
#: drops edge cells below this mass instead (its rounding noise is ~1e-9): results move by
#: ~1e-6, ~2e-4 at H = 100 (oscillating shares).
TOL32 = 1e-9
TRIM_CELLS = 1000


class SlotChain:
    """The K = 2 mean-field chain (module docstring) of scenario ``sc`` with observation
    model ``om``; :meth:`step` advances it one observation. ``margin``: the most cells a
    window grows by a side per step; ``precise``: float64 (True) or float32 (False; default
    by grid size); ``copies``: independent copies stepped together (the linear-noise runs).

    ``n`` is the expected alive count, ``pucks`` the puck count, ``n_red`` the red share of
    the alive robots (per copy), ``n_list`` / ``csum`` its values after every step and their
    running sums, ``cum`` the expected switches so far. ``kappa`` and ``drift`` are the
    others' spread and the robot history's drift inflation (docs, approximation (b)); a
    ``field`` (per copy) replaces the red share the robots see.
    """

    def __init__(self, sc: Scenario, om: ObservationModel, margin: int = 3,
                 precise: bool | None = None, copies: int = 1) -> None:
        self.sc, self.om0, self.margin, self.copies = sc, om, margin, copies
        n = self.n = sc.robots.count
        self.pucks = int(sc.pucks.count)
        hp, hr = self.hp, self.hr = sc.controller.puck_history, sc.controller.robot_history
        self.h = max(hp, hr)
        self.trim = (hp + 1) * (hr + 1) > TRIM_CELLS
        large = self.trim if precise is None else not precise
        self.dtype = np.float32 if large else np.float64
        self.tol = TOL32 if large else TOL
        self.mis = misclassify_probability(sc)
        self.tau = om.interval_mean
        self.steps = int(math.floor(sc.run.duration / self.tau + 1e-9))
        self.t_grid = np.arange(self.steps + 1) * self.tau
        s = self.rows = 2 * copies                           # task rows
        self.partner = np.arange(s) ^ 1                      # the other task of the same copy
        self.partner_z = np.concatenate([self.partner, s + self.partner])
        self.rule_kw = rule_kw(sc)
        self.cond = om.conditional
        self.kappa = 0.0
        self.drift = 1.0
        self.field: np.ndarray | None = None
        self._tables: dict[tuple, np.ndarray] = {}
        self._bounds: dict[tuple, slots.Bounds] = {}
        self.set_density(om, 0)
        n_red = initial_red_count(sc) / n
        self.n_red = np.full(copies, n_red)
        self.cohorts = [Cohort(n, n_red, 0, copies, self.h, self.dtype)]
        self.n_list = [n_red]
        self.csum = [0.0, n_red]
        self.cum = self.cum_prev = 0.0

    # -- rates -------------------------------------------------------------------------------

    def set_density(self, om: ObservationModel, j: int) -> None:
        """Entry rates and sub-step weights for the observation model ``om`` (the initial one
        or one rescaled by :func:`~lmms.models.common.density_scaled`), in force from step
        ``j + 1`` on; the puck share per step from there."""
        n = self.n
        self.om_cur = om
        self.mu_p = om.pucks_mean
        self.mu_r = om.robots_mean if n > 1 else 0.0
        # observations a full history spans (the age of its oldest entry)
        self.span_p = self.hp / self.mu_p if self.mu_p > 0 else math.inf
        self.span_r = self.hr / self.mu_r if self.mu_r > 0 else math.inf
        if not hasattr(self, "qp_new"):
            self.qp_new = observed_share(schedule_per_step(self.sc, self.t_grid, 0.0)[0],
                                         self.mis)
        self.inv = 1.0 / (n - 1) if n > 1 else 0.0
        c_r = om.repeat_chain("robots", self.hr) if self.cond else 0.0
        if self.drift > 1.0:   # the others' drift spreads the robot history more
            c_r = chain_repeat(chain_inflation(c_r, self.hr) * self.drift, self.hr)
        self.rep_r = urn_repeat(c_r)
        self.rep_p = urn_repeat(om.repeat_chain("pucks", self.hp)) if self.cond else 0.0
        if self.cond:
            self._set_conditional_pucks(j)
        else:
            self._set_rates(np.array([self.mu_p, self.mu_p]))

    def _set_rates(self, mu_tasks: np.ndarray) -> None:
        """Per block row: the entries per observation (puck rows ``mu_tasks`` per task, robot
        rows ``mu_r``), their sub-step weights, repeat probabilities and history lengths."""
        r = self.rows
        mu = np.concatenate([np.tile(mu_tasks, r // len(mu_tasks)), np.full(r, self.mu_r)])
        self.k_p = slots.substeps(float(mu_tasks.max())) if mu_tasks.max() > 0 else 0
        self.k_r = slots.substeps(self.mu_r) if self.mu_r > 0 else 0
        k_max = max(self.k_p, self.k_r, 1)
        wts = slots.substep_weights(mu, k_max).astype(self.dtype)
        self.sub = wts[:, :, :, None, None]          # (K, 3, R, 1, 1) for the blocks
        self.sub_w = wts[:, :, :, None]              # (K, 3, R, 1) for the coefficients
        rep = np.concatenate([np.full(r, self.rep_p),
                              np.broadcast_to(np.asarray(self.rep_r, dtype=float), (r,))])
        self.rep = rep.astype(self.dtype)[:, None] if rep.any() else None
        self.h_rows = np.concatenate([np.full(r, self.hp), np.full(r, self.hr)])
        self.grow_p = min(self.k_p, self.margin)
        self.grow_r = min(self.k_r, self.margin)

    def _set_conditional_pucks(self, j: int) -> None:
        """Task-conditional model: per task the puck entries per observation at the current
        phase's share and the red share a robot on it records at every step."""
        q_now = float(puck_fractions_at(self.sc, self.t_grid[j:j + 1])[0, 0])
        self.phase_now = q_now
        om = self.om_cur
        mus, qps = [], []
        for task in (0, 1):
            def recorded(q: float, task: int = task) -> float:
                m = om.puck_means(np.array([q, 1.0 - q]), task)
                return observed_share(float(m[0] / m.sum()) if m.sum() > 0 else 0.0, self.mis)
            mus.append(float(om.puck_means(np.array([q_now, 1.0 - q_now]), task).sum()))
            qps.append(schedule_per_step(self.sc, self.t_grid, 0.0, recorded)[0])
        self.qp_task = np.stack(qps, axis=1)         # (steps + 1, 2)
        self._set_rates(np.array(mus))

    def seen(self, x: float) -> tuple[float, float]:
        """Red share recorded for the others by a red / a green robot at mean share ``x`` of
        the ``n`` alive robots: the others' red count given the observer's task is ``N x - 1
        + kappa (1 - x)`` for a red observer and ``N x - kappa x`` for a green one (docs,
        approximation (b)); misreported colours and the own-task bias included."""
        n, inv, kap = self.n, self.inv, self.kappa
        if n <= 1:
            return 0.0, 0.0
        if self.cond:  # own-task robots weighted by robots_own_bias
            b = float(self.om0.robots_own_bias)
            red, green = max(n * x, 0.0), max(n * (1.0 - x), 0.0)
            own_r = b * max(red - 1.0 + kap * (1.0 - x), 0.0)
            oth_r = max(green - kap * (1.0 - x), 0.0)
            own_g = b * max(green - 1.0 + kap * x, 0.0)
            oth_g = max(red - kap * x, 0.0)
            q_red = own_r / (own_r + oth_r) if own_r + oth_r > 0 else 0.0
            q_green = oth_g / (oth_g + own_g) if oth_g + own_g > 0 else 0.0
            return observed_share(q_red, self.mis), observed_share(q_green, self.mis)
        q_red = min(max((n * x - 1.0 + kap * (1.0 - x)) * inv, 0.0), 1.0)
        q_green = min(max((n * x - kap * x) * inv, 0.0), 1.0)
        return observed_share(q_red, self.mis), observed_share(q_green, self.mis)

    def _entry_shares(self, j: int) -> np.ndarray:
        """``(R, 1)``: the red share of a new entry per block row at step ``j``."""
        x = self.n_red if self.field is None else self.field
        robots = np.array([self.seen(float(v)) for v in x]).ravel()
        pucks = np.tile(self.qp_task[j] if self.cond else np.full(2, self.qp_new[j]),
                        self.copies)
        return np.concatenate([pucks, robots]).astype(self.dtype)[:, None]

    # -- the step ----------------------------------------------------------------------------

    def step(self, j: int) -> None:
        """Observation ``j`` (``j = 1..steps``, at ``j tau`` seconds): all robots observe."""
        if self.cond and float(puck_fractions_at(self.sc, self.t_grid[j:j + 1])[0, 0]) != \
                self.phase_now:   # a puck-share change: the entry rates per task change
            self._set_conditional_pucks(j)
        q = self._entry_shares(j)
        self.cum_prev = self.cum
        s = self.rows
        for c in self.cohorts:
            lp, lr = c.lengths(j, self.hp, self.hr, self.mu_p, self.mu_r)
            full_p, full_r = c.lp == self.hp, c.lr == self.hr
            if full_p and full_r:
                self._pushes(c, q, slice(0, 2 * s), True, True)
            else:
                for pucks, full, new, old in ((True, full_p, lp, c.lp), (False, full_r, lr,
                                                                        c.lr)):
                    rows = slice(0, s) if pucks else slice(s, 2 * s)
                    if full:
                        self._pushes(c, q, rows, pucks, not pucks)
                    elif new > old:
                        self._fill(c, q, rows, pucks, new - old)
            c.lp, c.lr = lp, lr
            self._decide(c)
        self._normalise()

    def _pad(self, c: Cohort, below: int, above: int) -> None:
        """Grow cohort ``c``'s window by up to ``below`` / ``above`` cells (within the grid)."""
        lo, hi = max(c.lo - below, 0), min(c.hi + above, self.h + 1)
        if lo == c.lo and hi == c.hi:
            return
        a, n = c.lo - lo, hi - lo
        w = np.zeros((c.w.shape[0], n, n), dtype=self.dtype)
        w[:, a:a + c.hi - c.lo, a:a + c.hi - c.lo] = c.w
        z = np.zeros((c.z.shape[0], n, c.z.shape[2]), dtype=self.dtype)
        z[:, a:a + c.hi - c.lo] = c.z
        c.w, c.z, c.lo, c.hi = w, z, lo, hi

    def _bounds_for(self, c: Cohort, rows: slice) -> slots.Bounds:
        key = (c.lo, c.hi, rows.start, rows.stop)
        b = self._bounds.get(key)
        if b is None:
            b = self._bounds[key] = slots.Bounds(c.lo, c.hi - c.lo, self.h_rows[rows],
                                                 self.dtype, self.h)
        return b

    def _pushes(self, c: Cohort, q: np.ndarray, rows: slice, pucks: bool, robots: bool
                ) -> None:
        """One observation's pushes into the full histories of ``rows`` (both histories, or
        one of them) of cohort ``c``; the joint mass follows (dense operators on small
        windows, tridiagonal sweeps on large ones)."""
        k_p, k_r = (self.k_p if pucks else 0), (self.k_r if robots else 0)
        if k_p == k_r == 0:
            return
        grow = max(self.grow_p if pucks else 0, self.grow_r if robots else 0)
        self._pad(c, grow, grow)
        s = self.rows
        n = c.hi - c.lo
        b = self._bounds_for(c, rows)
        z, qr = c.z[rows], q[rows]
        rep = None if self.rep is None else self.rep[rows]
        sub, sub_w = self.sub[:, :, rows], self.sub_w[:, :, rows]
        dense = n <= slots.DENSE_MAX
        op = None
        w = c.w
        both = pucks and robots
        for k in range(max(k_p, k_r)):
            if both and k == min(k_p, k_r):   # one history has no more sub-steps
                z, op, w = self._one_history(c, z, op, w, k_p > k_r, rows, dense)
                rows = slice(0, s) if k_p > k_r else slice(s, 2 * s)
                pucks, robots = k_p > k_r, k_r > k_p
                b = self._bounds_for(c, rows)
                qr = q[rows]
                rep = None if self.rep is None else self.rep[rows]
                sub, sub_w = self.sub[:, :, rows], self.sub_w[:, :, rows]
                both = False
            z1, co1 = slots.push(z, b, qr, rep)
            z2, co2 = slots.push(z1, b, qr, rep)
            a0, a1, a2 = sub[k]
            z = _mix(z, z1, z2, a0, a1, a2)
            if dense:
                t1, t2 = slots.dense(co1), slots.dense(co2)
                sk = a1 * t1 + a2 * np.matmul(t2, t1)
                sk.reshape(len(sk), n * n)[:, ::n + 1] += a0[:, :, 0]
                op = sk if op is None else np.matmul(sk, op)
                continue
            b0, b1, b2 = sub_w[k]
            for axis, on, lo_r in ((1, pucks and k < k_p, 0), (2, robots and k < k_r,
                                                                 s if pucks else 0)):
                if not on:
                    continue
                sel = slice(lo_r, lo_r + s)
                c1 = tuple(x[sel] for x in co1)
                c2 = tuple(x[sel] for x in co2)
                w1 = slots.tri(w, c1, axis)
                w2 = slots.tri(w1, c2, axis)
                w = _mix(w, w1, w2, b0[sel][:, :, None], b1[sel][:, :, None],
                         b2[sel][:, :, None])
        c.z[rows] = z
        if dense:
            w = self._apply_ops(w, op, pucks, robots)
        c.w = w

    def _apply_ops(self, w: np.ndarray, op: np.ndarray, pucks: bool, robots: bool
                   ) -> np.ndarray:
        """The joint mass moved by the step operators ``op`` of the puck rows (from the
        left) and of the robot rows (from the right) of a block."""
        s = self.rows
        if pucks:
            w = np.matmul(op[:s], w)
        if robots:
            w = np.matmul(w, op[-s:].transpose(0, 2, 1))
        return w

    def _one_history(self, c: Cohort, z: np.ndarray, op: np.ndarray | None, w: np.ndarray,
                     keep_pucks: bool, rows: slice, dense: bool
                     ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        """Both histories' block ``z`` (rows ``rows``) after their common sub-steps: store
        the history that is done, move the joint mass by its operators (dense mode), and
        return the block, operators and joint mass of the one that goes on."""
        s = self.rows
        done, going = (slice(s, 2 * s), slice(0, s)) if keep_pucks else \
            (slice(0, s), slice(s, 2 * s))
        c.z[done] = z[done]
        if dense:
            w = self._apply_ops(w, op[done], not keep_pucks, keep_pucks)
            op = op[going]
        return z[going], op, w

    def _fill(self, c: Cohort, q: np.ndarray, rows: slice, pucks: bool, count: int) -> None:
        """``count`` entries into the filling history of ``rows`` of cohort ``c``."""
        self._pad(c, 0, count)
        z, f = slots.fill(c.z[rows], count, q[rows])
        c.z[rows] = z
        c.w = np.matmul(f, c.w) if pucks else np.matmul(c.w, f.transpose(0, 2, 1))

    def _table(self, c: Cohort) -> np.ndarray:
        key = (c.lp, c.lr, c.lo, c.hi)
        tab = self._tables.get(key)
        if tab is None:
            full = np.zeros((2, self.h + 1, self.h + 1))
            full[:, :self.hp + 1, :self.hr + 1] = rule_tables(self.hr, c.lr, self.hp, c.lp,
                                                              self.rule_kw)
            tab = np.tile(full[:, c.lo:c.hi, c.lo:c.hi], (self.copies, 1, 1))
            tab = self._tables[key] = tab.astype(self.dtype)
        return tab

    def _decide(self, c: Cohort) -> None:
        """Decisions: mass ``f_s w`` moves to the other task, each marginal cell's slot
        profile by the share of its mass moved; the cohort's expected robots times the moved
        mass is its expected number of switches this step."""
        w = c.w
        out = w * self._table(c)
        mass = np.concatenate([w.sum(axis=2), w.sum(axis=1)])
        moved = np.concatenate([out.sum(axis=2), out.sum(axis=1)])
        frac = np.divide(moved, mass, out=np.zeros_like(mass), where=mass > 1e-30)
        mv = c.z * frac[:, :, None]
        c.z -= mv
        c.z += mv[self.partner_z]
        w -= out
        w += out[self.partner]
        if self.copies == 1:
            self.cum += c.weight * float(out.sum(dtype=np.float64))

    def _normalise(self) -> None:
        """Trim each cohort's window to where the mass is (large grids), renormalise each
        copy, refresh the slot blocks' mass column, record the red share."""
        s = self.rows
        h = self.h
        for c in self.cohorts:
            w = c.w
            if self.trim:
                marg = w.sum(axis=(0, 2)) + w.sum(axis=(0, 1))
                nz = np.flatnonzero(marg > self.tol)
                if len(nz) and (nz[0] > 0 or nz[-1] + 1 < c.hi - c.lo):
                    a, b = int(nz[0]), int(nz[-1]) + 1
                    w = w[:, a:b, a:b]
                    c.z = c.z[:, a:b]
                    c.lo, c.hi = c.lo + a, c.lo + b
            per = w.reshape(self.copies, 2, -1).sum(axis=2, dtype=np.float64)   # (E, 2)
            total = per.sum(axis=1)
            c.n_red = per[:, 0] / total
            if np.any(np.abs(total - 1.0) > 1e-12):
                scale = np.repeat(1.0 / total, 2).astype(self.dtype)
                w = w * scale[:, None, None]
                c.z = c.z * np.tile(scale, 2)[:, None, None]
            c.w = w
            c.z[:s, :, h] = w.sum(axis=2)
            c.z[s:, :, h] = w.sum(axis=1)
        self.n_red = self.red_share()
        if self.copies == 1:
            n_red = float(self.n_red[0])
            self.n_list.append(n_red)
            self.csum.append(self.csum[-1] + n_red)

    def red_share(self) -> np.ndarray:
        """Red share of the alive robots per copy (0 when none is)."""
        if len(self.cohorts) == 1:
            return self.cohorts[0].n_red
        total = sum(c.weight for c in self.cohorts)
        if total <= 0:
            return np.zeros(self.copies)
        return sum(c.weight * c.n_red for c in self.cohorts) / total

    # -- fast-forward --------------------------------------------------------------------------

    def settled(self) -> bool:
        """Whether every cohort's histories are full (a fixed point of the step is then one
        of the chain)."""
        return all(c.lp == self.hp and c.lr == self.hr for c in self.cohorts)

    def fast_forward(self, steps: int) -> None:
        """Repeat the state (at its fixed point) for ``steps`` more observations: the red
        share is recorded again, the switches go on at the last step's rate."""
        n = self.n_list[-1]
        rate = self.cum - self.cum_prev
        self.n_list.extend([n] * steps)
        self.csum.extend((self.csum[-1] + n * np.arange(1, steps + 1)).tolist())
        self.cum += rate * steps
        self.cum_prev = self.cum - rate


def _mix(w: np.ndarray, w1: np.ndarray, w2: np.ndarray, b0: np.ndarray, b1: np.ndarray,
         b2: np.ndarray) -> np.ndarray:
    """``b0 w + b1 w1 + b2 w2`` with weights that broadcast against ``w`` (per row)."""
    out = b0 * w
    w1 = w1 * b1
    out += w1
    np.multiply(w2, b2, out=w1)
    out += w1
    return out

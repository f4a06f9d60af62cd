"""The mean-field chain for K > 2 tasks under the slot closure (docs/explanation/
mean-field.md, "More than two tasks").

The two-task chain's state grows as H^(2(K-1)) with K types, so the state per task row ``s``
is the robots on ``s`` over their own colour's puck and robot counts, each history with its
slot profile of the own colour (:mod:`lmms.models.ode.slots`): the pushes are the two-task
chain's with "red" read as "own colour" (the puck share of type ``s``, the share of task
``s`` among the others a robot on ``s`` sees), one block for all rows. The decision: mass
``f_s w`` leaves ``s``; where it goes and with which counts is the split closure of the
urn chain (:mod:`lmms.models.ode.tasks`): the ``L - a`` entries of other colours are split
binomially among the other types with their shares over the history's span, and the
destination ``j`` is taken in proportion to its deficit ``max(T_j - R_j, 0)`` of those
counts. The arriving robot's slots: a slot of the leaver that was not of colour ``s`` (``1 -
m_i`` of it, ``m_i`` the slot's own-colour mean in its cell) is of colour ``j`` with the
split's share ``b / (L - a)`` given the ``b`` entries of colour ``j`` it arrives with, so the
slot profiles stay consistent with the counts. At K = 2 the split is exact (``b = L - a``)
and this is the two-task chain with ``coupling="fixed"`` (tests/test_ode_tasks.py checks
it). The others' spread per task comes from each task's two-task chain against the rest
(:func:`run_chain_k`). Swarm events act on the cohorts as at K = 2 (:func:`apply_event_k`).
"""

from __future__ import annotations

import math

import numpy as np

from lmms import rule
from lmms.models.common import (
    ObservationModel,
    chain_inflation,
    chain_repeat,
    density_scaled,
    initial_task_counts,
    misclassify_probability,
    observed_shares,
    puck_fractions_at,
    schedule_phases,
)
from lmms.models.ode.chain import TOL, SlotChain
from lmms.models.ode.cohort import Cohort
from lmms.models.ode.events import Mark, expected_failures, whole
from lmms.models.ode.run import drive, pending_events
from lmms.models.ode.tasks import split_matrices
from lmms.models.ode.urn import urn_repeat
from lmms.scenario import RANDOM_TASK, AddRobots, Event, FailRobots, Scenario, SetPuckCount


class SlotChainK(SlotChain):
    """The K-task slot chain (module docstring) of scenario ``sc`` with observation model
    ``om``, one copy, on the full count grid (the split sends mass to any count).
    ``x`` is the share of the alive robots per task, ``xs`` its values after every step."""

    def __init__(self, sc: Scenario, om: ObservationModel, margin: int = 3) -> None:
        self.sc, self.om0, self.margin, self.copies = sc, om, margin, 1
        self.k = k = sc.n_tasks
        self.n = sc.robots.count
        self.pucks = int(sc.pucks.count)
        hp, hr = self.hp, self.hr = sc.controller.puck_history, sc.controller.robot_history
        self.h = max(hp, hr)
        self.trim = False
        self.dtype = np.float64
        self.tol = TOL
        self.mis = misclassify_probability(sc)
        self.tau = om.interval_mean
        self.steps = int(math.floor(sc.run.duration / self.tau + 1e-9))
        self.t_grid = np.arange(self.steps + 1) * self.tau
        self.rows = k
        self.fn = rule.get_rule(sc.controller.rule)
        self.w_task = np.asarray(sc.tasks.task_weights(), dtype=float)
        self.uniform = rule.is_uniform(self.w_task)
        self.p_now = observed_shares(puck_fractions_at(sc, self.t_grid), self.mis)
        self.cond = False             # the base step's per-phase rates: not used here
        self.conditional = om.conditional
        # the others' spread per task and the robot history's drift inflation (docs,
        # approximation (b)); set by run_chain_k from each task's two-task estimate
        self.kappa = np.zeros(k)
        self.drift = np.ones(k)
        self.field = None
        self._tables, self._bounds = {}, {}
        self.set_density(om, 0)
        x0 = initial_task_counts(sc) / self.n
        c = Cohort.of_masses(self.n, x0, 0, self.h, self.dtype)
        self._pad(c, 0, self.h)
        self.cohorts = [c]
        self.x = x0.astype(float)
        self.xs = [self.x.copy()]
        self.p_hist: list[np.ndarray] = []
        self.seen_hist: list[np.ndarray] = []
        self.cum = self.cum_prev = 0.0

    def set_density(self, om: ObservationModel, j: int) -> None:
        """Entry rates, sub-step weights and the own colour's recorded puck share per step
        for the observation model ``om``, from step ``j + 1`` on."""
        self.om_cur = om
        self.mu_p = om.pucks_mean
        self.mu_r = om.robots_mean if self.n > 1 else 0.0
        self.span_p = self.hp / self.mu_p if self.mu_p > 0 else math.inf
        self.span_r = self.hr / self.mu_r if self.mu_r > 0 else math.inf
        self.rep_p = self.rep_r = 0.0
        if self.conditional:
            # the own type's recorded share per task (diagonal of the task-conditional model)
            self.bias = float(om.robots_own_bias)
            true = puck_fractions_at(self.sc, self.t_grid)
            own = np.empty_like(true)
            for row in np.unique(true, axis=0):
                at = (true == row).all(axis=1)
                for t in range(self.k):
                    m = om.puck_means(row, t)
                    own[at, t] = observed_shares(m / m.sum(), self.mis)[t] if m.sum() > 0 \
                        else 0.0
            if hasattr(self, "p_own"):
                self.p_own[j:] = own[j:]
            else:
                self.p_own = own
            self.rep_p = urn_repeat(om.repeat_chain("pucks", self.hp))
        else:
            self.p_own = self.p_now
        c_r = om.repeat_chain("robots", self.hr) if self.conditional else 0.0
        self.rep_r = np.array([urn_repeat(chain_repeat(chain_inflation(c_r, self.hr) * d,
                                                       self.hr)) if d > 1.0 else
                               urn_repeat(c_r) for d in self.drift])
        self._set_rates(np.full(self.k, self.mu_p))

    def seen_k(self, x: np.ndarray) -> np.ndarray:
        """``(K, K)``: share of task j among the others, as recorded by a robot on task s."""
        n, k = self.n, self.k
        if n < 2:
            return np.zeros((k, k))
        # the others on each task j given the observer's task s: N x_j - [j = s] plus the
        # spread's offset kappa_s ([j = s] - x_j) (rows still sum to N - 1)
        eye = np.eye(k)
        cnt = n * x[None, :] - eye + self.kappa[:, None] * (eye - x[None, :])
        if self.conditional:  # the observer's own task weighted by robots_own_bias
            cnt = np.clip(cnt, 0.0, None) * np.where(eye > 0, self.bias, 1.0)
            tot = cnt.sum(axis=1, keepdims=True)
            return observed_shares(np.divide(cnt, tot, out=np.zeros_like(cnt), where=tot > 0),
                                   self.mis)
        return observed_shares(np.clip(cnt / (n - 1), 0.0, 1.0), self.mis)

    def _entry_shares(self, j: int) -> np.ndarray:
        seen = self.seen_k(self.x)
        self.p_hist.append(self.p_now[j])
        self.seen_hist.append(seen)
        return np.concatenate([self.p_own[j], np.diag(seen)])[:, None]

    def target(self, length: int, j: int, p_bar: np.ndarray) -> np.ndarray:
        """``T_j(b)``, ``b = 0..H_p`` (0 past ``length``): the share of type ``j`` the rule
        aims at with ``b`` of ``length`` puck entries of that type (weights by the marginal
        closure)."""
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

    def _decide(self, c: Cohort) -> None:
        """Decisions with the split closure (module docstring)."""
        k, hp, hr = self.k, self.hp, self.hr
        lp, lr = c.lp, c.lr
        if lp == 0 or lr == 0:
            return
        w = c.w[:, :hp + 1, :hr + 1]
        zp = c.z[:k, :hp + 1]                    # own-colour puck slots and mass per cell
        zr = c.z[k:, :hr + 1]
        p_bar = self._window(self.p_hist, self.span_p)
        s_bar = self._window(self.seen_hist, self.span_r)
        ap = np.arange(hp + 1, dtype=float)
        ar = np.arange(hr + 1, dtype=float) / lr
        valid = (ap[:, None] <= lp) & (ar[None, :] <= 1.0)
        tj = [self.target(lp, i, p_bar) for i in range(k)]
        g = [np.where(valid, np.maximum(tj[i][:, None] - ar[None, :], 0.0), 0.0)
             for i in range(k)]
        rest_p = np.maximum(1.0 - p_bar, 1e-12)
        rest_r = np.maximum(1.0 - np.diag(s_bar), 1e-12)
        src, dst = self._pairs()
        bp = split_matrices(hp, lp, p_bar[dst] / rest_p[src])          # (P, hp+1, hp+1)
        br = split_matrices(hr, lr, s_bar[src, dst] / rest_r[src])     # (P, hr+1, hr+1)
        gd = np.stack(g)[dst]                                           # (P, hp+1, hr+1)
        # a leaver's slot of another colour, per cell and slot, over the cell's other entries
        q_p = self._others(zp, hp, lp)
        q_r = self._others(zr, hr, lr)
        f = np.asarray(self.fn(ar[None, None, :], np.stack(tj)[:, :, None]), dtype=float)
        leave = w * np.where(valid[None], np.broadcast_to(f, w.shape), 0.0)   # (K, ., .)
        mass_p, mass_r = w.sum(axis=2), w.sum(axis=1)
        fp = np.divide(leave.sum(axis=2), mass_p, out=np.zeros_like(mass_p),
                       where=mass_p > 1e-30)
        fr = np.divide(leave.sum(axis=1), mass_r, out=np.zeros_like(mass_r),
                       where=mass_r > 1e-30)
        # where it goes: in proportion to the deficit of the counts it arrives with
        brt = br.transpose(0, 2, 1)
        tot = np.matmul(np.matmul(bp, gd), brt).reshape(k, k - 1, hp + 1, hr + 1).sum(axis=1)
        ok = tot > 1e-15
        m = np.divide(leave, tot, out=np.zeros_like(leave), where=ok)[src]
        bpt = bp.transpose(0, 2, 1)
        arrive = gd * np.matmul(np.matmul(bpt, m), br)
        a_p = bp * np.matmul(np.matmul(m, br), gd.transpose(0, 2, 1))
        a_r = br * np.matmul(np.matmul(m.transpose(0, 2, 1), bp), gd)
        flat = np.where(ok, 0.0, leave) / (k - 1)
        if flat.any():
            fl = flat[src]
            arrive += np.matmul(np.matmul(bpt, fl), br)
            a_p += bp * fl.sum(axis=2)[:, :, None]
            a_r += br * fl.sum(axis=1)[:, :, None]
        bpos = np.arange(hp + 1, dtype=float)[None, :, None]
        brpos = np.arange(hr + 1, dtype=float)[None, :, None]
        slots_p = bpos * np.matmul(a_p.transpose(0, 2, 1), q_p[src])
        slots_r = brpos * np.matmul(a_r.transpose(0, 2, 1), q_r[src])
        w -= leave
        zp[:, :, :-1] *= (1.0 - fp)[:, :, None]
        zr[:, :, :-1] *= (1.0 - fr)[:, :, None]
        for i in range(k):      # the pairs arriving on i
            sel = dst == i
            w[i] += arrive[sel].sum(axis=0)
            zp[i, :, :-1] += slots_p[sel].sum(axis=0)
            zr[i, :, :-1] += slots_r[sel].sum(axis=0)
        self.cum += c.weight * float(leave.sum())

    def _pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """Source and destination of every ordered pair of distinct tasks, by source."""
        k = self.k
        src = np.repeat(np.arange(k), k - 1)
        dst = np.array([i for s in range(k) for i in range(k) if i != s])
        return src, dst

    @staticmethod
    def _others(z: np.ndarray, h: int, length: int) -> np.ndarray:
        """``(K, h + 1, H)``: per task row, cell ``a`` and slot ``t``, the chance that the
        slot holds another colour, over the cell's other entries ``length - a`` (0 where
        there are none; slots past ``length`` hold nothing)."""
        hh = z.shape[2] - 1
        mass = z[:, :, hh]
        own = np.divide(z[:, :, :hh], mass[:, :, None], out=np.zeros_like(z[:, :, :hh]),
                        where=mass[:, :, None] > 1e-30)
        filled = (np.arange(hh) < length).astype(float)[None, None, :]
        rest = (length - np.arange(h + 1, dtype=float))[None, :, None]
        return np.divide(np.clip(filled - own, 0.0, 1.0), rest,
                         out=np.zeros_like(own), where=rest > 0)

    def _normalise(self) -> None:
        """Renormalise each cohort, refresh the slot blocks' mass column, record the shares
        of the alive robots."""
        k, h = self.k, self.h
        for c in self.cohorts:
            total = float(c.w.sum(dtype=np.float64))
            if total > 0 and abs(total - 1.0) > 1e-12:
                c.w = c.w / total
                c.z = c.z / total
            c.z[:k, :, h] = c.w.sum(axis=2)
            c.z[k:, :, h] = c.w.sum(axis=1)
            c.n_red = c.w.sum(axis=(1, 2))           # the cohort's shares per task
        self.x = self.shares()
        self.xs.append(self.x.copy())

    def fast_forward(self, steps: int) -> None:
        """Repeat the state (at its fixed point) for ``steps`` more observations: the shares
        and what the robots recorded are those of the last step, the switches go on at its
        rate."""
        rate = self.cum - self.cum_prev
        self.xs.extend(self.x.copy() for _ in range(steps))
        self.p_hist.extend([self.p_hist[-1]] * steps)
        self.seen_hist.extend([self.seen_hist[-1]] * steps)
        self.cum += rate * steps
        self.cum_prev = self.cum - rate

    def shares(self) -> np.ndarray:
        """Share of the alive robots per task (0 when none is)."""
        total = sum(c.weight for c in self.cohorts)
        if total <= 0:
            return np.zeros(self.k)
        return sum(c.weight * c.n_red for c in self.cohorts) / total


def apply_event_k(chain: SlotChainK, ev: Event, j: int) -> None:
    """Apply swarm event ``ev`` to the K-task chain after step ``j``, as
    :func:`~lmms.models.ode.events.apply_event` does at K = 2."""
    names = list(chain.sc.tasks.names)
    k = chain.k
    if isinstance(ev, FailRobots):
        share = 1.0 if ev.task is None else float(chain.x[names.index(ev.task)])
        lost = expected_failures(ev, chain.n, share)
        if ev.task is None:
            keep = 1.0 - lost / chain.n if chain.n > 0 else 0.0
            for c in chain.cohorts:
                c.weight = c.weight * keep
        elif lost > 0:
            s = names.index(ev.task)
            frac = min(lost / (chain.n * share), 1.0)
            for c in chain.cohorts:
                m_s = float(c.w[s].sum())
                c.w[s] *= 1.0 - frac
                c.z[s] *= 1.0 - frac
                c.z[k + s] *= 1.0 - frac
                c.weight = c.weight * (1.0 - frac * m_s)
                total = float(c.w.sum())
                if total > 0:
                    c.w = c.w / total
                    c.z = c.z / total
                c.n_red = c.w.sum(axis=(1, 2))
        chain.n = whole(chain.n - lost)
        chain.cohorts = [c for c in chain.cohorts if c.weight > 1e-12]
    elif isinstance(ev, AddRobots):
        masses = np.full(k, 1.0 / k) if ev.task == RANDOM_TASK else \
            np.eye(k)[names.index(ev.task)]
        c = Cohort.of_masses(int(ev.count), masses, j, chain.h, chain.dtype)
        chain._pad(c, 0, chain.h)
        c.n_red = masses.astype(float)
        chain.cohorts.append(c)
        chain.n = whole(chain.n + int(ev.count))
    elif isinstance(ev, SetPuckCount):
        chain.pucks = int(ev.count)
    else:
        raise TypeError(f"not a swarm event: {ev!r}")
    for c in chain.cohorts:
        c.rebase(j, chain.mu_p, chain.mu_r)
    chain.set_density(density_scaled(chain.om0, chain.sc, chain.n, chain.pucks), j)
    chain.x = chain.shares()


def task_against_rest(sc: Scenario, s: int) -> Scenario:
    """The two-task scenario of task ``s`` against the others together (initial shares of
    robots and pucks, the rest of ``sc`` as it is; no events): what :func:`run_chain_k`
    estimates task ``s``'s spread with."""
    two = sc.copy()
    x = float(initial_task_counts(sc)[s]) / sc.robots.count
    p = float(schedule_phases(sc)[1][0][s])  # the initial shares (of every source's pucks)
    w = sc.tasks.task_weights()
    two.tasks.names = [sc.tasks.names[s], "rest"]
    two.tasks.colours = []
    two.tasks.weights = [] if rule.is_uniform(w) else \
        [float(w[s]), float(np.mean(np.delete(np.asarray(w), s)))]
    two.robots.initial_fractions = [x, 1.0 - x]
    two.tasks.initial_puck_fractions = [p, 1.0 - p]
    two.schedule.events = []
    return two


def run_chain_k(sc: Scenario, om: ObservationModel, coupling: str = "lna",
                fast_forward: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[Mark],
                           tuple[list[float], list[float]]]:
    """Step the K-task slot chain through the run with the schedule's swarm events (as
    :func:`~lmms.models.ode.run.run_chain`); returns step times (s), the shares ``(steps +
    1, K)``, the cumulative expected switches, one mark per event (its ``shares`` the
    state just after it) and the spread and drift inflation used per task.

    ``coupling="lna"``: each task's spread ``kappa_s`` and drift inflation are the
    linear-noise estimate of the two-task chain of that task against the others together
    (:func:`task_against_rest`; kept where at most binomial, as at K = 2): the robots on a
    task regulate their count against all the others, as at K = 2 against the other task.
    ``"fixed"``: a total fixed at ``N x_s``. ``fast_forward``: repeat the fixed point where
    the chain has settled (:func:`~lmms.models.ode.run.drive`; ``False`` steps every
    observation)."""
    chain = SlotChainK(sc, om)
    if coupling == "lna":
        from lmms.models.ode.lna import lna

        for s in range(chain.k):
            est = lna(task_against_rest(sc, s), om)
            if est.kappa <= 1.0:
                chain.kappa[s] = est.kappa
                chain.drift[s] = est.drift_inflation(chain.n, chain.hr, chain.mu_r)
        chain.set_density(om, 0)
    pending = pending_events(sc)
    marks: list[Mark] = []
    tau = chain.tau

    def apply_due(j: int) -> bool:
        done = False
        while pending and (j >= chain.steps or
                           int(math.floor(pending[0][0] / tau + 1e-9)) <= j):
            t_apply, _, ev = pending.pop(0)
            apply_event_k(chain, ev, j)
            marks.append(Mark(t_apply, j, float(chain.x[0]), chain.n, chain.pucks,
                              chain.mu_p, chain.mu_r, tuple(float(v) for v in chain.x)))
            done = True
        return done

    c_grid = np.zeros(chain.steps + 1)
    drive(chain, sc, pending, apply_due, chain.xs, c_grid, 1, fast_forward)
    apply_due(chain.steps)
    return (chain.t_grid, np.asarray(chain.xs), c_grid, marks,
            (chain.kappa.tolist(), chain.drift.tolist()))

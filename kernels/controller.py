"""The robot controller: one control step per tick, and the task-switching rule.

A control step reads only sensors and the robot's own state (histories, timers, task) and
returns the task and the wheel command (forward speed v in m/s, turn rate w in rad/s); what
the command does to the pose is physics (:mod:`lmms.kernels.physics`).

Observing (paper Table I, highest priority, instantaneous): when the odometry since the last
observation reaches ``observation_distance``, the camera's sightings go into the histories
(:mod:`lmms.kernels.histories`) and the transition rule decides the task. Then the motion
behaviours are arbitrated (:mod:`lmms.kernels.behaviours`).

The decision (:mod:`lmms.rule`, the registry every level asks): leave the task ``i`` with the
decision function's probability of (robot share, target share) of ``i``, then, with K > 2
tasks, go to ``j != i`` in proportion to its deficit ``max(T_j - R_j, 0)`` (a second draw,
keyed ``OBSERVE_TARGET``; with K = 2 the other task, and no second draw, so K = 2 runs are the
paper's rule draw for draw). What is compiled is chosen per world (``ti.static``):

- the default rule (``"jones2003"``) is the formula below, as in the first release;
- any other rule is a table of its probabilities on every share the histories can show
  (:func:`lmms.rule.share_grid`: the fractions k / l, l <= H), filled from the Python
  function (:func:`lmms.rule.rule_table`) - exact, and a new rule recompiles nothing;
- unequal ``tasks.weights``: the target share is ``w_i c_i / sum_k w_k c_k`` of the puck
  history's counts (float32); a tabulated rule then needs K = 2 (one table row per own task:
  the target share is then a function of the own count alone).
"""

import numpy as np
import taichi as ti

from lmms import rule as rules
from lmms.kernels import rng, shapes
from lmms.kernels.params import I32, Param
from lmms.kernels.status import ACTIVE


@ti.func
def switch_probability(r_own, p_own):
    """Kernel copy of :func:`lmms.rule.switch_probability` (paper Eq. 1-2): leave the task with
    probability (R - P)(1 - P) when the robot history's own-colour share R exceeds the puck
    history's own-colour share P."""
    prob = 0.0
    if r_own > p_own:
        prob = (r_own - p_own) * (1.0 - p_own)
    return prob


class ControllerMixin:
    """The control step and the decision rule. Mixed into :class:`World`."""

    obs_dist = Param(doc="odometry between observations, m")
    task_w = Param(vector=True, doc="tasks.weights (K entries)")
    # a tabulated rule's table layout (flat fields: :meth:`_alloc_rule`)
    rule_nr = Param(I32, doc="entries of the robot-share grid")
    rule_np = Param(I32, doc="entries of the puck-share grid")
    rule_rw = Param(I32, doc="row length of rule_ridx (HRmax + 1)")
    rule_pw = Param(I32, doc="row length of rule_pidx (HPmax + 1)")

    def _configure_controller(self, sc) -> None:
        """Controller constants: the observation distance, the rule (formula or table) and
        the task weights (compile-time constants)."""
        self.obs_dist = float(sc.controller.observation_distance)
        self.rule_name = str(sc.controller.rule)
        self.task_w = [float(w) for w in sc.tasks.task_weights()]
        self.weighted = not rules.is_uniform(self.task_w)
        self.tabulated = self.rule_name != rules.DEFAULT_RULE
        self.rule_nr = self.rule_np = self.rule_rw = self.rule_pw = 0  # set by _alloc_rule
        refusal = rules.kernel_refusal(self.rule_name, self.task_w, self.K)
        if refusal is not None:
            raise ValueError(refusal)

    def _prepare_rule(self) -> None:
        """The rule's table (tabulated rules only): probabilities ``rule_tab[row, ir, ip]``
        on the share grids (:func:`lmms.rule.share_grid`) of orders ``hr_t >= HRmax`` and
        ``hp_t >= HPmax``, and ``rule_ridx[l, k]`` / ``rule_pidx[l, k]``, the grid position of
        the share k / l. ``World(rule_table=(table, hr_t, hp_t))`` gives the table; else it
        is looked up for this world's largest histories. Each is stored flat in a field of a
        size class (:mod:`lmms.kernels.shapes`) and indexed with run-time strides, so the
        history lengths and the table's size are data, not code."""
        if not self.tabulated:
            return
        if self._rule_given is None:
            hr_t, hp_t = self.HRmax, self.HPmax
            tab = rules.rule_table(self.rule_name, hr_t, hp_t, self.task_w)
        else:
            tab, hr_t, hp_t = self._rule_given
            if hr_t < self.HRmax or hp_t < self.HPmax:
                raise ValueError(f"rule_table for histories ({hr_t}, {hp_t}) is too small for "
                                 f"({self.HRmax}, {self.HPmax})")
        tab = np.asarray(tab, dtype=np.float32)
        self.rule_nr, self.rule_np = int(tab.shape[1]), int(tab.shape[2])
        self.rule_rw, self.rule_pw = self.HRmax + 1, self.HPmax + 1
        self._rule_np = tab.ravel()
        self._rule_ri = np.ascontiguousarray(
            rules.share_grid(hr_t)[1][:self.HRmax + 1, :self.HRmax + 1]).ravel()
        self._rule_pi = np.ascontiguousarray(
            rules.share_grid(hp_t)[1][:self.HPmax + 1, :self.HPmax + 1]).ravel()
        for name, a in (("RT", self._rule_np), ("RRI", self._rule_ri), ("RPI", self._rule_pi)):
            n = len(a) if self._exact_shapes else shapes.size_class(len(a))
            self._dims[name] = (n, len(a))

    def _alloc_rule(self) -> None:
        """The fields of :meth:`_prepare_rule`'s table."""
        if not self.tabulated:
            return
        self.rule_tab = self._field(ti.f32, ("RT",), counted=False)
        self.rule_ridx = self._field(ti.i32, ("RRI",), counted=False)
        self.rule_pidx = self._field(ti.i32, ("RPI",), counted=False)

    def _fill_rule(self) -> None:
        """Copy the rule's table into its fields (after the tree is finalised)."""
        if not self.tabulated:
            return
        for f, a in ((self.rule_tab, self._rule_np), (self.rule_ridx, self._rule_ri),
                     (self.rule_pidx, self._rule_pi)):
            full = np.zeros(f.shape, a.dtype)
            full[:len(a)] = a
            self._write_field(f, full)

    @ti.func
    def control_step(self, e, i, t, x, y, c, s, robot_parallel: ti.template()):
        """Robot i's decisions this tick from the world as it was at the tick's start:
        observe and decide when due, then the motion behaviour. Returns (task, v, w); a
        robot that is not ACTIVE keeps its task and does not move."""
        task = self.task[e, i]
        v = 0.0
        w = 0.0
        if self.alive[e, i] == ACTIVE:
            if self.odo[e, i] >= self.obs_dist:
                if ti.static(robot_parallel):
                    self.observe_grid(e, i, t, x, y, c, s)
                else:
                    self.observe_scan(e, i, t, x, y, c, s)
                task = self.decide(e, i, t, task)
                self.odo[e, i] = 0.0
                self.count_interval(e, i, t)
            v, w = self.arbitrate(e, i, t, x, y, c, s, task, robot_parallel)
        return task, v, w

    @ti.func
    def decide(self, e, i, t, task):
        """After an observation: the transition rule (paper Eq. 1-2, generalised: module
        docstring) on the updated histories, with the draw keyed by (robot, tick). Empty
        histories: no switch. Returns the (possibly new) task."""
        new_task = task
        lp = self.ph_len[e, i]
        lr = self.rh_len[e, i]
        if lp > 0 and lr > 0:
            prob = self.leave_probability(e, i, task, lp, lr)
            if rng.uniform(self.seed, self.run_id[e], self.rid[e, i], t,
                           rng.OBSERVE_SWITCH) < prob:
                if ti.static(self.K == 2):
                    new_task = (task + 1) % self.K
                else:
                    new_task = self.destination(e, i, t, task, lr)
                self.count_switch(e, t)
        return new_task

    @ti.func
    def target_share(self, e, i, k):
        """Weighted puck-history share of type k: ``w_k c_k / sum_j w_j c_j`` (0 if empty)."""
        tot = 0.0
        for j in ti.static(range(self.K)):
            tot += self.task_w[j] * ti.cast(self.ph_cnt[e, i, j], ti.f32)
        out = 0.0
        if tot > 0.0:
            out = self.task_w_of(k) * ti.cast(self.ph_cnt[e, i, k], ti.f32) / tot
        return out

    @ti.func
    def task_w_of(self, k):
        """Weight of task k (a run-time index) from the compile-time weights."""
        w = 1.0
        for j in ti.static(range(self.K)):
            if k == j:
                w = self.task_w[j]
        return w

    @ti.func
    def leave_probability(self, e, i, task, lp, lr):
        """Probability that robot i leaves ``task`` now (histories of lp, lr > 0 entries):
        the default rule's formula, or the table of any other rule."""
        prob = 0.0
        if ti.static(not self.tabulated):
            r_own = ti.cast(self.rh_cnt[e, i, task], ti.f32) / ti.cast(lr, ti.f32)
            p_own = 0.0
            if ti.static(self.weighted):
                p_own = self.target_share(e, i, task)
            else:
                p_own = ti.cast(self.ph_cnt[e, i, task], ti.f32) / ti.cast(lp, ti.f32)
            prob = switch_probability(r_own, p_own)
        else:
            row = 0
            if ti.static(self.weighted):
                row = task
            ir = self.rule_ridx[lr * self.rule_rw + self.rh_cnt[e, i, task]]
            ip = self.rule_pidx[lp * self.rule_pw + self.ph_cnt[e, i, task]]
            prob = self.rule_tab[(row * self.rule_nr + ir) * self.rule_np + ip]
        return prob

    @ti.func
    def destination(self, e, i, t, task, lr):
        """K > 2: the task a robot leaving ``task`` goes to, chosen in proportion to the
        deficits ``max(T_j - R_j, 0)`` of the others (uniform over them when none is in
        deficit), with one draw keyed ``OBSERVE_TARGET``."""
        inv_r = 1.0 / ti.cast(lr, ti.f32)
        tot = 0.0
        for k in ti.static(range(self.K)):
            if k != task:
                tot += ti.max(self.deficit(e, i, k, inv_r), 0.0)
        u = rng.uniform(self.seed, self.run_id[e], self.rid[e, i], t, rng.OBSERVE_TARGET)
        out = -1
        if tot > 0.0:
            x = u * tot
            acc = 0.0
            last = -1
            for k in ti.static(range(self.K)):
                if k != task:
                    d = ti.max(self.deficit(e, i, k, inv_r), 0.0)
                    if d > 0.0:
                        last = k
                        acc += d
                        if out < 0 and x < acc:
                            out = k
            if out < 0:  # rounding: x reached the total
                out = last
        else:
            m = ti.min(self.K - 2, ti.cast(u * (self.K - 1), ti.i32))
            out = (task + 1 + m) % self.K
        return out

    @ti.func
    def deficit(self, e, i, k, inv_r):
        """``T_k - R_k`` for robot i (target share from the puck history, weighted)."""
        t_k = 0.0
        if ti.static(self.weighted):
            t_k = self.target_share(e, i, k)
        else:
            t_k = ti.cast(self.ph_cnt[e, i, k], ti.f32) / ti.cast(self.ph_len[e, i], ti.f32)
        return t_k - ti.cast(self.rh_cnt[e, i, k], ti.f32) * inv_r

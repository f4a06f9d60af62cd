"""The robot controller: one control step per tick, and the task-switching rule.

A control step reads only sensors and the robot's own state (histories, timers, task) and
returns the task and the wheel command (forward speed v in m/s, turn rate w in rad/s); what
the command does to the pose is physics (:mod:`lmms.kernels.physics`).

Observing (paper Table I, highest priority, instantaneous): when the odometry since the last
observation reaches ``observation_distance``, the camera's sightings go into the histories
(:mod:`lmms.kernels.histories`) and the transition rule decides the task. Then the motion
behaviours are arbitrated (:mod:`lmms.kernels.behaviours`).
"""

import taichi as ti

from lmms.kernels import rng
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

    def _configure_controller(self, sc) -> None:
        """Controller constants."""
        self.obs_dist = float(sc.controller.observation_distance)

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
        """After an observation: the transition rule (paper Eq. 1-2) on the updated
        histories, with the draw keyed by (robot, tick). Empty histories: no switch.
        Returns the (possibly new) task."""
        new_task = task
        lp = self.ph_len[e, i]
        lr = self.rh_len[e, i]
        if lp > 0 and lr > 0:
            r_own = ti.cast(self.rh_cnt[e, i, task], ti.f32) / ti.cast(lr, ti.f32)
            p_own = ti.cast(self.ph_cnt[e, i, task], ti.f32) / ti.cast(lp, ti.f32)
            prob = switch_probability(r_own, p_own)
            if rng.uniform(self.seed, self.run_id[e], self.rid[e, i], t,
                           rng.OBSERVE_SWITCH) < prob:
                new_task = (task + 1) % self.K
                self.count_switch(e, t)
        return new_task

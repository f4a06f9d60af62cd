"""The motion behaviours of paper Table I and their arbitration.

Highest priority first (Observing, instantaneous, is in :mod:`lmms.kernels.controller`):
Avoiding (a sonar echo within range) > Grasping (break-beam on) > Visual Servoing (a puck of
the desired type in the camera cone) > Wandering. Each returns a wheel command (v in m/s, w in
rad/s); ``beh`` records which one moved the robot.
"""

import math

import taichi as ti

from lmms.kernels import fastmath, rng
from lmms.kernels.params import Param, Switch

# Behaviour codes (what moved the robot in the last tick).
WANDERING = 0
AVOIDING = 1
VISUAL_SERVOING = 2
GRASPING = 3
BEHAVIOURS = ("wandering", "avoiding", "visual_servoing", "grasping")

AVOID_SIGN = 5  # rng purpose for breaking a head-on tie when starting to avoid


class BehavioursMixin:
    """Table I arbitration, avoiding, servoing, grasping and wandering. Mixed into World."""

    ws_min = Param(doc="wandering: shortest straight run, s")
    ws_max = Param(doc="wandering: longest straight run, s")
    ws_span = Param(doc="ws_max - ws_min, s")
    wt_min = Param(doc="wandering: shortest arc, s")
    wt_span = Param(doc="wt_max - wt_min, s")
    wr_min = Param(doc="wandering: slowest arc turn rate, rad/s")
    wr_span = Param(doc="wr_max - wr_min, rad/s")
    servo_gain = Param(doc="visual servoing: turn rate per radian of bearing, 1/s")
    avoid_rate = Param(doc="avoiding: turn rate, rad/s")
    grasp_any = Switch(doc="1: a robot grasps a puck of any type that breaks its beam "
                           "(controller.grasp_any_type)")

    def _configure_behaviours(self, sc) -> None:
        """Behaviour parameters (SI units, radians)."""
        ctl = sc.controller
        self.ws_min, self.ws_max = float(ctl.wander_straight_min), float(ctl.wander_straight_max)
        self.wt_min, self.wt_max = float(ctl.wander_turn_min), float(ctl.wander_turn_max)
        self.wr_min = math.radians(ctl.wander_turn_rate_min_deg)
        self.wr_max = math.radians(ctl.wander_turn_rate_max_deg)
        self.ws_span = self.ws_max - self.ws_min
        self.wt_span = self.wt_max - self.wt_min
        self.wr_span = self.wr_max - self.wr_min
        self.servo_gain = float(ctl.servo_gain)
        self.avoid_rate = math.radians(ctl.avoid_turn_rate_deg)
        self.grasp_any = int(bool(ctl.grasp_any_type))

    @ti.func
    def arbitrate(self, e, i, t, x, y, c, s, task, robot_parallel: ti.template()):
        """Pick robot i's motion behaviour by Table I's priorities and return its command
        (v, w). Grasping claims the puck in the jaws (lowest robot id wins, settled after
        the tick's moves)."""
        v = 0.0
        w = 0.0
        near, bearing = self.sonar(e, i, x, y, c, s, robot_parallel)
        beh = WANDERING
        if near < self.sonar_range:
            beh = AVOIDING
            w = self.avoid(e, i, t, bearing)
        else:
            self.avoid_dir[e, i] = 0
            beam_p, found, sf, sl = self.puck_scan(e, i, x, y, c, s, task, robot_parallel)
            if beam_p >= 0:
                beh = GRASPING
                old = ti.atomic_min(self.pclaim[e, beam_p], self.rid[e, i])
                if ti.static(robot_parallel):
                    # the puck's first claimant lists it (exactly one sees N), so the tick's
                    # consume loop runs over the claimed pucks only
                    if old == self.N:
                        n = ti.atomic_add(self.n_claims[e], 1)
                        self.claims[e, n] = beam_p
                        ti.atomic_max(self.tick_flags[0], n + 1)
            elif found != 0:
                beh = VISUAL_SERVOING
                v = self.cruise
                w = self.servo_gain * fastmath.atan2(sl, sf)
            else:
                v, w = self.wander(e, i, t)
        self.beh[e, i] = beh
        return v, w

    @ti.func
    def avoid(self, e, i, t, bearing):
        """Avoiding: turn in place away from the side of the echo (a head-on echo picks a
        side at random), keeping that direction until clear. Returns the turn rate."""
        if self.avoid_dir[e, i] == 0:
            d = 1
            if bearing > 0.0:
                d = -1
            elif bearing == 0.0:
                u = rng.uniform(self.seed, self.run_id[e], self.rid[e, i], t, AVOID_SIGN)
                if u < 0.5:
                    d = -1
            self.avoid_dir[e, i] = d
        return self.avoid_dir[e, i] * self.avoid_rate

    @ti.func
    def wander(self, e, i, t):
        """Wandering: straight for U(ws_min, ws_max) s, then an arc at +-U(wr_min, wr_max)
        rad/s for U(wt_min, wt_max) s, and so on. The timer runs only while wandering."""
        timer = self.wtimer[e, i] - self.dt
        rate = self.wrate[e, i]
        run = self.run_id[e]
        me = self.rid[e, i]
        if timer <= 0.0:
            if self.wphase[e, i] == 0:
                self.wphase[e, i] = 1
                u = rng.uniform(self.seed, run, me, t, rng.WANDER_DURATION)
                timer += self.wt_min + self.wt_span * u
                mag = self.wr_min + self.wr_span * rng.uniform(
                    self.seed, run, me, t, rng.WANDER_RATE)
                rate = mag
                if rng.uniform(self.seed, run, me, t, rng.WANDER_SIGN) < 0.5:
                    rate = -mag
            else:
                self.wphase[e, i] = 0
                u = rng.uniform(self.seed, run, me, t, rng.WANDER_DURATION)
                timer += self.ws_min + self.ws_span * u
                rate = 0.0
        self.wtimer[e, i] = timer
        self.wrate[e, i] = rate
        return self.cruise, rate

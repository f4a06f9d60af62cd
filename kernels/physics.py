"""Physics: the wheel command turned into a candidate pose, collisions, and the commit.

As in Stage, a move that would overlap the wall or another robot is refused (the robot
stalls; it may still turn). The test is against every other robot's old *and* candidate
position, so any mix of accepted and refused moves is overlap-free and the outcome does not
depend on the order robots are visited.

Odometry is the distance actually moved; with ``sensors.odometry_noise`` the odometer scales
it by a factor drawn once per observation interval (:meth:`PhysicsMixin.odometer_scale`).
"""

import math

import taichi as ti

from lmms.kernels import rng
from lmms.kernels.params import Param

_SQRT3 = math.sqrt(3.0)


class PhysicsMixin:
    """Integration, collision resolution and the pose commit. Mixed into :class:`World`."""

    dt = Param(doc="tick length, s")
    R = Param(doc="arena radius, m")
    RR = Param(doc="robot radius, m")
    cruise = Param(doc="cruise speed, m/s")
    vmax = Param(doc="speed bound, m/s")
    wmax = Param(doc="turn-rate bound, rad/s")
    r_lim2 = Param(doc="(R - RR)^2: a robot centre's squared distance bound, m^2")
    body_d2 = Param(doc="(2 RR)^2: two bodies overlap below this squared distance, m^2")
    odo_scale = Param(doc="odometry_noise * sqrt(3): the odometer's scale error bound")

    def _configure_physics(self, sc) -> None:
        """Arena, bodies and motion bounds (SI units, radians)."""
        self.dt = float(sc.run.dt)
        self.R = float(sc.arena.radius)  # arena radius, m
        self.RR = 0.5 * float(sc.robots.diameter)  # robot radius, m
        self.cruise = float(sc.robots.cruise_speed)
        self.vmax = float(sc.robots.max_speed)
        self.wmax = math.radians(sc.robots.max_turn_rate_deg)
        self.r_lim2 = (self.R - self.RR) * (self.R - self.RR)
        self.body_d2 = (2.0 * self.RR) ** 2

    @ti.func
    def integrate(self, e, i, x, y, c, s, v, w):
        """Candidate pose of robot i after one tick of command (v, w), clamped to the
        robot's bounds: the heading turns by w*dt, then the robot moves v*dt along it."""
        vc = ti.min(v, self.vmax)
        wc = ti.max(-self.wmax, ti.min(self.wmax, w))
        # Rotate the heading by w*dt (Taylor series to the 7th order: exact to f32 for any
        # turn a tick allows), renormalise, then move along the new heading.
        nc = c
        ns = s
        if wc != 0.0:
            a = wc * self.dt
            a2 = a * a
            ca = 1.0 - a2 / 2.0 * (1.0 - a2 / 12.0 * (1.0 - a2 / 30.0))
            sa = a * (1.0 - a2 / 6.0 * (1.0 - a2 / 20.0 * (1.0 - a2 / 42.0)))
            nc = c * ca - s * sa
            ns = s * ca + c * sa
            inv = 1.0 / ti.sqrt(nc * nc + ns * ns)
            nc *= inv
            ns *= inv
        self.cand_cos[e, i] = nc
        self.cand_sin[e, i] = ns
        self.cand_x[e, i] = x + vc * self.dt * nc
        self.cand_y[e, i] = y + vc * self.dt * ns

    @ti.func
    def resolve(self, e, i, robot_parallel: ti.template()):
        """Phase 2: accept robot i's candidate move unless it would leave the arena, touch a
        wall or obstacle (:meth:`lmms.kernels.walls.WallsMixin.wall_hit`) or overlap
        another robot's old or candidate position. Robot-parallel: only robots with a body
        within ``free_r`` (found by the sonar's loop, ``move_free``) scan the grid; the
        others' moves cannot overlap anything (no body moves more than ``vmax * dt``)."""
        x = self.cand_x[e, i]
        y = self.cand_y[e, i]
        ok = 1
        if x != self.rx[e, i] or y != self.ry[e, i]:
            walled = False  # into the circular wall, or a wall or obstacle of the arena
            if ti.static(self.circle_wall):
                walled = x * x + y * y > self.r_lim2
            if ti.static(self.walls_on):
                if not walled:
                    walled = self.wall_hit(x, y, self.RR)
            if walled:
                ok = 0
            else:
                if ti.static(robot_parallel):
                    # the sonar's loop found every body out of reach (move_free): no scan
                    if self.move_free[e, i] == 0:
                        ix0, ix1, iy0, iy1 = self.robot_cells_near(self.rx[e, i],
                                                                   self.ry[e, i])
                        for cy in range(iy0, iy1 + 1):
                            lo, hi = self.robot_row(e, cy, ix0, ix1)
                            for k in range(lo, hi):
                                j = self.rg_idx[e, k]
                                if j != i and self.blocks(e, j, x, y):
                                    ok = 0
                elif self.nb_cnt[e, i] <= self.NB:
                    for k in range(self.nb_cnt[e, i]):
                        if self.blocks(e, self.nb_list[e, i, k], x, y):
                            ok = 0
                else:
                    for j in range(self.N):
                        if j != i and self.alive[e, j] != 0:
                            if self.blocks(e, j, x, y):
                                ok = 0
        self.accept[e, i] = ok

    @ti.func
    def blocks(self, e, j, x, y):
        """Would a body at (x, y) overlap robot j's old or candidate position?"""
        d2min = self.body_d2
        ax = self.rx[e, j] - x
        ay = self.ry[e, j] - y
        bx = self.cand_x[e, j] - x
        by = self.cand_y[e, j] - y
        return ax * ax + ay * ay < d2min or bx * bx + by * by < d2min

    @ti.func
    def odometer_scale(self, e, i):
        """The factor 1 + s*z by which robot i's odometer over-counts (z > 0) or under-counts
        the distance it moves, s = ``sensors.odometry_noise``: one z ~ U(-sqrt 3, sqrt 3)
        (mean 0, variance 1) per observation interval, keyed by (robot id, tick of its last
        observation), so it is the same at every tick of the interval and needs no state."""
        u = rng.uniform(self.seed, self.run_id[e], self.rid[e, i], self.last_obs[e, i],
                        rng.ODOMETRY_SCALE)
        return 1.0 + self.odo_scale * (2.0 * u - 1.0)

    @ti.func
    def commit(self, e, i):
        """Phase 3: the new pose (position only if accepted), task and odometry (the
        distance actually moved, times :meth:`odometer_scale` with odometry noise)."""
        if self.accept[e, i] != 0:
            dx = self.cand_x[e, i] - self.rx[e, i]
            dy = self.cand_y[e, i] - self.ry[e, i]
            d = ti.sqrt(dx * dx + dy * dy)
            if self.odo_noisy:
                d *= self.odometer_scale(e, i)
            self.odo[e, i] += d
            self.rx[e, i] = self.cand_x[e, i]
            self.ry[e, i] = self.cand_y[e, i]
        self.head_cos[e, i] = self.cand_cos[e, i]
        self.head_sin[e, i] = self.cand_sin[e, i]
        self.task[e, i] = self.next_task[e, i]

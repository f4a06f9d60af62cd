"""The robot's sensors as the controller reads them: sonar ring, camera cone, break-beam.

Each sensor is a ``ti.func`` of one robot's pose that returns a reading; none of them moves
anything. Geometry (SI units, radians, headings as unit vectors (c, s)):

- **Sonar**: ``sonar_count`` transducers share the front ``sonar_fov`` equally, so the ring
  covers it without gaps; the reading is the nearest echo (wall or robot body, pucks are
  invisible) as the distance from the body surface and its bearing, positive to the left.
- **Camera**: a cone of half-angle ``cam_half`` and range ``cam_r`` from the robot's centre
  to the object's centre; no occlusion.
- **Break-beam**: the jaws, a ``gripper_depth`` x ``gripper_width`` box in front of the body.
"""

import math

import taichi as ti

from lmms.kernels import fastmath

#: "nothing in range" distance, m
FAR = 1.0e9


class SensorsMixin:
    """Sonar, camera and break-beam. Mixed into :class:`World`."""

    def _configure_sensors(self, sc) -> None:
        """Sensor geometry (compile-time constants)."""
        sen = sc.sensors
        self.sonar_range = float(sen.sonar_range)
        n_son = int(sen.sonar_count)
        fov = math.radians(sen.sonar_fov_deg)
        bw = fov / n_son  # each transducer covers its share of the ring: full coverage
        self.sonar_lo = [-0.5 * fov + k * bw for k in range(n_son)]
        self.sonar_hi = [-0.5 * fov + (k + 1) * bw for k in range(n_son)]
        self.sonar_lo_cs = [(math.cos(a), math.sin(a)) for a in self.sonar_lo]
        self.sonar_hi_cs = [(math.cos(a), math.sin(a)) for a in self.sonar_hi]
        self.cam_r2 = float(sen.camera_range) ** 2
        self.cam_half = 0.5 * math.radians(sen.camera_fov_deg)
        self.cam_cos = math.cos(self.cam_half)
        self.cam_cos2 = self.cam_cos ** 2
        self.cam_sin = math.sin(self.cam_half)
        self.cam_r = float(sen.camera_range)
        self.grip_near = self.RR
        self.grip_far = self.RR + float(sen.gripper_depth)
        self.grip_half = 0.5 * float(sen.gripper_width)
        # every point of the jaws is within this distance of the centre
        self.grip_far2 = self.grip_far ** 2 + self.grip_half ** 2
        self.grip_reach = math.sqrt(self.grip_far2)

    # ------------------------------------------------------------------ camera, jaws

    @ti.func
    def in_cone(self, dx, dy, c, s):
        """Is the point (dx, dy) relative to the robot inside the camera cone?"""
        d2 = dx * dx + dy * dy
        res = False
        if d2 <= self.cam_r2:
            f = dx * c + dy * s
            if ti.static(self.cam_half < 0.5 * math.pi):
                res = f > 0.0 and f * f >= self.cam_cos2 * d2
            else:
                res = f >= self.cam_cos * ti.sqrt(d2)
        return res

    @ti.func
    def in_jaws(self, dx, dy, c, s):
        """Does a puck centre at (dx, dy) relative to the robot break the beam?"""
        f = dx * c + dy * s
        l = c * dy - s * dx
        return f >= self.grip_near and f <= self.grip_far and ti.abs(l) <= self.grip_half

    @ti.func
    def puck_scan(self, e, i, x, y, c, s, task):
        """The break-beam (lowest-index puck between the jaws) and the nearest puck of the
        desired type in the camera cone (ties: lowest index). The jaws lie within
        ``grip_reach`` of the centre, so the beam looks only at the cells around the robot;
        the servo search only at the desired type's cells under the cone's bounding box.
        Returns (beam puck or -1, found flag, forward and left offsets of the target in m)."""
        beam_p = self.P
        bx0 = self.cell_index(x - self.grip_reach)
        bx1 = self.cell_index(x + self.grip_reach)
        by0 = self.cell_index(y - self.grip_reach)
        by1 = self.cell_index(y + self.grip_reach)
        # the desired type's jaws are checked in the servo loop below (the jaws lie inside
        # the camera cone); here only the other types, if any colour can be grasped
        for tk in ti.static(range(self.K)):
            if ti.static(self.grasp_any) and tk != task:
                for cy in range(by0, by1 + 1):
                    lo, hi = self.puck_row(e, tk, cy, bx0, bx1)
                    for k in range(lo, hi):
                        if self.in_jaws(self.g_x[e, k] - x, self.g_y[e, k] - y, c, s):
                            beam_p = ti.min(beam_p, self.g_idx[e, k])
        ix0, ix1, iy0, iy1 = self.cone_box(x, y, c, s, self.cell, self.G)
        best = FAR
        best_p = self.P
        bf = 0.0
        bl = 0.0
        found = 0
        for cy in range(iy0, iy1 + 1):
            # the desired type's pucks of one grid row are contiguous in the sorted arrays
            lo, hi = self.puck_row(e, task, cy, ix0, ix1)
            for k in range(lo, hi):
                dx = self.g_x[e, k] - x
                dy = self.g_y[e, k] - y
                d2 = dx * dx + dy * dy
                if d2 <= self.grip_far2:
                    if self.in_jaws(dx, dy, c, s):
                        beam_p = ti.min(beam_p, self.g_idx[e, k])
                if d2 <= self.cam_r2 and d2 <= best:
                    p = self.g_idx[e, k]
                    if (d2 < best or p < best_p) and self.in_cone(dx, dy, c, s):
                        best = d2
                        best_p = p
                        bf = dx * c + dy * s
                        bl = c * dy - s * dx
                        found = 1
        if beam_p == self.P:
            beam_p = -1
        return beam_p, found, bf, bl

    # ------------------------------------------------------------------ sonar

    @ti.func
    def sonar(self, e, i, x, y, c, s, robot_parallel: ti.template()):
        """Nearest echo over the sonar ring: (distance from the body surface in m, bearing in
        rad, positive to the left). Each transducer covers an equal share of the ring's span;
        walls and robots echo, pucks do not. Returns (FAR, 0) when nothing is in range.
        Candidate robots: the robot grid (robot-parallel) or the neighbour list."""
        best, bear = self.sonar_wall(x, y, c, s)
        bj = -1  # the wall counts as index -1: it wins exact ties
        if ti.static(robot_parallel):
            ix0, ix1, iy0, iy1 = self.robot_cells_near(x, y)
            for cy in range(iy0, iy1 + 1):
                lo, hi = self.robot_row(e, cy, ix0, ix1)
                for k in range(lo, hi):
                    j = self.rg_idx[e, k]
                    if j != i:
                        best, bear, bj = self.sonar_robot(e, j, x, y, c, s, best, bear, bj)
        else:
            n_nb = self.nb_cnt[e, i]
            if n_nb <= self.NB:
                for k in range(n_nb):
                    best, bear, bj = self.sonar_robot(e, self.nb_list[e, i, k], x, y, c, s,
                                                      best, bear, bj)
            else:  # the neighbour list overflowed: every robot is a candidate
                for j in range(self.N):
                    if j != i and self.alive[e, j] != 0:
                        best, bear, bj = self.sonar_robot(e, j, x, y, c, s, best, bear, bj)
        return best, bear

    @ti.func
    def sonar_wall(self, x, y, c, s):
        """The wall's echo: (distance from the body surface, bearing), or (FAR, 0) when the
        wall is beyond sonar range."""
        best = FAR
        bear = 0.0
        rho2 = x * x + y * y
        rho = ti.sqrt(rho2)
        if self.R - rho - self.RR < self.sonar_range:
            # The wall is nearest along the outward direction; along other directions the
            # distance grows with the angle away from it, so the nearest wall point a
            # transducer sees is at the direction of its sector closest to the outward one.
            beta = fastmath.atan2(c * y - s * x, c * x + s * y)
            # nearest direction to beta inside any transducer's sector: beta itself, or a
            # sector edge (whose cosine and sine are compile-time constants)
            gap = FAR
            ang = 0.0
            ca = 1.0
            sa = 0.0
            for k in ti.static(range(len(self.sonar_lo))):
                lo = self.sonar_lo[k]
                hi = self.sonar_hi[k]
                if beta >= lo and beta <= hi:
                    gap = 0.0
                    ang = beta
                elif beta < lo and lo - beta < gap:
                    gap = lo - beta
                    ang = lo
                    ca = self.sonar_lo_cs[k][0]
                    sa = self.sonar_lo_cs[k][1]
                elif beta > hi and beta - hi < gap:
                    gap = beta - hi
                    ang = hi
                    ca = self.sonar_hi_cs[k][0]
                    sa = self.sonar_hi_cs[k][1]
            dist = 0.0
            if gap == 0.0:  # the outward direction itself: the wall is R - rho away
                dist = self.R - rho - self.RR
            else:
                ux = c * ca - s * sa
                uy = s * ca + c * sa
                pu = x * ux + y * uy
                dist = -pu + ti.sqrt(ti.max(0.0, pu * pu + self.R * self.R - rho2)) - self.RR
            best = dist
            bear = ang
        return best, bear

    @ti.func
    def sonar_robot(self, e, j, x, y, c, s, best, bear, best_j):
        """Update the nearest echo (best, bear, best_j) with robot j's body (ties: lowest
        index, so the candidates' order does not matter)."""
        dx = self.rx[e, j] - x
        dy = self.ry[e, j] - y
        d2 = dx * dx + dy * dy
        nb = best
        nbear = bear
        nj = best_j
        if d2 < (self.sonar_range + 2.0 * self.RR) ** 2:
            d = ti.sqrt(d2)
            bj = fastmath.atan2(c * dy - s * dx, dx * c + dy * s)
            half = ti.asin(ti.min(1.0, self.RR / ti.max(d, 1e-6)))
            seen = False
            for k in ti.static(range(len(self.sonar_lo))):
                if bj + half >= self.sonar_lo[k] and bj - half <= self.sonar_hi[k]:
                    seen = True
            dist = d - 2.0 * self.RR
            me = self.rid[e, j]
            if seen and (dist < best or (dist == best and me < best_j)):
                nb = dist
                nbear = bj
                nj = me
        return nb, nbear, nj

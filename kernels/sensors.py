"""The robot's sensors as the controller reads them: sonar ring, camera cone, break-beam.

Each sensor is a ``ti.func`` of one robot's pose that returns a reading; none of them moves
anything. Geometry (SI units, radians, headings as unit vectors (c, s)):

- **Sonar**: ``sonar_count`` transducers share the front ``sonar_fov`` equally, so the ring
  covers it without gaps; the reading is the nearest echo (wall or robot body, pucks are
  invisible) as the distance from the body surface and its bearing, positive to the left.
- **Camera**: a cone of half-angle ``cam_half`` and range ``cam_r`` from the robot's centre
  to the object's centre. Visual servoing uses the cone as it is (the paper's ideal camera).
  An *observation* (what goes into the histories) may also model, as the scenario's
  ``[sensors]`` fields say: occlusion by robot bodies (and, optionally, pucks), a detection
  probability that falls with range, a fixed miss probability and colour misclassification
  (:meth:`SensorsMixin.camera_records`, :meth:`SensorsMixin.reported_colour`). Occlusion is
  geometry; the other three are draws from :mod:`lmms.kernels.rng` keyed by (observer id,
  tick, object), so they are the same in both drivers and for any thread count. With the
  paper's perfect camera (the defaults) none of this is compiled in.
- **Break-beam**: the jaws, a ``gripper_depth`` x ``gripper_width`` box in front of the body.
"""

import math

import taichi as ti

from lmms.kernels import fastmath, rng
from lmms.kernels.params import Param, Switch

#: "nothing in range" distance, m
FAR = 1.0e9

#: ``sensors.camera_occlusion`` codes
OCCLUSION_NONE = 0
OCCLUSION_CENTRE = 1
OCCLUSION_FULL = 2
OCCLUSIONS = {"none": OCCLUSION_NONE, "centre": OCCLUSION_CENTRE,
              "full": OCCLUSION_FULL}
#: ``sensors.camera_falloff`` codes
FALLOFF_LINEAR = 0
FALLOFF_APPARENT_SIZE = 1
FALLOFFS = {"linear": FALLOFF_LINEAR, "apparent_size": FALLOFF_APPARENT_SIZE}


class SensorsMixin:
    """Sonar, camera and break-beam. Mixed into :class:`World`."""

    sonar_range = Param(doc="sonar: obstacle range from the body surface, m")
    sonar_lo = Param(vector=True, doc="sonar: each sector's lower bearing, rad")
    sonar_hi = Param(vector=True, doc="sonar: each sector's upper bearing, rad")
    sonar_lo_c = Param(vector=True, doc="cos of sonar_lo")
    sonar_lo_s = Param(vector=True, doc="sin of sonar_lo")
    sonar_hi_c = Param(vector=True, doc="cos of sonar_hi")
    sonar_hi_s = Param(vector=True, doc="sin of sonar_hi")
    sonar_reach2 = Param(doc="(sonar_range + 2 RR)^2: robot centres within this echo, m^2")
    body_d = Param(doc="2 RR: centre distance of two touching bodies, m")
    R2 = Param(doc="R^2, m^2")
    cam_r = Param(doc="camera range, m")
    cam_r2 = Param(doc="camera range squared, m^2")
    cam_cos = Param(doc="cos of the camera's half-angle")
    cam_cos2 = Param(doc="cos^2 of the camera's half-angle")
    cam_sin = Param(doc="sin of the camera's half-angle")
    grip_near = Param(doc="break-beam: the jaws' near edge ahead of the centre, m")
    grip_far = Param(doc="break-beam: the jaws' far edge, m")
    grip_half = Param(doc="break-beam: half the jaws' width, m")
    grip_far2 = Param(doc="grip_far^2 + grip_half^2: the jaws lie within this, m^2")
    grip_reach = Param(doc="sqrt(grip_far2), m")
    cam_detect = Param(doc="camera_detect_probability")
    cam_near = Param(doc="camera_near_range, m")
    cam_far_q = Param(doc="1 - camera_far_detect_probability")
    cam_falloff_span = Param(doc="the falloff's denominator: R - n (linear), 1 - n/R (size)")
    cam_misclass = Param(doc="camera_misclassify_probability")
    puck_r = Param(doc="puck radius (occlusion), m")
    puck_r2 = Param(doc="puck radius squared, m^2")
    rr_sq = Param(doc="RR^2 (occlusion by robot bodies), m^2")
    # run-time code switches of the camera's and the odometer's noise (kernels.params.Switch)
    cam_occlusion = Switch(doc="camera_occlusion: OCCLUSION_NONE, _CENTRE or _FULL")
    cam_pucks_occlude = Switch(doc="1: pucks occlude other pucks (with occlusion on)")
    cam_falloff = Switch(doc="camera_falloff: FALLOFF_LINEAR or FALLOFF_SIZE")
    cam_falloff_on = Switch(doc="1: detection falls off with range")
    cam_random = Switch(doc="1: detection draws at observations (a miss probability or a "
                            "falloff)")
    cam_misclass_on = Switch(doc="1: colours are misclassified with cam_misclass")
    odo_noisy = Switch(doc="1: the odometer's scale is noisy (odo_scale)")

    def _configure_sensors(self, sc) -> None:
        """Sensor geometry (compile-time constants)."""
        sen = sc.sensors
        self.sonar_range = float(sen.sonar_range)
        n_son = int(sen.sonar_count)
        fov = math.radians(sen.sonar_fov_deg)
        bw = fov / n_son  # each transducer covers its share of the ring: full coverage
        self.sonar_lo = [-0.5 * fov + k * bw for k in range(n_son)]
        self.sonar_hi = [-0.5 * fov + (k + 1) * bw for k in range(n_son)]
        self.sonar_lo_c = [math.cos(a) for a in self.sonar_lo]
        self.sonar_lo_s = [math.sin(a) for a in self.sonar_lo]
        self.sonar_hi_c = [math.cos(a) for a in self.sonar_hi]
        self.sonar_hi_s = [math.sin(a) for a in self.sonar_hi]
        self.sonar_reach2 = (self.sonar_range + 2.0 * self.RR) ** 2
        self.body_d = 2.0 * self.RR
        self.R2 = self.R * self.R
        self.rr_sq = self.RR * self.RR
        self.cam_r2 = float(sen.camera_range) ** 2
        cam_half = 0.5 * math.radians(sen.camera_fov_deg)
        #: code switches of the cone test and its bounding box (a cone wider than a half-plane)
        self.cam_narrow = cam_half < 0.5 * math.pi
        self.cam_wide = cam_half >= 0.5 * math.pi
        self.cam_half = cam_half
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
        self._configure_camera_noise(sen)

    def _configure_camera_noise(self, sen) -> None:
        """What an observation's camera records beyond the ideal cone: occlusion, the
        detection probability (fixed and range falloff), colour misclassification, and
        odometry noise (:mod:`lmms.kernels.physics`). Each feature is a run-time
        :class:`~lmms.kernels.params.Switch`, on only when its fields leave the paper's
        perfect camera: every sensing option runs on one compiled kernel set (a specialised
        world compiles the choices in)."""
        self.cam_occlusion = OCCLUSIONS[sen.camera_occlusion]
        self.cam_pucks_occlude = int(bool(sen.camera_pucks_occlude) and (
            self.cam_occlusion != OCCLUSION_NONE))
        self.cam_detect = float(sen.camera_detect_probability)
        self.cam_near = float(sen.camera_near_range)
        cam_far_p = float(sen.camera_far_detect_probability)
        self.cam_far_q = 1.0 - cam_far_p
        self.cam_falloff = FALLOFFS[sen.camera_falloff]
        # the falloff's denominators: (R - n) for linear, (1 - n/R) for apparent size
        self.cam_falloff_on = int(cam_far_p < 1.0 and self.cam_near < self.cam_r)
        self.cam_falloff_span = (self.cam_r - self.cam_near if self.cam_falloff == FALLOFF_LINEAR
                                 else 1.0 - self.cam_near / self.cam_r)
        #: detection draws at observations (a miss probability or a range falloff)
        self.cam_random = int(self.cam_detect < 1.0 or self.cam_falloff_on != 0)
        self.cam_misclass = float(sen.camera_misclassify_probability)
        self.cam_misclass_on = int(self.cam_misclass > 0.0)
        self.odo_noise = float(sen.odometry_noise)
        self.odo_noisy = int(self.odo_noise > 0.0)
        self.odo_scale = self.odo_noise * math.sqrt(3.0)
        # occluders are found in the cone's grid cells widened by one cell: the cells must be
        # wider than any occluder's reach beyond the cone (an occluder radius plus a target
        # radius, for the "full" lines of sight to the target's edges)
        self.puck_r = 0.5 * float(self.sc.pucks.diameter)
        self.puck_r2 = self.puck_r * self.puck_r
        self.occl_reach = self.RR + max(self.RR, self.puck_r)

    # ------------------------------------------------------------------ observations

    @ti.func
    def detect_probability(self, d2):
        """Probability that an object whose centre is sqrt(d2) m from the observer's is
        recorded (before occlusion): ``camera_detect_probability`` times the range falloff,
        1 up to ``camera_near_range`` and ``camera_far_detect_probability`` at the camera's
        range, linear in distance or in apparent size (1/d) between."""
        p = ti.cast(self.cam_detect, ti.f32)
        if self.cam_falloff_on:
            d = ti.sqrt(d2)
            if d > self.cam_near:
                f = 0.0
                if self.cam_falloff == FALLOFF_LINEAR:
                    f = (d - self.cam_near) / self.cam_falloff_span
                else:
                    f = (1.0 - self.cam_near / d) / self.cam_falloff_span
                p *= 1.0 - self.cam_far_q * ti.min(1.0, f)
        return p

    @ti.func
    def camera_records(self, e, i, t, other, purpose: ti.template(), dx, dy, c, s):
        """Is an object at (dx, dy) from observer slot i, inside the cone, recorded at this
        observation (tick t)? The detection draw is keyed by (observer id, tick, ``other``:
        the puck index or the robot id) and ``purpose`` (DETECT_PUCK or DETECT_ROBOT).
        Only called when detection is random (``cam_random``)."""
        u = rng.uniform_of(self.seed, self.run_id[e], self.rid[e, i], t, purpose, other)
        return u < self.detect_probability(dx * dx + dy * dy)

    @ti.func
    def reported_colour(self, e, i, t, other, purpose: ti.template(), v):
        """The colour recorded for an object of true colour v: with probability
        ``camera_misclassify_probability`` uniformly one of the other K - 1 colours (one draw,
        keyed like :meth:`camera_records`: its value below the probability also picks the
        colour), else v."""
        out = v
        if self.cam_misclass_on:
            u = rng.uniform_of(self.seed, self.run_id[e], self.rid[e, i], t, purpose, other)
            if u < self.cam_misclass:
                if ti.static(self.K == 2):
                    out = 1 - v
                else:
                    k = ti.min(self.K - 2, ti.cast(u / self.cam_misclass * (self.K - 1),
                                                   ti.i32))
                    out = (v + 1 + k) % self.K
        return out

    @ti.func
    def sight_hits(self, qx, qy, rad2, ax, ay):
        """Does a disc of squared radius rad2 centred at (qx, qy) touch the line of sight
        from the observer (the origin) to the point (ax, ay)?"""
        a2 = ax * ax + ay * ay
        lam = ti.max(0.0, ti.min(1.0, (qx * ax + qy * ay) / ti.max(a2, 1e-12)))
        ex = qx - lam * ax
        ey = qy - lam * ay
        return ex * ex + ey * ey < rad2

    @ti.func
    def occluder_blocks(self, qx, qy, rad2, ax, ay, nx, ny):
        """Which of the observation's lines of sight a disc of squared radius rad2 at
        (qx, qy) covers: to the target's centre (ax, ay) and, for "full", to its edges
        (ax, ay) +- (nx, ny). Returns three 0/1 flags (centre, one edge, the other)."""
        b0 = 0
        b1 = 0
        b2 = 0
        if self.sight_hits(qx, qy, rad2, ax, ay):
            b0 = 1
        if self.cam_occlusion == OCCLUSION_FULL:
            if self.sight_hits(qx, qy, rad2, ax + nx, ay + ny):
                b1 = 1
            if self.sight_hits(qx, qy, rad2, ax - nx, ay - ny):
                b2 = 1
        return b0, b1, b2

    @ti.func
    def occluded(self, e, i, x, y, c, s, ax, ay, r_t, robot_j, puck_p,
                 robot_parallel: ti.template()):
        """Is the object at (ax, ay) from observer slot i (at (x, y), heading (c, s)), of
        radius r_t, hidden by robot bodies (or, with ``camera_pucks_occlude``, by pucks)?
        ``robot_j`` / ``puck_p``: the target's own robot slot / puck index (-1 if it is not
        one), which never hides itself. Occluders: every robot but the observer that is not
        GONE (a stopped robot's body still blocks the view), and with
        ``camera_pucks_occlude`` every other puck when the target is a puck, except pucks
        under the observer's own body. Robot-parallel: the candidates come from the grid
        cells under the cone widened by one cell on each side, a superset of every disc that
        can touch a line of sight, so both drivers give the same answer."""
        b0 = 0
        b1 = 0
        b2 = 0
        a = ti.sqrt(ax * ax + ay * ay)
        nx = -ay / ti.max(a, 1e-6) * r_t
        ny = ax / ti.max(a, 1e-6) * r_t
        rr2 = self.rr_sq
        if ti.static(robot_parallel):
            jx0, jx1, jy0, jy1 = self.cone_box(x, y, c, s, self.inv_rcell, self.RG)
            jx0 = ti.max(0, jx0 - 1)
            jx1 = ti.min(self.RG - 1, jx1 + 1)
            jy0 = ti.max(0, jy0 - 1)
            jy1 = ti.min(self.RG - 1, jy1 + 1)
            for cy in range(jy0, jy1 + 1):
                lo, hi = self.robot_row(e, cy, jx0, jx1)
                for k in range(lo, hi):
                    j = self.rg_idx[e, k]
                    if j != i and j != robot_j and self.alive[e, j] != 0:
                        h0, h1, h2 = self.occluder_blocks(self.rx[e, j] - x,
                                                          self.ry[e, j] - y, rr2, ax, ay,
                                                          nx, ny)
                        b0 |= h0
                        b1 |= h1
                        b2 |= h2
        else:
            for j in range(self.N):
                if j != i and j != robot_j and self.alive[e, j] != 0:
                    h0, h1, h2 = self.occluder_blocks(self.rx[e, j] - x, self.ry[e, j] - y,
                                                      rr2, ax, ay, nx, ny)
                    b0 |= h0
                    b1 |= h1
                    b2 |= h2
        if self.cam_pucks_occlude:
            if puck_p >= 0:
                pr2 = self.puck_r2
                if ti.static(robot_parallel):
                    ix0, ix1, iy0, iy1 = self.cone_box(x, y, c, s, self.inv_cell, self.G)
                    ix0 = ti.max(0, ix0 - 1)
                    ix1 = ti.min(self.G - 1, ix1 + 1)
                    iy0 = ti.max(0, iy0 - 1)
                    iy1 = ti.min(self.G - 1, iy1 + 1)
                    for src in range(self.NSRC):
                        F = self.src_factor(src)
                        for tk in range(self.K):
                            for cy in range(iy0 // F, iy1 // F + 1):
                                lo, hi = self.src_row(src, e, tk, cy, ix0 // F, ix1 // F)
                                for k in range(lo, hi):
                                    gp, gxk, gyk = self.src_item(src, e, k)
                                    if gp != puck_p:
                                        qx = gxk - x
                                        qy = gyk - y
                                        if qx * qx + qy * qy >= rr2:
                                            h0, h1, h2 = self.occluder_blocks(
                                                qx, qy, pr2, ax, ay, nx, ny)
                                            b0 |= h0
                                            b1 |= h1
                                            b2 |= h2
                else:
                    for q in range(self.P):
                        if q != puck_p and self.ptype[e, q] >= 0:
                            qx = self.px[e, q] - x
                            qy = self.py[e, q] - y
                            if qx * qx + qy * qy >= rr2:
                                h0, h1, h2 = self.occluder_blocks(qx, qy, pr2, ax, ay, nx,
                                                                  ny)
                                b0 |= h0
                                b1 |= h1
                                b2 |= h2
        hidden = False
        if self.cam_occlusion == OCCLUSION_FULL:
            hidden = b0 + b1 + b2 == 3
        else:
            hidden = b0 != 0
        return hidden

    @ti.func
    def sees_puck(self, e, i, t, x, y, c, s, p, dx, dy, robot_parallel: ti.template()):
        """Observation: is puck p, at (dx, dy) from observer slot i, recorded? In the cone,
        not occluded (if occlusion is on) and detected (if detection is random)."""
        ok = self.in_cone(dx, dy, c, s)
        if ti.static(self.walls_on):
            if ok:
                ok = self.sight_clear(x, y, x + dx, y + dy)
        if self.cam_occlusion != OCCLUSION_NONE:
            if ok:
                if self.occluded(e, i, x, y, c, s, dx, dy, self.puck_r, -1, p,
                                 robot_parallel):
                    ok = False
        if self.cam_random:
            if ok:
                ok = self.camera_records(e, i, t, p, rng.DETECT_PUCK, dx, dy, c, s)
        return ok

    @ti.func
    def sees_robot(self, e, i, t, x, y, c, s, j, dx, dy, robot_parallel: ti.template()):
        """Observation: is the beacon of robot slot j, at (dx, dy) from observer slot i,
        recorded? In the cone, not occluded (if occlusion is on) and detected (if detection
        is random; the draw is keyed by robot j's id)."""
        ok = self.in_cone(dx, dy, c, s)
        if ti.static(self.walls_on):
            if ok:
                ok = self.sight_clear(x, y, x + dx, y + dy)
        if self.cam_occlusion != OCCLUSION_NONE:
            if ok:
                if self.occluded(e, i, x, y, c, s, dx, dy, self.RR, j, -1, robot_parallel):
                    ok = False
        if self.cam_random:
            if ok:
                ok = self.camera_records(e, i, t, self.rid[e, j], rng.DETECT_ROBOT, dx, dy,
                                         c, s)
        return ok

    # ------------------------------------------------------------------ camera, jaws

    @ti.func
    def in_cone(self, dx, dy, c, s):
        """Is the point (dx, dy) relative to the robot inside the camera cone?"""
        return self.cone_hit(dx * dx + dy * dy, dx * c + dy * s) != 0

    @ti.func
    def in_jaws(self, dx, dy, c, s):
        """Does a puck centre at (dx, dy) relative to the robot break the beam?"""
        return self.jaws_hit(dx * c + dy * s, c * dy - s * dx) != 0

    @ti.func
    def cone_hit(self, d2, f):
        """The cone test of a point at squared distance ``d2`` m^2 and ``f`` m ahead, as an
        integer 0/1 computed without branches (:meth:`puck_scan`'s branch-free form selects
        on it; :meth:`in_cone` is the same test of an offset)."""
        res = 0
        if ti.static(self.cam_narrow):
            res = (d2 <= self.cam_r2) & (f > 0.0) & (f * f >= self.cam_cos2 * d2)
        else:
            res = (d2 <= self.cam_r2) & (f >= self.cam_cos * ti.sqrt(d2))
        return res

    @ti.func
    def jaws_hit(self, f, l):
        """The break-beam test of a point ``f`` m ahead and ``l`` m to the left, as an integer
        0/1 without branches (:meth:`in_jaws` is the same test of an offset)."""
        return ((f >= self.grip_near) & (f <= self.grip_far)
                & (ti.abs(l) <= self.grip_half))

    @ti.func
    def puck_scan(self, e, i, x, y, c, s, task, branch_free: ti.template()):
        """The break-beam (lowest-index puck between the jaws) and the nearest puck of the
        desired type in the camera cone (ties: lowest index). The jaws lie within
        ``grip_reach`` of the centre, so the beam looks only at the cells around the robot;
        the servo search only at the desired type's cells under the cone's bounding box.
        ``branch_free`` (compile time; the robot-parallel driver's choice): every candidate
        is tested against the cone and the results selected rather than branched on -
        whether a puck is in the cone or nearer is a coin toss to the branch predictor, and
        at 2 x 10^4 - 10^6 robots this form is 10-14 % faster a robot-tick; in the env
        driver's small arenas the branches pay (the branch-free form is ~6 % slower there).
        In the servo loop both forms test the jaws only within ``grip_reach``: few
        candidates are, so that branch is predictable (branching on it instead of
        selecting: -3 % CPU a robot-tick at 2 x 10^5 robots on one thread, within the noise
        at 10^6 on two). Both forms make the same comparisons, so their results are
        identical (the drivers' bit-identity tests compare them).
        Returns (beam puck or -1, found flag, forward and left offsets of the target in m)."""
        beam_p = self.P
        bx0 = self.cell_index(x - self.grip_reach)
        bx1 = self.cell_index(x + self.grip_reach)
        by0 = self.cell_index(y - self.grip_reach)
        by1 = self.cell_index(y + self.grip_reach)
        # the desired type's jaws are checked in the servo loop below (the jaws lie inside
        # the camera cone); here only the other types, if any colour can be grasped
        if self.grasp_any:
            for src in range(self.NSRC):
                F = self.src_factor(src)
                for tk in range(self.K):
                    if tk != task:
                        for cy in range(by0 // F, by1 // F + 1):
                            lo, hi = self.src_row(src, e, tk, cy, bx0 // F, bx1 // F)
                            for k in range(lo, hi):
                                gp, gxk, gyk = self.src_item(src, e, k)
                                dx = gxk - x
                                dy = gyk - y
                                if ti.static(branch_free):
                                    beam_p = ti.select(
                                        self.jaws_hit(dx * c + dy * s, c * dy - s * dx),
                                        ti.min(beam_p, gp), beam_p)
                                elif self.in_jaws(dx, dy, c, s):
                                    beam_p = ti.min(beam_p, gp)
        ix0, ix1, iy0, iy1 = self.cone_box(x, y, c, s, self.inv_cell, self.G)
        best = FAR
        best_p = self.P
        bdx = 0.0  # the target's offset, turned into forward and left offsets at the end
        bdy = 0.0
        for src in range(self.NSRC):
            F = self.src_factor(src)
            for cy in range(iy0 // F, iy1 // F + 1):
                # the desired type's pucks of one grid row are contiguous in the sorted arrays
                lo, hi = self.src_row(src, e, task, cy, ix0 // F, ix1 // F)
                for k in range(lo, hi):
                    gp, gxk, gyk = self.src_item(src, e, k)
                    dx = gxk - x
                    dy = gyk - y
                    d2 = dx * dx + dy * dy
                    # the jaws, in both forms: only candidates within their reach, which
                    # few are, so this branch is predictable (unlike the cone test's outcome)
                    if d2 <= self.grip_far2:
                        if self.in_jaws(dx, dy, c, s):
                            beam_p = ti.min(beam_p, gp)
                    if ti.static(branch_free):
                        better = (self.cone_hit(d2, dx * c + dy * s) & (d2 <= best)
                                  & ((d2 < best) | (gp < best_p)))
                        if ti.static(self.walls_on):
                            # a puck behind a wall is not servoed to (tested only for a
                            # candidate that would win: the nearest visible one wins)
                            if better != 0:
                                if not self.sight_clear(x, y, gxk, gyk):
                                    better = 0
                        best = ti.select(better, d2, best)
                        best_p = ti.select(better, gp, best_p)
                        bdx = ti.select(better, dx, bdx)
                        bdy = ti.select(better, dy, bdy)
                    else:
                        if d2 <= self.cam_r2 and d2 <= best:
                            if (d2 < best or gp < best_p) and self.in_cone(dx, dy, c, s):
                                vis = True
                                if ti.static(self.walls_on):  # not behind a wall
                                    vis = self.sight_clear(x, y, gxk, gyk)
                                if vis:
                                    best = d2
                                    best_p = gp
                                    bdx = dx
                                    bdy = dy
        found = 0
        bf = 0.0
        bl = 0.0
        if best_p < self.P:  # some puck was taken (every index is below P)
            found = 1
            bf = bdx * c + bdy * s
            bl = c * bdy - s * bdx
        if beam_p == self.P:
            beam_p = -1
        return beam_p, found, bf, bl

    # ------------------------------------------------------------------ sonar

    @ti.func
    def sonar(self, e, i, x, y, c, s, robot_parallel: ti.template()):
        """Nearest echo over the sonar ring: (distance from the body surface in m, bearing in
        rad, positive to the left). Each transducer covers an equal share of the ring's span;
        walls and robots echo, pucks do not. Returns (FAR, 0) when nothing is in range.
        Candidate robots: the robot grid (robot-parallel) or the neighbour list.
        Robot-parallel, as a by-product for :meth:`PhysicsMixin.resolve`: ``move_free[e, i]``
        = 1 when no other body's centre is within ``free_r`` (collision reach plus a
        rounding margin), so no move of this tick can make them overlap."""
        best = FAR
        bear = 0.0
        if ti.static(self.circle_wall):
            best, bear = self.sonar_wall(x, y, c, s)
        if ti.static(self.walls_on):
            best, bear = self.sonar_caps(x, y, c, s, best, bear)
        bj = -1  # the wall counts as index -1: it wins exact ties
        if ti.static(robot_parallel):
            # the same loop is the collision broad phase: the nearest body in any direction
            # decides whether resolve must scan the grid for this robot (``move_free``)
            near2 = FAR
            ix0, ix1, iy0, iy1 = self.robot_cells_near(x, y)
            for cy in range(iy0, iy1 + 1):
                lo, hi = self.robot_row(e, cy, ix0, ix1)
                for k in range(lo, hi):
                    j = self.rg_idx[e, k]
                    if j != i:
                        best, bear, bj = self.sonar_robot(e, j, x, y, c, s, best, bear, bj)
                        dx = self.rx[e, j] - x
                        dy = self.ry[e, j] - y
                        near2 = ti.min(near2, dx * dx + dy * dy)
            self.move_free[e, i] = ti.cast(near2 >= self.free_r2, ti.i8)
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
                    ca = self.sonar_lo_c[k]
                    sa = self.sonar_lo_s[k]
                elif beta > hi and beta - hi < gap:
                    gap = beta - hi
                    ang = hi
                    ca = self.sonar_hi_c[k]
                    sa = self.sonar_hi_s[k]
            dist = 0.0
            if gap == 0.0:  # the outward direction itself: the wall is R - rho away
                dist = self.R - rho - self.RR
            else:
                ux = c * ca - s * sa
                uy = s * ca + c * sa
                pu = x * ux + y * uy
                dist = -pu + ti.sqrt(ti.max(0.0, pu * pu + self.R2 - rho2)) - self.RR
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
        if d2 < self.sonar_reach2:
            d = ti.sqrt(d2)
            bj = fastmath.atan2(c * dy - s * dx, dx * c + dy * s)
            half = ti.asin(ti.min(1.0, self.RR / ti.max(d, 1e-6)))
            seen = False
            for k in ti.static(range(len(self.sonar_lo))):
                if bj + half >= self.sonar_lo[k] and bj - half <= self.sonar_hi[k]:
                    seen = True
            dist = d - self.body_d
            me = self.rid[e, j]
            if seen and (dist < best or (dist == best and me < best_j)):
                nb = dist
                nbear = bj
                nj = me
        return nb, nbear, nj

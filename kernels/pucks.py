"""The foraging task's rules (ARGoS's "loop functions"): grasped pucks are consumed and
respawn.

A robot in Grasping claims the puck between its jaws (``pclaim``: the lowest robot id wins,
by atomic min during the tick). After the tick's moves each claimed puck is consumed, counted
as collected for its type, and at once a puck of the same type appears at a uniformly random
spot at least ``wall_clearance`` from the wall, clear of every robot body and of the pucks
not being respawned this tick. The puck count of each type therefore stays constant. With
puck sources (``[[pucks.sources]]``), a puck's slot says which source it belongs to, and it
respawns in that source's region (:meth:`lmms.kernels.walls.WallsMixin.source_point`).
"""

import math

import taichi as ti

from lmms.kernels import rng
from lmms.kernels.params import I32, Param


class PucksMixin:
    """Consume and respawn. Mixed into :class:`World`."""

    PR = Param(doc="puck radius, m")
    puck_lim = Param(doc="pucks lie within this radius (the wall clearance of their centres), m")
    respawn_attempts = Param(I32, doc="tries to find a free spot for a respawned puck")
    puck_robot_d2 = Param(doc="(RR + PR)^2: a puck overlaps a robot body below this, m^2")
    puck_puck_d2 = Param(doc="(2 PR)^2: two pucks overlap below this squared distance, m^2")

    def _configure_pucks(self, sc) -> None:
        """Puck geometry and the respawn's bounds."""
        self.PR = 0.5 * float(sc.pucks.diameter)  # puck radius, m
        # pucks lie within this radius (the wall clearance of their centres)
        self.puck_lim = self.R - max(self.PR, float(sc.pucks.wall_clearance))
        self.respawn_attempts = 64
        self.puck_robot_d2 = (self.RR + self.PR) ** 2
        self.puck_puck_d2 = (2.0 * self.PR) ** 2

    @ti.func
    def consume(self, e, p, t, robot_parallel: ti.template()):
        """A claimed puck is consumed and respawned, same type, at a random free spot."""
        self.acc_collected[e, self.ptype[e, p]] += 1
        self.respawn(e, p, t, robot_parallel)
        if ti.static(self.incremental):
            self.puck_moved(e, p)  # patch the puck grid (robot-parallel driver)
        else:
            self.g_dirty[e] = 1  # re-sort it after the tick

    @ti.func
    def respawn(self, e, p, t, robot_parallel: ti.template()):
        """Uniform point on the floor (a puck of a source: in its region's free floor),
        clear of every robot body and of the pucks not being respawned this tick; up to
        ``respawn_attempts`` tries (counted if all fail). Where all fail in an arena with
        walls, a fallback cell of free floor (:meth:`WallsMixin.respawn_fallback`), so the
        puck never lands in a wall; in the paper's circle the last draw (always inside)."""
        run = self.run_id[e]
        lim = self.puck_lim
        nx = 0.0
        ny = 0.0
        done = False
        src = -1
        if ti.static(self.walls_on):
            src = self.puck_source(p)  # a source's puck respawns in its region
        for a in range(self.respawn_attempts):
            if not done:
                u1 = rng.uniform(self.seed, run, p, t, rng.RESPAWN_BASE + 2 * a)
                u2 = rng.uniform(self.seed, run, p, t, rng.RESPAWN_BASE + 2 * a + 1)
                if ti.static(self.circle_wall):
                    r = lim * ti.sqrt(u1)
                    ang = 2.0 * math.pi * u2
                    nx = r * ti.cos(ang)
                    ny = r * ti.sin(ang)
                else:  # uniform in the floor's bounding box
                    nx = self.box_x0 + self.box_w * u1
                    ny = self.box_y0 + self.box_h * u2
                if ti.static(self.walls_on):
                    inside = True
                    if src >= 0:
                        nx, ny, inside = self.source_point(src, u1, u2)
                    # free floor at the clearance first (cheap), then clear of the bodies
                    done = inside and self.on_floor(nx, ny, self.puck_clear)
                    if done:
                        done = self.spot_is_free(e, p, nx, ny, robot_parallel)
                else:
                    done = self.spot_is_free(e, p, nx, ny, robot_parallel)
        if not done:
            self.count_respawn_failure(e)
            if ti.static(self.walls_on):
                # never left in a wall: a free-floor fallback cell of its target
                nx, ny, _ = self.respawn_fallback(e, p, t, src, robot_parallel)
        self.px[e, p] = nx
        self.py[e, p] = ny

    @ti.func
    def spot_is_free(self, e, p, nx, ny, robot_parallel: ti.template()):
        """Is (nx, ny) clear of every robot body and of every other puck that stays?"""
        free = True
        rr2 = self.puck_robot_d2
        pp2 = self.puck_puck_d2
        if ti.static(robot_parallel):
            # grids: robots moved at most vmax*dt since theirs was built, far less
            # than half a cell, so the 2 x 2 cells around the spot hold every candidate
            ix0, ix1, iy0, iy1 = self.robot_cells_near(nx, ny)
            for cy in range(iy0, iy1 + 1):
                lo, hi = self.robot_row(e, cy, ix0, ix1)
                for k in range(lo, hi):
                    j = self.rg_idx[e, k]
                    dx = self.rx[e, j] - nx
                    dy = self.ry[e, j] - ny
                    if dx * dx + dy * dy < rr2:
                        free = False
            hx = self.cell_index(nx)
            hy = self.cell_index(ny)
            hx0 = ti.max(0, hx - 1)
            hx1 = ti.min(self.G - 1, hx + 1)
            hy0 = ti.max(0, hy - 1)
            hy1 = ti.min(self.G - 1, hy + 1)
            # both puck sources; a puck being respawned this tick (claimed) does not count,
            # wherever its copy is
            for src in range(self.NSRC):
                F = self.src_factor(src)
                for tk in range(self.K):
                    for cy in range(hy0 // F, hy1 // F + 1):
                        lo, hi = self.src_row(src, e, tk, cy, hx0 // F, hx1 // F)
                        for k in range(lo, hi):
                            q, gxk, gyk = self.src_item(src, e, k)
                            if q != p and self.pclaim[e, q] == self.N:
                                dx = gxk - nx
                                dy = gyk - ny
                                if dx * dx + dy * dy < pp2:
                                    free = False
        else:
            for j in range(self.N):
                if self.alive[e, j] != 0:
                    dx = self.rx[e, j] - nx
                    dy = self.ry[e, j] - ny
                    if dx * dx + dy * dy < rr2:
                        free = False
            for q in range(self.P):
                if q != p and self.ptype[e, q] >= 0 and self.pclaim[e, q] == self.N:
                    dx = self.px[e, q] - nx
                    dy = self.py[e, q] - ny
                    if dx * dx + dy * dy < pp2:
                        free = False
        return free

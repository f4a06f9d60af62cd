"""Walls and obstacles in the kernels: collisions, sonar echoes, lines of sight, free floor.

The arena's geometry is data (:mod:`lmms.arena`): capsules (a segment a-b with a radius: a
wall of some thickness; a disc obstacle has a = b; an outline's edges have radius 0) in
fields, binned into a uniform grid of cells laid over the arena's bounding square. Each cell
lists every capsule within the largest query reach of it (:func:`lmms.kernels.shapes.wall_reach`),
so a point query (a collision, a sonar ring, a respawn spot) scans the capsules of one cell
and the number of obstacles does not add to a robot-tick's cost; a line of sight scans the
cells under its bounding box. The paper's empty circle compiles none of this (``walls_on``
False: its kernels are today's, bit for bit); with walls, ``circle_wall`` says whether the
outer wall is still the paper's circle (a circle with pillars) or the outline's capsules.

Every query here visits the capsules in the same order in both drivers (the host built the
lists), so the two drivers give identical results.

Floor or solid: a point's status by the closed boundaries (inside a polygon arena, outside
every rectangle obstacle) comes from its cell's reference point, whose status the host
computed, flipped once per boundary edge that the segment between them crosses (every such
edge is in the cell's list). A respawned puck's spot must be floor and at least the puck
clearance from every capsule, which makes the test exact.
"""

import math

import taichi as ti

from lmms.kernels import fastmath, rng
from lmms.kernels.params import I32, Param
from lmms.kernels.placement import Region

#: "nothing in range" distance, m (as :data:`lmms.kernels.sensors.FAR`)
FAR = 1.0e9
#: fallback cells a failed respawn tries before it takes the last (on free floor, but
#: perhaps on a body: as a failed respawn of the paper's circle does)
FALLBACK_TRIES = 8


class WallsMixin:
    """Wall geometry fields and queries. Mixed into :class:`World`."""

    WG = Param(I32, doc="wall grid: cells along a side")
    inv_wcell = Param(doc="1 / the wall grid's cell size, 1/m")
    puck_clear = Param(doc="a puck centre's clearance from every wall surface, m")
    box_x0 = Param(doc="the floor's bounding box: lowest x, m")
    box_y0 = Param(doc="the floor's bounding box: lowest y, m")
    box_w = Param(doc="the floor's bounding box: width, m")
    box_h = Param(doc="the floor's bounding box: height, m")
    sonar_half_c = Param(doc="cos of half the sonar ring's span")
    sonar_half_s = Param(doc="sin of half the sonar ring's span")

    def _configure_walls(self, sc) -> None:
        """The arena's geometry (host data) and the code switches ``walls_on`` and
        ``circle_wall``; after :meth:`_configure_pucks` (the puck clearance)."""
        from lmms import arena
        from lmms.kernels import shapes

        geom = self._geom = arena.build(sc.arena)
        #: code switches: anything but the paper's empty circle with uniform respawn (puck
        #: sources are read from fields under this switch); the outer wall a circle
        self.walls_on = shapes.has_walls(sc)
        self.circle_wall = geom.circle is not None
        self.puck_clear = max(self.PR, float(sc.pucks.wall_clearance))
        x0, y0, x1, y1 = geom.bbox
        self.box_x0, self.box_y0 = x0, y0
        self.box_w, self.box_h = x1 - x0, y1 - y0
        half = 0.5 * math.radians(sc.sensors.sonar_fov_deg)
        self.sonar_half_c, self.sonar_half_s = math.cos(half), math.sin(half)

    def _configure_wall_grid(self, plan) -> None:
        """The wall grid's side and cell size from the shape plan."""
        self.WG = plan.size.WG
        self.inv_wcell = 1.0 / plan.wcell

    def robot_region(self):
        """Where robots may be placed (:class:`lmms.kernels.placement.Region`: a body's
        radius clear of every wall), or None in the paper's empty circle."""
        if not self.walls_on:
            return None
        return Region(self._geom, self.RR, self.R - self.RR if self.circle_wall else None)

    def puck_region(self):
        """Where pucks may be placed (the puck clearance from every wall), or None in the
        paper's empty circle."""
        if not self.walls_on:
            return None
        return Region(self._geom, self.puck_clear, self.puck_lim if self.circle_wall else None)

    def _fill_walls(self) -> None:
        """Copy the binned geometry into the wall fields (after allocation and when a
        pooled world is handed over: the same engine serves any arena of its classes)."""
        if not self.walls_on:
            return
        from lmms.kernels import shapes

        wg = shapes.wall_grid(self.sc)
        c = self._geom.caps
        n = self._logical[id(self.w_ax)][0]
        import numpy as np

        def pad(a, size, dtype):
            out = np.zeros(size, dtype)
            out[:len(a)] = a
            return out

        for k, f in enumerate((self.w_ax, self.w_ay, self.w_bx, self.w_by, self.w_r)):
            self.store(f, pad(c[:, k], n, np.float32))
        self.store(self.w_par, pad(self._geom.parity, n, np.int32))
        self.store(self.w_start, wg.start.astype(np.int32))
        self.store(self.w_idx, pad(wg.idx, self._logical[id(self.w_idx)][0], np.int32))
        self.store(self.w_refx, wg.ref[:, 0].astype(np.float32))
        self.store(self.w_refy, wg.ref[:, 1].astype(np.float32))
        self.store(self.w_floor, wg.ref_floor.astype(np.int32))
        self._fill_sources(pad)
        self._fill_fallbacks(pad)

    def _fill_sources(self, pad) -> None:
        """Copy the puck sources (:func:`lmms.arena.source_region`) into the source fields:
        their number (0: uniform respawn), region kinds and numbers, puck slot ranges
        (:func:`lmms.scenario.source_slots`) and polygon edges."""
        import numpy as np

        from lmms import arena

        srcs = self.sc.pucks.sources
        cap = self._logical[id(self.src_kind)][0]
        regions = [arena.source_region(src, self.sc.arena) for src in srcs]
        from lmms.scenario import source_slots

        slots = source_slots(self.sc)
        self.store(self.src_n, np.array([len(srcs)], np.int32))
        self.store(self.src_kind, pad([r.kind for r in regions], cap, np.int32))
        f = np.zeros((cap, 6), np.float32)
        for k, r in enumerate(regions):
            f[k] = r.floats()
        self.store(self.src_f, f)
        lo = [a for a, _ in slots] + ([slots[-1][1]] if slots else [])
        self.store(self.src_lo, pad(lo, cap + 1, np.int32))
        counts = [len(r.edges) for r in regions]
        self.store(self.src_e, pad(np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
                                   if regions else [0], cap + 1, np.int32))
        ne = self._logical[id(self.se_f)][0]
        e = np.zeros((ne, 4), np.float32)
        if regions and sum(counts):
            e[:sum(counts)] = np.concatenate([r.edges for r in regions])
        self.store(self.se_f, e)

    def _fill_fallbacks(self, pad) -> None:
        """Copy the respawn targets' fallback cells (:func:`lmms.arena.fallbacks`: each
        source's, then the whole floor's) into ``fb_x``, ``fb_y``, ``fb_lo``, ``fb_h``."""
        import numpy as np

        from lmms import arena

        fbs = arena.fallbacks(self.sc.arena, self.sc.pucks.sources, self.puck_clear,
                              self.puck_lim if self.circle_wall else None)
        n = self._logical[id(self.fb_x)][0]
        xy = np.concatenate([f.centres for f in fbs])
        self.store(self.fb_x, pad(xy[:, 0], n, np.float32))
        self.store(self.fb_y, pad(xy[:, 1], n, np.float32))
        lo = np.concatenate([[0], np.cumsum([len(f.centres) for f in fbs])])
        # without sources the whole floor is target 0 (the source count), as the kernels ask
        self.store(self.fb_lo, pad(lo, self._logical[id(self.fb_lo)][0], np.int32))
        h = np.zeros(self._logical[id(self.fb_h)], np.float32)
        h[:len(fbs)] = [f.cell for f in fbs]
        self.store(self.fb_h, h)

    def puck_sources(self) -> list[tuple[str, int, int]] | None:
        """(name, first slot, end slot) of each puck source, or None without sources (the
        runner recolours a source's pucks in its slots)."""
        srcs = self.sc.pucks.sources
        if not srcs:
            return None
        from lmms.scenario import source_slots

        return [(src.name, lo, hi) for src, (lo, hi) in zip(srcs, source_slots(self.sc),
                                                             strict=True)]

    def source_placement(self, k: int):
        """Where source ``k``'s pucks may be placed (:class:`SourcePlacement`)."""
        from lmms import arena

        return SourcePlacement(self._geom, self.puck_clear,
                               arena.source_region(self.sc.pucks.sources[k], self.sc.arena))

    # ------------------------------------------------------------------ puck sources

    @ti.func
    def puck_source(self, p):
        """The source puck slot ``p`` belongs to, or -1 (no sources: uniform respawn)."""
        src = -1
        for k in range(self.src_n[0]):
            if self.src_lo[k] <= p and p < self.src_lo[k + 1]:
                src = k
        return src

    @ti.func
    def source_point(self, src, u1, u2):
        """The point (m) that draws (u1, u2) map to in source ``src``'s region, and whether
        it lies in the region (a polygon's bounding box is drawn from: the even-odd rule over
        its edges decides) and, in a circular arena, inside the pucks' wall clearance."""
        kind = self.src_kind[src]
        x = 0.0
        y = 0.0
        inside = True
        if kind == 0:  # a disc
            r = self.src_f[src, 2] * ti.sqrt(u1)
            ang = 2.0 * math.pi * u2
            x = self.src_f[src, 0] + r * ti.cos(ang)
            y = self.src_f[src, 1] + r * ti.sin(ang)
        else:  # a parallelogram: a rectangle, or a polygon's bounding box
            x = self.src_f[src, 0] + u1 * self.src_f[src, 2] + u2 * self.src_f[src, 4]
            y = self.src_f[src, 1] + u1 * self.src_f[src, 3] + u2 * self.src_f[src, 5]
            if kind == 2:
                inside = self.source_polygon_odd(src, x, y) == 1
        if ti.static(self.circle_wall):
            inside = inside and ti.sqrt(x * x + y * y) <= self.puck_lim
        return x, y, inside

    @ti.func
    def respawn_ok(self, src, x, y):
        """May a puck of source ``src`` (-1: none, the whole floor) respawn at (x, y) as far
        as walls go: inside its region and the circle's clearance, on free floor?"""
        inside = True
        if src >= 0:
            inside = self.source_contains(src, x, y)
        if ti.static(self.circle_wall):
            inside = inside and ti.sqrt(x * x + y * y) <= self.puck_lim
        return inside and self.on_floor(x, y, self.puck_clear)

    @ti.func
    def respawn_fallback(self, e, p, t, src, robot_parallel: ti.template()):
        """Where puck p goes when none of its respawn draws found free floor: a random
        fallback cell of its target (:func:`lmms.arena.fallback`: source ``src``, or the
        whole floor for -1), the spot jittered over the cell (its centre where the jittered
        spot is not free); up to :data:`FALLBACK_TRIES` cells until one is clear of the
        bodies too. Returns (x, y, clear of the bodies?): the spot is on free floor always."""
        tg = src
        if src < 0:
            tg = self.src_n[0]
        lo = self.fb_lo[tg]
        n = self.fb_lo[tg + 1] - lo
        run = self.run_id[e]
        nx = self.px[e, p]
        ny = self.py[e, p]
        done = False
        for a in range(FALLBACK_TRIES):
            if not done and n > 0:
                base = rng.FALLBACK_BASE + 3 * a
                j = lo + ti.min(n - 1, ti.cast(rng.uniform(self.seed, run, p, t, base) * n,
                                               ti.i32))
                cx = self.fb_x[j]
                cy = self.fb_y[j]
                jx = cx + (rng.uniform(self.seed, run, p, t, base + 1) - 0.5) * self.fb_h[tg, 0]
                jy = cy + (rng.uniform(self.seed, run, p, t, base + 2) - 0.5) * self.fb_h[tg, 1]
                nx = cx
                ny = cy
                if self.respawn_ok(src, jx, jy):
                    nx = jx
                    ny = jy
                done = self.spot_is_free(e, p, nx, ny, robot_parallel)
        return nx, ny, done

    @ti.func
    def source_polygon_odd(self, src, x, y):
        """1 if (x, y) is inside source ``src``'s polygon edges by the even-odd rule (a ray
        to +x crosses an odd number of them), else 0."""
        odd = 0
        for k in range(self.src_e[src], self.src_e[src + 1]):
            ax = self.se_f[k, 0]
            ay = self.se_f[k, 1]
            bx = self.se_f[k, 2]
            by = self.se_f[k, 3]
            if (ay > y) != (by > y):
                if x < ax + (y - ay) * (bx - ax) / (by - ay):
                    odd = 1 - odd
        return odd

    @ti.func
    def source_contains(self, src, x, y):
        """Does source ``src``'s region (its shape, walls and obstacles aside) hold the
        point (x, y), m? A disc: within its radius; a parallelogram: both of its own
        coordinates in [0, 1]; a polygon (or a colour of the map): also the even-odd rule."""
        kind = self.src_kind[src]
        dx = x - self.src_f[src, 0]
        dy = y - self.src_f[src, 1]
        inside = False
        if kind == 0:
            r = self.src_f[src, 2]
            inside = dx * dx + dy * dy <= r * r
        else:
            ax = self.src_f[src, 2]
            ay = self.src_f[src, 3]
            bx = self.src_f[src, 4]
            by = self.src_f[src, 5]
            det = ax * by - ay * bx
            u = (dx * by - dy * bx) / det
            v = (ax * dy - ay * dx) / det
            inside = u >= 0.0 and u <= 1.0 and v >= 0.0 and v <= 1.0
            if inside and kind == 2:
                inside = self.source_polygon_odd(src, x, y) == 1
        return inside

    @ti.func
    def region_of(self, x, y):
        """The region bucket of a robot at (x, y): the first source (in the scenario's
        order) whose region holds it, or the number of sources (in none)."""
        n = self.src_n[0]
        r = n
        for k in range(n):
            if r == n and self.source_contains(k, x, y):
                r = k
        return r

    # ------------------------------------------------------------------ geometry

    @ti.func
    def wall_cell(self, x, y):
        """Wall-grid cell of (x, y) (clamped at the grid's edges)."""
        return (self.grid_index(y, self.inv_wcell, self.WG) * self.WG
                + self.grid_index(x, self.inv_wcell, self.WG))

    @ti.func
    def seg_d2(self, px, py, ax, ay, bx, by):
        """Squared distance from (px, py) to the segment a-b, m^2."""
        dx = bx - ax
        dy = by - ay
        L2 = dx * dx + dy * dy
        t = 0.0
        if L2 > 0.0:
            t = ti.max(0.0, ti.min(1.0, ((px - ax) * dx + (py - ay) * dy) / L2))
        ex = px - (ax + t * dx)
        ey = py - (ay + t * dy)
        return ex * ex + ey * ey

    @ti.func
    def seg_cross(self, ax, ay, bx, by, cx, cy, dx, dy):
        """Do segments a-b and c-d properly cross (each one's ends strictly on either side
        of the other's line)?"""
        d1 = (dx - cx) * (ay - cy) - (dy - cy) * (ax - cx)
        d2 = (dx - cx) * (by - cy) - (dy - cy) * (bx - cx)
        d3 = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        d4 = (bx - ax) * (dy - ay) - (by - ay) * (dx - ax)
        return ((d1 > 0.0) != (d2 > 0.0)) and ((d3 > 0.0) != (d4 > 0.0)) and (
            d1 != 0.0) and (d2 != 0.0) and (d3 != 0.0) and (d4 != 0.0)

    @ti.func
    def wall_hit(self, x, y, clear):
        """Is some wall or obstacle surface nearer than ``clear`` m to (x, y)? (``clear``
        at most the wall reach.)"""
        cid = self.wall_cell(x, y)
        hit = False
        for k in range(self.w_start[cid], self.w_start[cid + 1]):
            w = self.w_idx[k]
            rc = self.w_r[w] + clear
            if self.seg_d2(x, y, self.w_ax[w], self.w_ay[w], self.w_bx[w],
                           self.w_by[w]) < rc * rc:
                hit = True
        return hit

    @ti.func
    def on_floor(self, x, y, clear):
        """Is (x, y) on the floor (by the closed boundaries: reference point and crossing
        parity) and at least ``clear`` m from every capsule's surface?"""
        cid = self.wall_cell(x, y)
        fl = self.w_floor[cid]
        rx = self.w_refx[cid]
        ry = self.w_refy[cid]
        ok = True
        for k in range(self.w_start[cid], self.w_start[cid + 1]):
            w = self.w_idx[k]
            ax = self.w_ax[w]
            ay = self.w_ay[w]
            bx = self.w_bx[w]
            by = self.w_by[w]
            rc = self.w_r[w] + clear
            if self.seg_d2(x, y, ax, ay, bx, by) < rc * rc:
                ok = False
            if self.w_par[w] != 0 and self.seg_cross(rx, ry, x, y, ax, ay, bx, by):
                fl = 1 - fl
        return ok and fl != 0

    @ti.func
    def sight_clear(self, x, y, tx, ty):
        """Is the line of sight from (x, y) to (tx, ty) free of every wall and obstacle?
        The capsules of every wall-grid cell under its bounding box are tested."""
        ix0 = self.grid_index(ti.min(x, tx), self.inv_wcell, self.WG)
        ix1 = self.grid_index(ti.max(x, tx), self.inv_wcell, self.WG)
        iy0 = self.grid_index(ti.min(y, ty), self.inv_wcell, self.WG)
        iy1 = self.grid_index(ti.max(y, ty), self.inv_wcell, self.WG)
        clear = True
        for cy in range(iy0, iy1 + 1):
            for cx in range(ix0, ix1 + 1):
                cid = cy * self.WG + cx
                for k in range(self.w_start[cid], self.w_start[cid + 1]):
                    if clear:
                        w = self.w_idx[k]
                        if self.sight_blocked(w, x, y, tx, ty):
                            clear = False
        return clear

    @ti.func
    def sight_blocked(self, w, x, y, tx, ty):
        """Does capsule w touch the segment (x, y)-(tx, ty)? Its centreline crosses it, or
        an end of either is within the capsule's radius of the other."""
        ax = self.w_ax[w]
        ay = self.w_ay[w]
        bx = self.w_bx[w]
        by = self.w_by[w]
        r = self.w_r[w]
        r2 = r * r
        hit = self.seg_cross(ax, ay, bx, by, x, y, tx, ty)
        if not hit and r > 0.0:
            d2 = ti.min(ti.min(self.seg_d2(ax, ay, x, y, tx, ty),
                               self.seg_d2(bx, by, x, y, tx, ty)),
                        ti.min(self.seg_d2(x, y, ax, ay, bx, by),
                               self.seg_d2(tx, ty, ax, ay, bx, by)))
            hit = d2 < r2
        return hit

    @ti.func
    def sonar_caps(self, x, y, c, s, best, bear):
        """Update the nearest sonar echo (best: from the body surface, m; bear: rad) with
        the capsules near robot (x, y), heading (c, s): the nearest point of a capsule's
        centreline inside the ring's span (less the capsule's radius and the body's), kept
        when within sonar range and strictly nearer (ties go to what came first: the
        circular wall, then capsules in index order). The transducers' sectors tile the span
        without gaps, so the nearest point over all of them is the nearest over the span,
        found in its two halves (each at most 180 degrees: a convex wedge)."""
        cid = self.wall_cell(x, y)
        nb = best
        nbear = bear
        ch = self.sonar_half_c
        sh = self.sonar_half_s
        for k in range(self.w_start[cid], self.w_start[cid + 1]):
            w = self.w_idx[k]
            # the centreline in the robot's frame: f ahead, l to the left
            ux = self.w_ax[w] - x
            uy = self.w_ay[w] - y
            vx = self.w_bx[w] - x
            vy = self.w_by[w] - y
            af = ux * c + uy * s
            al = c * uy - s * ux
            bf = vx * c + vy * s
            bl = c * vy - s * vx
            df = bf - af
            dl = bl - al
            L2 = df * df + dl * dl
            tproj = 0.0
            if L2 > 0.0:
                tproj = -(af * df + al * dl) / L2
            rw = self.w_r[w]
            for half in ti.static(range(2)):
                # right half [-h, 0]: ch l + sh f >= 0 and -l >= 0; left half [0, h]:
                # l >= 0 and sh f - ch l >= 0
                g0 = 0.0
                g1 = 0.0
                h0 = 0.0
                h1 = 0.0
                if ti.static(half == 0):
                    g0 = ch * al + sh * af
                    g1 = ch * bl + sh * bf
                    h0 = -al
                    h1 = -bl
                else:
                    g0 = al
                    g1 = bl
                    h0 = sh * af - ch * al
                    h1 = sh * bf - ch * bl
                t0, t1 = self.clip_half(g0, g1, 0.0, 1.0)
                t0, t1 = self.clip_half(h0, h1, t0, t1)
                if t0 <= t1:
                    t = ti.max(t0, ti.min(t1, tproj))
                    pf = af + t * df
                    pl = al + t * dl
                    dist = ti.sqrt(pf * pf + pl * pl) - rw - self.RR
                    if dist < self.sonar_range and dist < nb:
                        nb = dist
                        nbear = fastmath.atan2(pl, pf)
        return nb, nbear

    @ti.func
    def clip_half(self, g0, g1, t0, t1):
        """Narrow [t0, t1] to where the linear function g(t) = g0 + t (g1 - g0) is >= 0."""
        lo = t0
        hi = t1
        if g0 < 0.0 and g1 < 0.0:
            lo = 1.0
            hi = 0.0
        elif g0 < 0.0:
            lo = ti.max(lo, g0 / (g0 - g1))
        elif g1 < 0.0:
            hi = ti.min(hi, g0 / (g0 - g1))
        return lo, hi

    # ------------------------------------------------------------------ probes (tests)

    def sonar_readings(self):
        """Every robot's sonar reading now, as the next tick's control step would take it
        (env-parallel driver only): (E, N, 2) float32 array of (distance from the body
        surface m, bearing rad); FAR where nothing echoes, 0 for empty slots. For
        hand-placed tests of the echo geometry."""
        import numpy as np

        if self.driver != "env":
            raise ValueError("sonar_readings needs the env-parallel driver")
        out = np.zeros((self.E, self.N, 2), np.float32)
        self._probe_sonar(out)
        return out

    @ti.kernel
    def _probe_sonar(self, out: ti.types.ndarray()):
        for e in range(self.E):
            self.build_neighbours(e)
            for i in range(self.N):
                if self.alive[e, i] != 0:
                    d, b = self.sonar(e, i, self.rx[e, i], self.ry[e, i], self.head_cos[e, i],
                                      self.head_sin[e, i], False)
                    out[e, i, 0] = d
                    out[e, i, 1] = b


class SourcePlacement(Region):
    """A puck source's free floor (:class:`lmms.arena.SourceRegion`): candidates drawn as
    the kernels' respawn draws them, kept inside the region where every wall and obstacle
    is at least ``clear`` m away (and inside the circle's wall clearance)."""

    def __init__(self, geom, clear: float, region):
        super().__init__(geom, clear)
        self.region = region

    def sample(self, g, n: int):
        """n candidate points (x, y arrays) of the region."""
        return self.region.point(g.random(n), g.random(n))

    def free(self, x, y):
        """Which candidates lie in the region, on the free floor at the clearance."""
        from lmms import arena

        return self.region.inside(x, y) & arena.free_mask(self.geom, x, y, self.clear)

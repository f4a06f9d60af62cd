"""Spatial indices: uniform grids over the pucks and the robots, and neighbour lists.

Every query here returns a *superset* of the objects within reach; the callers then test the
exact geometry and break ties by index, so a grid's cell size or the order inside a cell
never changes a result (the property the drivers' bit-identity rests on).

- **Puck grid** (both drivers): the pucks of each environment sorted by (type, cell) with a
  counting sort, stable in puck index, so the pucks of one type in one grid row are
  contiguous (:meth:`GridsMixin.puck_row`). Pucks are static; the env-parallel driver
  re-sorts an environment where a puck moved or changed type (``g_dirty``).
- **Overflow grid** (robot-parallel driver): the puck grid is kept between ticks and patched.
  A respawned puck's slot in the sorted arrays is voided (its copy moved to ``VOID``, where
  no exact test can match it) and the puck goes on the overflow list (``o_list``, at most
  ``OL`` pucks), which is sorted every tick it changes into a coarse grid of ``OF`` x ``OF``
  puck cells (:meth:`GridsMixin.build_overflow`); every query scans both grids
  (:meth:`GridsMixin.src_row`, :meth:`GridsMixin.src_item`). A full list, a perturbation or
  a reset re-sorts the whole grid and empties the list. Both grids together hold every puck
  once with its current position, so the queries still return supersets.
- **Robot grid** (robot-parallel driver): the alive robots by cell, rebuilt every tick
  (counting sort; order inside a cell arbitrary) from counts taken in the previous tick's
  commit loop (``rg_cnt``). Its cells are at least twice the sonar reach, so the 2 x 2
  cells of the quadrant a robot is in hold every robot it can hear, bump into or respawn
  on.
- **Tile order** (robot-parallel driver): every ``reorder_every`` ticks the robots are
  re-sorted in memory tile by tile, for cache locality.
- **Neighbour lists** (env-parallel driver): per robot, the robots within ``nb_r`` at the
  start of the tick.
"""

import taichi as ti

from lmms.kernels import layout, shapes
from lmms.kernels.params import Param

#: where a voided slot of the puck grid puts its copy of the position, m: far outside any
#: arena, so that no exact test (cone, jaws, sight line, overlap) can match it, and its square
#: (1e18) still a finite float32
VOID = 1.0e9


class GridsMixin:
    """Grid constants, grid queries and grid (re)builds. Mixed into :class:`World`."""

    #: the overflow list holds at least this many pucks (tests lower it to force full sorts)
    overflow_min = 64
    #: robot grids of up to this many cells take their prefix sum serially per environment,
    #: larger ones in parallel blocks (tests set 0 to run the parallel path at small sizes)
    serial_scan_max_cells = 1 << 16

    nb_r2 = Param(doc="env-parallel neighbour lists: squared reach, m^2")
    free_r2 = Param(doc="collision broad phase: squared centre distance that cannot close, m^2")
    inv_cell = Param(doc="1 / the puck grid's cell size, 1/m")
    inv_rcell = Param(doc="1 / the robot grid's cell size, 1/m")

    def _configure_grids(self, sc) -> None:
        """Neighbour and collision reach (run-time numbers); the grids' dimensions follow
        from the shape plan (:meth:`_plan_shapes`)."""
        # neighbour lists for sonar and collisions: robots within nb_r at the tick's start
        # (the sonar reach, or the farthest two bodies can close in one tick)
        self.NB = layout.NEIGHBOURS_ENV if self.driver == "env" else 1  # robot driver: grids
        self.nb_r = shapes.neighbour_reach(self.sonar_range, self.RR, self.vmax, self.dt)
        self.nb_r2 = self.nb_r * self.nb_r
        # collision broad phase (robot-parallel): two bodies whose centres are at least free_r
        # apart at a tick's start cannot overlap after it (each moves <= vmax * dt); the
        # margin covers float32 rounding of coordinates up to the arena radius
        self.free_r = 2 * self.RR + 2 * self.vmax * self.dt + 0.01 + 1e-5 * self.R
        self.free_r2 = self.free_r ** 2
        # a multiple of TILE, so that the cells also tile into TILE x TILE blocks
        self.TILE = shapes.TILE
        #: parallel blocks of the prefix sums (:meth:`scan_cells`)
        self.SCAN_BLOCKS = layout.SCAN_BLOCKS
        #: ticks between spatial re-sorts of the robots (robot-parallel driver)
        self.reorder_every = 100
        # robot-parallel driver: the puck grid is patched, not re-sorted, every tick
        self.incremental = self.driver == "robot"
        #: puck sources a query scans: 2 with the overflow grid (0 the sorted puck grid, 1 the
        #: overflow grid), else 1. Queries loop over the sources, and over the types, at run
        #: time (``for src in range(self.NSRC)``): unrolled (``ti.static``), every nested query
        #: (an observation's ranks, its occlusion tests) multiplied the compiled code, and the
        #: kernel with every sensing option took minutes and ~6 GB to compile
        self.NSRC = 2 if self.incremental else 1
        #: overflow grid: OF x OF puck cells per coarse cell; at most OL pucks on the list
        #: (then a full sort: about every OL / (respawns per tick) ticks). P / 32: a longer
        #: list costs every query and its serial sort more than the rarer full sorts save
        #: (10^6 robots, 200 ticks: 29.2-29.5 s at P / 32, 31.2-31.9 s at P / 16)
        self.OF = shapes.OVERFLOW_FACTOR

    def _configure_grid_cells(self, plan) -> None:
        """Cell sizes from the shape plan: the puck grid about one puck per cell, never finer
        than a quarter of the camera range; the robot grid's cells at least twice the
        neighbour reach (plus a rounding margin), so that the 2 x 2 cells of the quadrant a
        point lies in hold every robot within reach (:meth:`robot_cells_near`). Which cell
        size is used never changes a result, only the work a query does."""
        self.cell = plan.cell
        self.rcell = plan.rcell
        # the reciprocals the kernels multiply by (a division per call cost ~4 % of a
        # robot-tick), rounded once from double as the literals they replace were
        self.inv_cell = 1.0 / self.cell
        self.inv_rcell = 1.0 / self.rcell
        #: the robot grid's prefix sum runs serially per environment (one loop, no
        #: thread-pool dispatches) up to this many cells, in SCAN_BLOCKS parallel blocks
        #: above: a code switch, taken from the grid's capacity so a size class shares it
        self.serial_scan = plan.cap.RG * plan.cap.RG <= self.serial_scan_max_cells

    # ------------------------------------------------------------------ cell arithmetic

    @ti.func
    def grid_index(self, v, inv, G):
        """Column (or row) of coordinate v in a G x G grid of cells of size 1 / ``inv`` m
        laid over the arena's bounding square (clamped at the edges). Multiplies by the
        reciprocal: a division per call (kernels are compiled without fast-math) cost ~4 %
        of a robot-tick. Which cell a point on a boundary gets does not matter, only that
        building and querying use this same function (it is monotone in v, so a box's
        corner cells bracket every point inside it)."""
        return ti.max(0, ti.min(G - 1, ti.cast(ti.floor((v + self.R) * inv), ti.i32)))

    @ti.func
    def cell_index(self, v):
        """Puck-grid column (or row) of coordinate v."""
        return self.grid_index(v, self.inv_cell, self.G)

    @ti.func
    def cell_of(self, x, y):
        """Puck-grid cell of (x, y)."""
        return self.cell_index(y) * self.G + self.cell_index(x)

    @ti.func
    def rcell_of(self, x, y):
        """Robot-grid cell of (x, y)."""
        return (self.grid_index(y, self.inv_rcell, self.RG) * self.RG
                + self.grid_index(x, self.inv_rcell, self.RG))

    @ti.func
    def key_of(self, e, p):
        """Puck grid key of puck p: type * G^2 + cell."""
        return self.ptype[e, p] * self.G2 + self.cell_of(self.px[e, p], self.py[e, p])

    @ti.func
    def tile_key(self, x, y):
        """Robot-grid cell of (x, y) numbered tile by tile (TILE x TILE cells, tiles and the
        cells inside them row-major): robots close in this order are close in 2-D, so the
        data their sensing touches stays in cache."""
        T = self.TILE
        cx = self.grid_index(x, self.inv_rcell, self.RG)
        cy = self.grid_index(y, self.inv_rcell, self.RG)
        return ((cy // T) * (self.RG // T) + cx // T) * (T * T) + (cy % T) * T + cx % T

    # ------------------------------------------------------------------ queries

    @ti.func
    def puck_row(self, e, k, cy, ix0, ix1):
        """Range [lo, hi) of the sorted puck arrays holding type-k pucks of row cy,
        columns ix0..ix1."""
        base = k * self.G2 + cy * self.G
        return self.g_start[e, base + ix0], self.g_start[e, base + ix1 + 1]

    @ti.func
    def src_factor(self, src):
        """Puck cells per cell of puck source ``src`` (along each axis): 1 for the sorted
        grid, ``OF`` for the overflow grid."""
        f = 1
        if ti.static(self.incremental):
            if src != 0:
                f = self.OF
        return f

    @ti.func
    def src_row(self, src, e, k, cy, ix0, ix1):
        """Range [lo, hi) of puck source ``src`` holding type-k pucks of its row cy,
        columns ix0..ix1 (in that source's cells: puck cells divided by its factor)."""
        lo = 0
        hi = 0
        if src == 0:
            lo, hi = self.puck_row(e, k, cy, ix0, ix1)
        else:
            if ti.static(self.incremental):
                base = k * self.OG2 + cy * self.OG
                lo = self.o_start[e, base + ix0]
                hi = self.o_start[e, base + ix1 + 1]
        return lo, hi

    @ti.func
    def src_item(self, src, e, k):
        """Slot k of puck source ``src``: (puck index, x, y), the position as the source's
        copy holds it (``VOID`` for a voided slot of the sorted grid)."""
        p = 0
        x = 0.0
        y = 0.0
        if src == 0:
            p = self.g_idx[e, k]
            x = self.g_x[e, k]
            y = self.g_y[e, k]
        else:
            if ti.static(self.incremental):
                p = self.o_idx[e, k]
                x = self.o_x[e, k]
                y = self.o_y[e, k]
        return p, x, y

    @ti.func
    def robot_row(self, e, cy, ix0, ix1):
        """Range [lo, hi) of ``rg_idx`` holding the robots of robot-grid row cy, columns
        ix0..ix1."""
        row = cy * self.RG
        return self.rg_start[e, row + ix0], self.rg_start[e, row + ix1 + 1]

    @ti.func
    def robot_cells_near(self, x, y):
        """Columns and rows (ix0, ix1, iy0, iy1) of the 2 x 2 robot-grid cells around (x, y):
        the cell it lies in and, along each axis, the neighbour on the side of the nearer
        edge (clipped to the grid). They hold every robot within half a cell size of (x, y),
        which the cell size makes at least the neighbour reach ``nb_r``."""
        # the same products as grid_index's, so that floor(ux) is the cell it returns
        ux = (x + self.R) * self.inv_rcell
        uy = (y + self.R) * self.inv_rcell
        gx = self.grid_index(x, self.inv_rcell, self.RG)
        gy = self.grid_index(y, self.inv_rcell, self.RG)
        lx = ti.cast(ux - ti.floor(ux) < 0.5, ti.i32)
        ly = ti.cast(uy - ti.floor(uy) < 0.5, ti.i32)
        return (ti.max(0, gx - lx), ti.min(self.RG - 1, gx + 1 - lx),
                ti.max(0, gy - ly), ti.min(self.RG - 1, gy + 1 - ly))

    @ti.func
    def cone_box(self, x, y, c, s, inv, G):
        """Columns and rows (ix0, ix1, iy0, iy1) of the cells of a G x G grid (cells of
        1 / ``inv`` m) under the bounding box of the camera cone of a robot at (x, y)
        heading (c, s)."""
        rc = self.cam_r
        ch = self.cam_cos
        sh = self.cam_sin
        lx = c * ch - s * sh
        ly = s * ch + c * sh
        rx_ = c * ch + s * sh
        ry_ = s * ch - c * sh
        x0 = ti.min(0.0, rc * ti.min(lx, rx_))
        x1 = ti.max(0.0, rc * ti.max(lx, rx_))
        y0 = ti.min(0.0, rc * ti.min(ly, ry_))
        y1 = ti.max(0.0, rc * ti.max(ly, ry_))
        # an axis direction lies inside the cone if its cosine with the heading >= cos(half)
        if c >= ch:
            x1 = rc
        if -c >= ch:
            x0 = -rc
        if s >= ch:
            y1 = rc
        if -s >= ch:
            y0 = -rc
        if ti.static(self.cam_wide):
            x0, x1, y0, y1 = -rc, rc, -rc, rc
        return (self.grid_index(x + x0, inv, G), self.grid_index(x + x1, inv, G),
                self.grid_index(y + y0, inv, G), self.grid_index(y + y1, inv, G))

    # ------------------------------------------------------------------ builds

    @ti.func
    def scan_cells(self, fill: ti.template(), start: ti.template(), n: ti.template(),
                   on: ti.template(), ne):
        """Exclusive prefix sum of ``fill`` (E, n) into ``start`` (E, n + 1) for the
        first ``ne`` environments with ``on[e] != 0``, in SCAN_BLOCKS parallel blocks; afterwards
        ``fill`` = ``start`` (the scatter cursors of a counting sort). Three parallel loops:
        call it at the top level of a kernel."""
        self.scan_counts(fill, start, n, on, ne, True)

    @ti.func
    def scan_counts(self, counts: ti.template(), start: ti.template(), n: ti.template(),
                    on: ti.template(), ne, cursors: ti.template()):
        """Exclusive prefix sum of ``counts`` (E, n) into ``start`` (E, n + 1), in
        SCAN_BLOCKS parallel blocks; with ``cursors`` the counts are then overwritten by
        the sums (:meth:`scan_cells`), else left as they are (the robot grid's scatter counts
        them back down to zero instead: :meth:`rebuild_robot_grids_parallel`). Top level of
        a kernel only."""
        B = self.SCAN_BLOCKS
        for e, b in ti.ndrange(ne, B):
            if on[e] != 0:
                acc = 0
                for c in range(b * n // B, (b + 1) * n // B):
                    acc += counts[e, c]
                self.scan_sum[e, b] = acc
        for e in range(ne):
            if on[e] != 0:
                acc = 0
                for b in range(B):
                    v = self.scan_sum[e, b]
                    self.scan_sum[e, b] = acc
                    acc += v
                start[e, n] = acc
        for e, b in ti.ndrange(ne, B):
            if on[e] != 0:
                acc = self.scan_sum[e, b]
                for c in range(b * n // B, (b + 1) * n // B):
                    v = counts[e, c]
                    start[e, c] = acc
                    if ti.static(cursors):
                        counts[e, c] = acc
                    acc += v

    @ti.func
    def puck_grid_count(self, e, p):
        """Counting pass of the puck grid's sort: puck p adds one to its cell."""
        if self.ptype[e, p] >= 0:
            ti.atomic_add(self.g_fill[e, self.key_of(e, p)], 1)

    @ti.func
    def puck_grid_scatter(self, e, p):
        """Scatter pass of the puck grid's sort: puck p takes the next slot of its cell and
        a copy of its position (the queries read these contiguous copies); ``g_slot``
        remembers the slot (robot-parallel driver: to void it when the puck moves)."""
        if self.ptype[e, p] >= 0:
            k = ti.atomic_add(self.g_fill[e, self.key_of(e, p)], 1)
            self.g_idx[e, k] = p
            self.g_x[e, k] = self.px[e, p]
            self.g_y[e, k] = self.py[e, p]
            self.g_slot[e, p] = k
        else:
            self.g_slot[e, p] = -1

    @ti.func
    def puck_moved(self, e, p):
        """Robot-parallel driver: puck p (on the grid) has a new position. Void its slot in
        the sorted arrays and put it on the overflow list; a full list marks the
        environment for a full sort (``g_dirty``, ``tick_flags[1]``). Called in parallel, once per
        moved puck; :meth:`build_overflow` then sorts the list."""
        k = self.g_slot[e, p]
        if k >= 0:  # else the puck is on the list already, which reads its position afresh
            self.g_x[e, k] = VOID
            self.g_y[e, k] = VOID
            self.g_slot[e, p] = -1
            n = ti.atomic_add(self.o_n[e], 1)
            if n < self.OL:
                self.o_list[e, n] = p
            else:
                self.g_dirty[e] = 1
                self.tick_flags[1] = 1
        self.o_changed[e] = 1

    @ti.func
    def okey_of(self, e, p):
        """Overflow-grid key of puck p: type * OG^2 + coarse cell."""
        return (self.ptype[e, p] * self.OG2 + (self.cell_index(self.py[e, p]) // self.OF)
                * self.OG + self.cell_index(self.px[e, p]) // self.OF)

    @ti.func
    def build_overflow(self, e):
        """Counting sort of environment e's overflow list by (type, coarse cell), serially
        (the list is short), with copies of the positions; empty after a full sort."""
        n = ti.min(self.o_n[e], self.OL)
        KC = self.K * self.OG2
        for c in range(KC):
            self.o_fill[e, c] = 0
        for j in range(n):
            self.o_fill[e, self.okey_of(e, self.o_list[e, j])] += 1
        acc = 0
        for c in range(KC):
            v = self.o_fill[e, c]
            self.o_start[e, c] = acc
            self.o_fill[e, c] = acc
            acc += v
        self.o_start[e, KC] = acc
        for j in range(n):
            p = self.o_list[e, j]
            c = self.okey_of(e, p)
            k = self.o_fill[e, c]
            self.o_fill[e, c] = k + 1
            self.o_idx[e, k] = p
            self.o_x[e, k] = self.px[e, p]
            self.o_y[e, k] = self.py[e, p]
        self.o_changed[e] = 0

    @ti.func
    def rebuild_grid(self, e):
        """Counting sort of environment e's pucks by (type, cell), stable in puck index:
        serial within the environment (env-parallel driver, and every reset)."""
        G2 = self.K * self.G2
        for c in range(G2):
            self.g_fill[e, c] = 0
        for p in range(self.P):
            self.puck_grid_count(e, p)
        acc = 0
        for c in range(G2):
            self.g_start[e, c] = acc
            acc += self.g_fill[e, c]
            self.g_fill[e, c] = self.g_start[e, c]
        self.g_start[e, G2] = acc
        for p in range(self.P):
            self.puck_grid_scatter(e, p)
        self.g_dirty[e] = 0
        if ti.static(self.incremental):
            self.o_n[e] = 0
            self.build_overflow(e)

    @ti.func
    def rebuild_puck_grids_parallel(self, ne):
        """The same sort in parallel over (environment, puck), for the first ``ne``
        environments whose pucks changed. The order inside a cell is then arbitrary, which no
        query depends on. The caller clears ``g_dirty``. Top level of a kernel only."""
        for e, c in ti.ndrange(ne, self.K * self.G2):
            if self.g_dirty[e] != 0:
                self.g_fill[e, c] = 0
        for e, p in ti.ndrange(ne, self.P):
            if self.g_dirty[e] != 0:
                self.puck_grid_count(e, p)
        self.scan_cells(self.g_fill, self.g_start, self.K * self.G2, self.g_dirty, ne)
        for e, p in ti.ndrange(ne, self.P):
            if self.g_dirty[e] != 0:
                self.puck_grid_scatter(e, p)

    @ti.func
    def merge_puck_grids_parallel(self, ne):
        """The full sort of the first ``ne`` environments marked ``g_dirty`` because their
        overflow list ran full (robot-parallel driver, inside the tick), merged from the
        sorted arrays rather than sorted afresh: a slot that is not voided holds a puck that
        has not moved, so it keeps its cell, and each cell's kept slots are copied in order
        to the cell's new range (sequential passes over cells and slots, no atomics); then
        the moved pucks (``g_slot`` = -1) are scattered by key from their positions. A sort
        by puck index touches the cells at random instead. Same grid as
        :meth:`rebuild_puck_grids_parallel` (the order inside a cell is arbitrary in both);
        not for pucks moved from outside a tick (their slots are not voided: those take the
        full sort). New starts and slots go to ``m_start``, ``m_idx``, ``m_x``, ``m_y`` and
        are copied back. The caller clears ``g_dirty``. Top level of a kernel only."""
        KG = self.K * self.G2
        for e, c in ti.ndrange(ne, KG):
            if self.g_dirty[e] != 0:
                kept = 0
                for k in range(self.g_start[e, c], self.g_start[e, c + 1]):
                    kept += ti.cast(self.g_x[e, k] != VOID, ti.i32)
                self.g_fill[e, c] = kept
        for e, p in ti.ndrange(ne, self.P):
            if self.g_dirty[e] != 0 and self.g_slot[e, p] < 0:
                self.puck_grid_count(e, p)
        self.scan_counts(self.g_fill, self.m_start, KG, self.g_dirty, ne, False)
        for e, c in ti.ndrange(ne, KG):
            if self.g_dirty[e] != 0:
                j = self.m_start[e, c]
                for k in range(self.g_start[e, c], self.g_start[e, c + 1]):
                    if self.g_x[e, k] != VOID:
                        p = self.g_idx[e, k]
                        self.m_idx[e, j] = p
                        self.m_x[e, j] = self.g_x[e, k]
                        self.m_y[e, j] = self.g_y[e, k]
                        self.g_slot[e, p] = j
                        j += 1
                self.g_fill[e, c] = j  # the cursor for this cell's moved pucks
        for e, p in ti.ndrange(ne, self.P):
            # the moved pucks: g_slot < 0 still (the loop above set only the kept ones')
            if self.g_dirty[e] != 0 and self.g_slot[e, p] < 0 and self.ptype[e, p] >= 0:
                j = ti.atomic_add(self.g_fill[e, self.key_of(e, p)], 1)
                self.m_idx[e, j] = p
                self.m_x[e, j] = self.px[e, p]
                self.m_y[e, j] = self.py[e, p]
                self.g_slot[e, p] = j
        for e, k in ti.ndrange(ne, self.P):
            if self.g_dirty[e] != 0 and k < self.m_start[e, KG]:
                self.g_idx[e, k] = self.m_idx[e, k]
                self.g_x[e, k] = self.m_x[e, k]
                self.g_y[e, k] = self.m_y[e, k]
        for e, c in ti.ndrange(ne, KG + 1):
            if self.g_dirty[e] != 0:
                self.g_start[e, c] = self.m_start[e, c]

    @ti.func
    def count_robot(self, e, i):
        """Robot i, if alive, adds one to the count of its robot-grid cell (``rg_cnt``: the
        next robot-grid sort's counts, taken where the robot's position is final)."""
        if self.alive[e, i] != 0:
            ti.atomic_add(self.rg_cnt[e, self.rcell_of(self.rx[e, i], self.ry[e, i])], 1)

    @ti.kernel
    def _count_robots(self):
        """``rg_cnt`` from scratch (before a run of ticks: robots may have been moved, added
        or removed from Python since the last tick's counts)."""
        for e, c in ti.ndrange(self.E, self.RG * self.RG):
            self.rg_cnt[e, c] = 0
        for e, i in ti.ndrange(self.E, self.N):
            self.count_robot(e, i)

    @ti.func
    def rebuild_robot_grids_parallel(self, ne):
        """Counting sort of the alive robots by robot-grid cell, for the first ``ne``
        environments, from the counts in ``rg_cnt`` (zeroed here for the next tick's counts).
        Top level of a kernel only: one or three loops for the prefix sum, one to scatter.
        The order inside a cell is arbitrary (thread timing), which no query depends on."""
        NC = self.RG * self.RG
        if ti.static(self.serial_scan):
            for e in range(ne):
                self.robot_grid_prefix(e)
            for e, i in ti.ndrange(ne, self.N):
                if self.alive[e, i] != 0:
                    k = ti.atomic_add(
                        self.rg_fill[e, self.rcell_of(self.rx[e, i], self.ry[e, i])], 1)
                    self.rg_idx[e, k] = i
        else:
            # a large grid (10^6 robots: 5 x 10^6 cells): the prefix sum reads the counts
            # and writes only the starts; the scatter then counts each cell back down to
            # zero (its slots from the top), which leaves rg_cnt zeroed for the next
            # tick's counts without a pass of its own and without a cursor array
            self.scan_counts(self.rg_cnt, self.rg_start, NC, self.rg_on, ne, False)
            for e, i in ti.ndrange(ne, self.N):
                if self.alive[e, i] != 0:
                    c = self.rcell_of(self.rx[e, i], self.ry[e, i])
                    k = self.rg_start[e, c] + ti.atomic_sub(self.rg_cnt[e, c], 1) - 1
                    self.rg_idx[e, k] = i

    @ti.func
    def robot_grid_prefix(self, e):
        """Serial exclusive prefix sum of environment e's robot-grid counts ``rg_cnt`` into
        ``rg_start`` and the scatter cursors ``rg_fill``; the counts are zeroed for the next
        tick's."""
        NC = self.RG * self.RG
        acc = 0
        for c in range(NC):
            v = self.rg_cnt[e, c]
            self.rg_start[e, c] = acc
            self.rg_fill[e, c] = acc
            self.rg_cnt[e, c] = 0
            acc += v
        self.rg_start[e, NC] = acc

    @ti.func
    def rebuild_robot_grid(self, e):
        """The same counting sort as :meth:`rebuild_robot_grids_parallel`, serially for
        environment e (the grid-serial tick, :meth:`DriversMixin.tick_grid_env`)."""
        self.robot_grid_prefix(e)
        for i in range(self.N):
            if self.alive[e, i] != 0:
                c = self.rcell_of(self.rx[e, i], self.ry[e, i])
                k = self.rg_fill[e, c]
                self.rg_fill[e, c] = k + 1
                self.rg_idx[e, k] = i

    @ti.kernel
    def _rebuild_dirty(self):
        for e in range(self.E):
            if self.g_dirty[e] != 0:
                self.rebuild_grid(e)

    @ti.kernel
    def _perm_spatial(self):
        """``perm``: the robots' slots in tile order (alive robots first, removed ones
        last). A counting sort by tile key, using the robot grid's arrays as scratch (the
        grid is rebuilt at the start of every tick)."""
        for e, c in ti.ndrange(self.E, self.RG * self.RG):
            self.rg_fill[e, c] = 0
        for e, i in ti.ndrange(self.E, self.N):
            if self.alive[e, i] != 0:
                ti.atomic_add(self.rg_fill[e, self.tile_key(self.rx[e, i], self.ry[e, i])], 1)
        self.scan_cells(self.rg_fill, self.rg_start, self.RG * self.RG, self.rg_on, self.E)
        for e, i in ti.ndrange(self.E, self.N):
            if self.alive[e, i] != 0:
                k = ti.atomic_add(self.rg_fill[e, self.tile_key(self.rx[e, i], self.ry[e, i])],
                                  1)
                self.perm[e, k] = i
        for e in range(self.E):  # removed robots go last
            k = self.rg_start[e, self.RG * self.RG]
            for i in range(self.N):
                if self.alive[e, i] == 0:
                    self.perm[e, k] = i
                    k += 1

    @ti.func
    def build_neighbours(self, e):
        """Env-parallel neighbour lists: for each robot, the alive robots within ``nb_r`` at
        the start of the tick, in index order (each pair tested once). A list that would
        exceed ``NB`` entries is marked NB + 1 and its users scan every robot instead."""
        for i in range(self.N):
            self.nb_cnt[e, i] = 0
        r2 = self.nb_r2
        for i in range(self.N):
            if self.alive[e, i] != 0:
                x = self.rx[e, i]
                y = self.ry[e, i]
                for j in range(i + 1, self.N):
                    dx = self.rx[e, j] - x
                    dy = self.ry[e, j] - y
                    if dx * dx + dy * dy < r2 and self.alive[e, j] != 0:
                        self.nb_add(e, i, j)
                        self.nb_add(e, j, i)

    @ti.func
    def nb_add(self, e, i, j):
        """Append robot j to robot i's neighbour list (or mark the list as overflowed)."""
        k = self.nb_cnt[e, i]
        if k < self.NB:
            self.nb_list[e, i, k] = j
            self.nb_cnt[e, i] = k + 1
        else:
            self.nb_cnt[e, i] = self.NB + 1

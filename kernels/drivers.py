"""The two drivers: the order of a tick, written once, run serially or in parallel.

A tick (``dt`` seconds) is synchronous: every robot senses the world as it was at the start
of the tick, then all act. Its phases, in both drivers:

0. indices: neighbour lists (env-parallel) or the robot grid (robot-parallel);
1. :meth:`DriversMixin.sense_act` per robot: the control step (observe, decide, arbitrate)
   and the candidate pose;
2. ``resolve`` per robot: refuse moves into the wall or another robot;
3. ``commit`` per robot: pose, task, odometry;
4. pucks: every claimed puck is consumed and respawns; claims are released;
5. the puck grid, where a puck moved; the sample, at sample boundaries; tick + 1.

``advance_env`` (env-parallel: environments in parallel, many ticks per launch, for many
small runs) and ``tick_robot`` (robot-parallel: one tick per launch, every phase a parallel
loop over (environment, robot) or (environment, claimed puck), for large swarms) call the
same per-robot and per-puck ``ti.func``s, so their results are bit-identical. The
robot-parallel driver keeps its indices between ticks (robot-grid counts taken in the commit
loop, the puck grid patched through an overflow grid: :mod:`lmms.kernels.grids`), lists the
claimed pucks as they are claimed, and counts a sample only in the ticks that take one.
"""

import taichi as ti


class DriversMixin:
    """The env-parallel and robot-parallel loops. Mixed into :class:`World`."""

    @ti.func
    def sense_act(self, e, i, t, robot_parallel: ti.template()):
        """Phase 1 for robot i: the control step, then its candidate pose and task."""
        x = self.rx[e, i]
        y = self.ry[e, i]
        c = self.head_cos[e, i]
        s = self.head_sin[e, i]
        task, v, w = self.control_step(e, i, t, x, y, c, s, robot_parallel)
        self.integrate(e, i, x, y, c, s, v, w)
        self.next_task[e, i] = task

    @ti.kernel
    def advance_env(self, n: ti.i32):
        """Env-parallel driver: environments in parallel, ``n`` ticks serially in each."""
        for e in range(self.E):
            if self.g_dirty[e] != 0:
                self.rebuild_grid(e)
            for _ in range(n):
                self.tick_env(e)

    @ti.func
    def tick_env(self, e):
        """One tick of environment e, serially."""
        t = self.tick[e]
        self.build_neighbours(e)
        for i in range(self.N):
            self.sense_act(e, i, t, False)
        for i in range(self.N):
            self.resolve(e, i, False)
        for i in range(self.N):
            self.commit(e, i)
        for p in range(self.P):
            if self.pclaim[e, p] < self.N:
                self.consume(e, p, t, False)
        for p in range(self.P):
            self.pclaim[e, p] = self.N
        if self.g_dirty[e] != 0:
            self.rebuild_grid(e)
        t1 = t + 1
        self.tick[e] = t1
        s = self.sample_index(t1)
        if s >= 0:
            self.sample(e, s)

    @ti.kernel
    def tick_robot(self, go: ti.i32, samp: ti.i32):
        """Robot-parallel driver: one tick of every environment, all in one launch, as few
        parallel loops over (environment, robot) or (environment, claimed puck) as the
        tick's barriers allow (7 at the defaults, 8 with a sample). ``samp`` = 1 counts the
        tick's sample (:meth:`World.advance` says which ticks); a run-time switch, not a
        compile-time one, so one kernel serves both (a second variant cost as much to compile
        as the first). ``go`` = 0 runs nothing (used to compile the kernel ahead of timing)."""
        ne = self.E * go
        # 0. the robot grid, from the counts the previous tick's commit loop took
        self.rebuild_robot_grids_parallel(ne)
        # 1-2. sense-act, then resolve (each needs every robot's result of the one before)
        for e, i in ti.ndrange(ne, self.N):
            self.sense_act(e, i, self.tick[e], True)
        for e, i in ti.ndrange(ne, self.N):
            self.resolve(e, i, True)
        # 3. commit, counting each robot into the next tick's robot grid (and the sample)
        for e, i in ti.ndrange(ne, self.N):
            self.commit(e, i)
            self.count_robot(e, i)
            if samp != 0:
                self.sample_robot_acc(e, i)
        for e, p in ti.ndrange(ne * samp, self.P):
            self.sample_puck_acc(e, p)
        # 4. the claimed pucks (listed by their claimants) are consumed and respawn; the
        # puck grid is patched (a full sort, from the sorted arrays, only where the
        # overflow list ran full)
        for e, c in ti.ndrange(ne, self.tick_flags[0]):
            if c < self.n_claims[e]:
                self.consume(e, self.claims[e, c], self.tick[e], True)
        self.merge_puck_grids_parallel(ne * self.tick_flags[1])
        # 5. per environment: the overflow grid, claims released, the sample, tick + 1
        for e in range(ne):
            if self.g_dirty[e] != 0:
                self.g_dirty[e] = 0
                self.o_n[e] = 0
                self.o_changed[e] = 1
            if self.o_changed[e] != 0:
                self.build_overflow(e)
            for c in range(self.n_claims[e]):
                self.pclaim[e, self.claims[e, c]] = self.N
            self.n_claims[e] = 0
            if samp != 0:
                s = self.sample_index(self.tick[e] + 1)
                if s >= 0:
                    self.sample_from_acc(e, s)
                for k in range(2 * self.K + 1):
                    self.s_acc[e, k] = 0
            self.tick[e] += 1
        self.tick_flags[0] = 0
        self.tick_flags[1] = 0

    @ti.kernel
    def advance_grid_env(self, n: ti.i32):
        """Robot-parallel driver, grid-serial mode (several environments, or one thread): a
        loop over the environments, ``n`` ticks serially in each, every phase a serial loop
        over the robots using the same grids and per-robot ``ti.func``s as
        :meth:`tick_robot`. Results are
        bit-identical to it (no query depends on the order inside a grid cell); what it
        saves is the ~7 thread-pool dispatches and barriers per tick, which at a few
        thousand robots cost as much as the work."""
        for e in range(self.E):
            for _ in range(n):
                self.tick_grid_env(e)
        # puck_moved / arbitrate raise these for tick_robot's loops; nothing reads them here
        self.tick_flags[0] = 0
        self.tick_flags[1] = 0

    @ti.func
    def tick_grid_env(self, e):
        """One tick of environment e, serially, with the robot-parallel driver's grids."""
        t = self.tick[e]
        self.rebuild_robot_grid(e)
        for i in range(self.N):
            self.sense_act(e, i, t, True)
        for i in range(self.N):
            self.resolve(e, i, True)
        for i in range(self.N):
            self.commit(e, i)
            self.count_robot(e, i)
        for c in range(self.n_claims[e]):
            self.consume(e, self.claims[e, c], t, True)
        if self.g_dirty[e] != 0:  # the overflow list ran full: a full sort (and its list)
            self.rebuild_grid(e)
        elif self.o_changed[e] != 0:
            self.build_overflow(e)
        for c in range(self.n_claims[e]):
            self.pclaim[e, self.claims[e, c]] = self.N
        self.n_claims[e] = 0
        t1 = t + 1
        self.tick[e] = t1
        s = self.sample_index(t1)
        if s >= 0:
            self.sample(e, s)

    @ti.kernel
    def _rebuild_dirty_robot(self):
        """Robot-parallel driver: the full puck-grid sort, in parallel, of every environment
        marked ``g_dirty`` (after a perturbation or state load), and its empty overflow."""
        self.rebuild_puck_grids_parallel(self.E)
        for e in range(self.E):
            if self.g_dirty[e] != 0:
                self.g_dirty[e] = 0
                self.o_n[e] = 0
                self.build_overflow(e)

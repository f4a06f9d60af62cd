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
loop over (environment, robot) or (environment, puck), for large swarms) call the same
per-robot and per-puck ``ti.func``s, so their results are bit-identical.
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
    def tick_robot(self, go: ti.i32):
        """Robot-parallel driver: one tick of every environment, each phase a parallel
        loop over (environment, robot) or (environment, puck), all in one launch.
        ``go`` = 0 runs nothing (used to compile the kernel ahead of timing)."""
        ne = self.E * go
        self.rebuild_robot_grids_parallel(ne)
        for e, i in ti.ndrange(ne, self.N):
            self.sense_act(e, i, self.tick[e], True)
        for e, i in ti.ndrange(ne, self.N):
            self.resolve(e, i, True)
        for e, i in ti.ndrange(ne, self.N):
            self.commit(e, i)
        for e, p in ti.ndrange(ne, self.P):
            if self.pclaim[e, p] < self.N:
                self.consume(e, p, self.tick[e], True)
        for e, p in ti.ndrange(ne, self.P):
            self.pclaim[e, p] = self.N
        self.rebuild_puck_grids_parallel(ne)
        for e in range(ne):
            self.g_dirty[e] = 0
            s = self.sample_index(self.tick[e] + 1)
            if s >= 0:
                self.sample_begin(e, s)
        for e, i in ti.ndrange(ne, self.N):
            s = self.sample_index(self.tick[e] + 1)
            if s >= 0:
                self.sample_robot(e, s, i)
        for e, p in ti.ndrange(ne, self.P):
            s = self.sample_index(self.tick[e] + 1)
            if s >= 0:
                self.sample_puck(e, s, p)
        for e in range(ne):
            self.tick[e] += 1

"""In-kernel metrics: sampled counts, switch windows and observation totals.

Python never touches per-tick data: every ``ticks_per_sample`` ticks the kernels record, per
environment, the robots on each task (alive only), the pucks of each type, the alive robots and the
pucks of each type collected since the previous sample (``m_samp`` (E, S, 3K + 1), slots below),
and, with puck sources, the robots on each task in each source's region and in none (``m_reg`` (E,
S, (sources + 1) K): bucket r, task k at r K + k); task switches are counted per ``switch_window``
(``m_switches`` (E, W)); and 64-bit totals count observations, sightings, failed respawns and the
intervals between a robot's consecutive observations (integers: exact in any summation order, so the
results do not depend on threads or drivers). :meth:`lmms.kernels.world.World.metrics` reads them
out.
"""

import numpy as np
import taichi as ti

from lmms.kernels import layout, shapes
from lmms.kernels.params import I32, Param
from lmms.kernels.status import ACTIVE

# m_totals slots
OBSERVATIONS = 0
PUCKS_SEEN = 1
ROBOTS_SEEN = 2
RESPAWN_FAILURES = 3
# Sightings by the observer's task (the task-conditional observation model of the well-mixed
# levels, ``lmms calibrate``): for each task k < MAX_TASKS a block of BY_TASK_STATS slots from
# BY_TASK_BASE + k * BY_TASK_STATS: observations by robots on k, pucks they saw, pucks of type k
# they saw, robots they saw, robots on task k they saw (true types, before misclassification);
# then, after those observations that leave the puck (robot) history full, for each window of
# its newest w entries (w in SPREAD_WINDOWS and below H, then the whole history): how many
# there were and the sum and sum of squares of the entries of the observer's own colour in it
# (recorded colours) - how the spread of history contents grows with their length, i.e. how
# correlated the entries are.
MAX_TASKS = 16
BY_TASK_BASE = 4
BT_OBS = 0
BT_PUCKS = 1
BT_OWN_PUCKS = 2
BT_ROBOTS = 3
BT_OWN_ROBOTS = 4
SPREAD_WINDOWS = (5, 10, 20, 50)
N_SPREAD = len(SPREAD_WINDOWS) + 1          # the windows, then the whole history
BT_PUCK_SPREAD = 5
BT_ROBOT_SPREAD = BT_PUCK_SPREAD + 3 * N_SPREAD
BY_TASK_STATS = BT_ROBOT_SPREAD + 3 * N_SPREAD
N_TOTALS = BY_TASK_BASE + MAX_TASKS * BY_TASK_STATS
# m_intervals slots: intervals between a robot's consecutive observations, in ticks
INTERVAL_COUNT = 0
INTERVAL_SUM = 1
INTERVAL_SUM_SQUARES = 2
N_INTERVAL_STATS = 3
assert (N_TOTALS, N_INTERVAL_STATS) == (layout.N_TOTALS, layout.N_INTERVAL_STATS)


class SamplingMixin:
    """Metric slots and the counting ``ti.func``s. Mixed into :class:`World`."""

    ticks_per_sample = Param(I32, doc="ticks between samples")
    ticks_per_window = Param(I32, doc="ticks per switch window")

    def _configure_sampling(self, sc) -> None:
        """Sample and window sizes in ticks, and the sample slots of ``m_samp``."""
        run = sc.run
        K = self.K
        (self.ticks_per_sample, self.ticks_per_window, self.S, self.W) = shapes.series_lengths(
            float(run.duration), float(run.dt), float(run.sample_interval),
            float(run.switch_window))  # S: samples incl. t = 0; W: switch windows
        self.n_ticks_total = int(round(run.duration / run.dt))
        # m_samp slots: robots per task [0, K), pucks per type [K, 2K), collected per type
        # [2K, 3K), alive robots 3K
        self.SLOT_PUCKS = K
        self.SLOT_COLLECTED = 2 * K
        self.SLOT_ALIVE = 3 * K
        self.N_SLOTS = 3 * K + 1

    @ti.func
    def count_observation(self, e, i, task, pucks_seen, robots_seen, own_pucks, own_robots):
        """One observation by robot i, on ``task``, that saw ``pucks_seen`` pucks
        (``own_pucks`` of them of type ``task``) and ``robots_seen`` beacons (``own_robots``
        of them on ``task``); called after the pushes, so it also counts what its histories
        now hold of its own colour when they are full."""
        self.m_totals[e, OBSERVATIONS] += 1
        self.m_totals[e, PUCKS_SEEN] += pucks_seen
        self.m_totals[e, ROBOTS_SEEN] += robots_seen
        b = BY_TASK_BASE + task * BY_TASK_STATS
        self.m_totals[e, b + BT_OBS] += 1
        self.m_totals[e, b + BT_PUCKS] += pucks_seen
        self.m_totals[e, b + BT_OWN_PUCKS] += own_pucks
        self.m_totals[e, b + BT_ROBOTS] += robots_seen
        self.m_totals[e, b + BT_OWN_ROBOTS] += own_robots
        if self.ph_len[e, i] == self.hp[e]:
            self.count_spread(self.ph_buf, self.ph_head, self.ph_cnt, self.hp[e], e, i, task,
                              b + BT_PUCK_SPREAD)
        if self.rh_len[e, i] == self.hr[e]:
            self.count_spread(self.rh_buf, self.rh_head, self.rh_cnt, self.hr[e], e, i, task,
                              b + BT_ROBOT_SPREAD)

    @ti.func
    def count_spread(self, buf: ti.template(), head: ti.template(), cnt: ti.template(), H, e,
                     i, task, base):
        """Robot i's full history (``buf``, capacity H): add its own-colour count over each
        window of its newest entries (:data:`SPREAD_WINDOWS` below H, then all H) to the
        count / sum / sum-of-squares slots from ``base``. Reads only."""
        hd = head[e, i]
        for wi in ti.static(range(N_SPREAD - 1)):
            w = ti.static(SPREAD_WINDOWS[wi])
            if w < H:
                k = ti.i64(0)
                for j in range(w):
                    if ti.cast(buf[e, i, (hd - 1 - j + H) % H], ti.i32) == task:
                        k += 1
                self.m_totals[e, base + 3 * wi] += 1
                self.m_totals[e, base + 3 * wi + 1] += k
                self.m_totals[e, base + 3 * wi + 2] += k * k
        kf = ti.cast(cnt[e, i, task], ti.i64)
        full = base + 3 * (N_SPREAD - 1)
        self.m_totals[e, full] += 1
        self.m_totals[e, full + 1] += kf
        self.m_totals[e, full + 2] += kf * kf

    @ti.func
    def count_interval(self, e, i, t):
        """Robot i observes at tick t: record the interval since its previous one."""
        last = self.last_obs[e, i]
        if last >= 0:
            d = ti.cast(t - last, ti.i64)
            self.m_intervals[e, INTERVAL_COUNT] += ti.i64(1)
            self.m_intervals[e, INTERVAL_SUM] += d
            self.m_intervals[e, INTERVAL_SUM_SQUARES] += d * d
        self.last_obs[e, i] = t

    @ti.func
    def count_switch(self, e, t):
        """A task switch at tick t, in its switch window."""
        wi = t // self.ticks_per_window
        if wi < self.W:
            self.m_switches[e, wi] += 1

    @ti.func
    def count_respawn_failure(self, e):
        """A respawn found no free spot in its attempts (the puck lands anyway)."""
        self.m_totals[e, RESPAWN_FAILURES] += 1

    @ti.func
    def sample_index(self, t1):
        """The sample taken at the end of tick t1 - 1, or -1 if none is due then."""
        s = -1
        if t1 % self.ticks_per_sample == 0 and t1 // self.ticks_per_sample < self.S:
            s = t1 // self.ticks_per_sample
        return s

    @ti.func
    def sample_begin(self, e, s):
        """Start sample s: zero its counts and move the collected pucks into it."""
        for k in range(2 * self.K):
            self.m_samp[e, s, k] = 0
        self.m_samp[e, s, self.SLOT_ALIVE] = 0
        self.clear_regions(e, s)
        for k in range(self.K):
            self.m_samp[e, s, self.SLOT_COLLECTED + k] = self.acc_collected[e, k]
            self.acc_collected[e, k] = 0

    @ti.func
    def sample_robot(self, e, s, i):
        """Count robot i (if ACTIVE) into sample s (atomics: exact, order-free)."""
        if self.alive[e, i] == ACTIVE:
            ti.atomic_add(self.m_samp[e, s, self.task[e, i]], 1)
            ti.atomic_add(self.m_samp[e, s, self.SLOT_ALIVE], 1)
            if ti.static(self.walls_on):
                self.sample_region(e, s, i)

    @ti.func
    def sample_region(self, e, s, i):
        """With puck sources: count ACTIVE robot i into its task's slot of its region
        bucket (:meth:`lmms.kernels.walls.WallsMixin.region_of`) in sample s (``m_reg``)."""
        if self.src_n[0] > 0:
            r = self.region_of(self.rx[e, i], self.ry[e, i])
            ti.atomic_add(self.m_reg[e, s, r * self.K + self.task[e, i]], 1)

    @ti.func
    def clear_regions(self, e, s):
        """Zero sample s's per-region robot counts (if there is such a sample)."""
        if ti.static(self.walls_on):
            if s < self.S:
                for k in range((self.src_n[0] + 1) * self.K):
                    self.m_reg[e, s, k] = 0

    @ti.func
    def sample_puck(self, e, s, p):
        """Count puck p into sample s."""
        if self.ptype[e, p] >= 0:
            ti.atomic_add(self.m_samp[e, s, self.SLOT_PUCKS + self.ptype[e, p]], 1)

    @ti.func
    def sample_robot_acc(self, e, i):
        """Robot-parallel driver, in a tick that takes a sample: count robot i (if ACTIVE)
        into the sample's scratch counts ``s_acc`` (robots per task [0, K), alive 2K)."""
        if self.alive[e, i] == ACTIVE:
            ti.atomic_add(self.s_acc[e, self.task[e, i]], 1)
            ti.atomic_add(self.s_acc[e, 2 * self.K], 1)
            if ti.static(self.walls_on):
                # straight into the sample: the previous sample emptied it
                # (:meth:`sample_from_acc`), and so does the reset
                s = self.sample_index(self.tick[e] + 1)
                if s >= 0:
                    self.sample_region(e, s, i)

    @ti.func
    def sample_puck_acc(self, e, p):
        """Like :meth:`sample_robot_acc` for puck p (pucks per type [K, 2K))."""
        if self.ptype[e, p] >= 0:
            ti.atomic_add(self.s_acc[e, self.K + self.ptype[e, p]], 1)

    @ti.func
    def sample_from_acc(self, e, s):
        """Record sample s from the scratch counts and the pucks collected since the last
        sample (what :meth:`sample` records); the driver then empties the scratch."""
        for k in range(self.K):
            self.m_samp[e, s, k] = self.s_acc[e, k]
            self.m_samp[e, s, self.SLOT_PUCKS + k] = self.s_acc[e, self.K + k]
            self.m_samp[e, s, self.SLOT_COLLECTED + k] = self.acc_collected[e, k]
            self.acc_collected[e, k] = 0
        self.m_samp[e, s, self.SLOT_ALIVE] = self.s_acc[e, 2 * self.K]
        self.clear_regions(e, s + 1)

    def samples_due(self, ticks, n: int):
        """For each of the next ``n`` ticks of environments now at ``ticks`` (E,): does any
        environment take a sample at its end? (NumPy bool array (n,); see
        :meth:`sample_index`.)"""
        t1 = np.asarray(ticks, np.int64)[None, :] + np.arange(1, n + 1, dtype=np.int64)[:, None]
        due = (t1 % self.ticks_per_sample == 0) & (t1 // self.ticks_per_sample < self.S)
        return due.any(axis=1)

    @ti.func
    def sample(self, e, s):
        """Record sample s of environment e, serially (env-parallel driver, resets)."""
        self.sample_begin(e, s)
        for i in range(self.N):
            self.sample_robot(e, s, i)
        for p in range(self.P):
            self.sample_puck(e, s, p)

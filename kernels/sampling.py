"""In-kernel metrics: sampled counts, switch windows and observation totals.

Python never touches per-tick data: every ``ticks_per_sample`` ticks the kernels record, per
environment, the robots on each task (alive only), the pucks of each type, the alive robots
and the pucks of each type collected since the previous sample (``m_samp`` (E, S, 3K + 1),
slots below); task switches are counted per ``switch_window`` (``m_switches`` (E, W)); and
64-bit totals count observations, sightings, failed respawns and the intervals between a
robot's consecutive observations (integers: exact in any summation order, so the results do
not depend on threads or drivers). :meth:`lmms.kernels.world.World.metrics` reads them out.
"""

import numpy as np
import taichi as ti

from lmms.kernels.status import ACTIVE

# m_totals slots
OBSERVATIONS = 0
PUCKS_SEEN = 1
ROBOTS_SEEN = 2
RESPAWN_FAILURES = 3
N_TOTALS = 4
# m_intervals slots: intervals between a robot's consecutive observations, in ticks
INTERVAL_COUNT = 0
INTERVAL_SUM = 1
INTERVAL_SUM_SQUARES = 2
N_INTERVAL_STATS = 3


class SamplingMixin:
    """Metric slots and the counting ``ti.func``s. Mixed into :class:`World`."""

    def _configure_sampling(self, sc) -> None:
        """Sample and window sizes in ticks, and the sample slots of ``m_samp``."""
        run = sc.run
        K = self.K
        self.ticks_per_sample = int(round(run.sample_interval / run.dt))
        self.ticks_per_window = int(round(run.switch_window / run.dt))
        self.n_ticks_total = int(round(run.duration / run.dt))
        self.S = self.n_ticks_total // self.ticks_per_sample + 1  # samples, incl. t = 0
        self.W = max(1, self.n_ticks_total // self.ticks_per_window)  # switch windows
        # m_samp slots: robots per task [0, K), pucks per type [K, 2K), collected per type
        # [2K, 3K), alive robots 3K
        self.SLOT_PUCKS = K
        self.SLOT_COLLECTED = 2 * K
        self.SLOT_ALIVE = 3 * K
        self.N_SLOTS = 3 * K + 1

    @ti.func
    def count_observation(self, e, pucks_seen, robots_seen):
        """One observation that saw ``pucks_seen`` pucks and ``robots_seen`` beacons."""
        self.m_totals[e, OBSERVATIONS] += 1
        self.m_totals[e, PUCKS_SEEN] += pucks_seen
        self.m_totals[e, ROBOTS_SEEN] += robots_seen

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
        for k in range(self.K):
            self.m_samp[e, s, self.SLOT_COLLECTED + k] = self.acc_collected[e, k]
            self.acc_collected[e, k] = 0

    @ti.func
    def sample_robot(self, e, s, i):
        """Count robot i (if ACTIVE) into sample s (atomics: exact, order-free)."""
        if self.alive[e, i] == ACTIVE:
            ti.atomic_add(self.m_samp[e, s, self.task[e, i]], 1)
            ti.atomic_add(self.m_samp[e, s, self.SLOT_ALIVE], 1)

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

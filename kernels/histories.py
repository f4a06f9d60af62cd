"""The robot's only memory: a puck history and a robot history (paper section IV).

Each is a ring buffer of the last H colours seen (``*_buf`` (E, N, Hmax), ``*_head`` the next
slot, ``*_len`` the entries held, at most H) with running counts per colour (``*_cnt``
(E, N, K)), so a push and the shares the rule needs are O(1). H may differ per environment
(``hp``, ``hr``), in buffers as wide as the largest H of the batch.

An observation pushes every puck the camera records, then every beacon, each in index order
(by robot id for beacons), with the colour the camera reports (with the paper's perfect
camera: every object in the cone, in its true colour; see :mod:`lmms.kernels.sensors` for
occlusion, detection and misclassification): :meth:`HistoriesMixin.observe_scan` tests every object
(env-parallel driver); :meth:`HistoriesMixin.observe_grid` takes the candidates from the grids
in arbitrary order and writes each sighting to the slot its index rank gives it, which leaves
the buffers exactly as the ordered pushes would.
"""

import taichi as ti

from lmms.kernels import rng
from lmms.kernels.params import I32, Param
from lmms.kernels.status import ACTIVE


class HistoriesMixin:
    """Ring-buffer histories and the Observing behaviour. Mixed into :class:`World`."""

    #: sightings per observation (pucks, and beacons) ranked in registers by the
    #: robot-parallel observation; more are ranked by a second pass over the candidates
    #: (tests set 1 to run that path). Read at run time (``obs_cap``), at most
    #: :data:`OBS_REGISTERS`, so a test's smaller cap runs on the same compiled kernels
    OBS_CAP = 16
    #: the registers that hold the kept sightings (code: the size of a register array)
    OBS_REGISTERS = 16

    obs_cap = Param(I32, doc="sightings ranked in registers (OBS_CAP, <= OBS_REGISTERS)")

    def _configure_histories(self) -> None:
        """The observation's register cap (a run-time number)."""
        if not 1 <= int(self.OBS_CAP) <= self.OBS_REGISTERS:
            raise ValueError(f"OBS_CAP must be in [1, {self.OBS_REGISTERS}], "
                             f"got {self.OBS_CAP}")
        self.obs_cap = int(self.OBS_CAP)

    @ti.func
    def push(self, buf: ti.template(), head: ti.template(), length: ti.template(),
             cnt: ti.template(), H, e, i, v):
        """Append colour v to robot i's history (``buf``, ``head``, ``length``, ``cnt``) of
        capacity H, dropping the oldest entry when it is full."""
        h = head[e, i]
        if length[e, i] == H:
            cnt[e, i, ti.cast(buf[e, i, h], ti.i32)] -= 1
        else:
            length[e, i] += 1
        buf[e, i, h] = ti.cast(v, ti.i8)
        cnt[e, i, v] += 1
        h += 1
        if h == H:
            h = 0
        head[e, i] = h

    @ti.func
    def push_ranked(self, buf: ti.template(), cnt: ti.template(), H, h, L, e, i, r, m, v):
        """Sighting of rank r (by index) among the m sightings of one observation: write
        colour v where the r-th of m ordered pushes from head h would leave it, into a
        history that held L entries before the observation, and keep the counts. Only the
        last H ranks survive the observation; the others are skipped. Each slot is written
        at most once per observation, so the entry it replaces is the one it held before:
        the slot r places at (h + r) mod H held one of the L entries (the slots h - 1, ...,
        h - L) iff r mod H >= H - L."""
        if r >= m - H:
            q = (h + r) % H
            if r % H >= H - L:
                cnt[e, i, ti.cast(buf[e, i, q], ti.i32)] -= 1
            buf[e, i, q] = ti.cast(v, ti.i8)
            cnt[e, i, v] += 1

    @ti.func
    def finish_ranked(self, head: ti.template(), length: ti.template(), H, h, L, e, i, m):
        """After m ranked writes from head h into a history of L entries: move the head and
        length on (the counts were kept by :meth:`push_ranked`)."""
        head[e, i] = (h + m) % H
        length[e, i] = ti.min(H, L + m)

    @ti.func
    def observe_scan(self, e, i, t, x, y, c, s):
        """Observing (env-parallel) at tick t: push every puck, then every beacon, that the
        camera records (:meth:`~lmms.kernels.sensors.SensorsMixin.sees_puck`,
        ``sees_robot``: the cone, and occlusion and detection where the scenario models
        them) into the histories, each in index order, with the colour it reports."""
        own = self.task[e, i]
        npk = 0
        nown = 0
        for p in range(self.P):
            tp = self.ptype[e, p]
            if tp >= 0:
                if self.sees_puck(e, i, t, x, y, c, s, p, self.px[e, p] - x, self.py[e, p] - y,
                                  False):
                    v = self.reported_colour(e, i, t, p, rng.MISCLASSIFY_PUCK, tp)
                    self.push(self.ph_buf, self.ph_head, self.ph_len, self.ph_cnt, self.hp[e],
                              e, i, v)
                    npk += 1
                    if tp == own:
                        nown += 1
        nrb = 0
        rown = 0
        for j in range(self.N):
            if j != i and self.alive[e, j] == ACTIVE:  # a stopped robot's beacon is dark
                if self.sees_robot(e, i, t, x, y, c, s, j, self.rx[e, j] - x,
                                   self.ry[e, j] - y, False):
                    v = self.reported_colour(e, i, t, self.rid[e, j], rng.MISCLASSIFY_ROBOT,
                                             self.task[e, j])
                    self.push(self.rh_buf, self.rh_head, self.rh_len, self.rh_cnt, self.hr[e],
                              e, i, v)
                    nrb += 1
                    if self.task[e, j] == own:
                        rown += 1
        self.count_observation(e, i, own, npk, nrb, nown, rown)

    @ti.func
    def next_puck_seen(self, e, i, t, x, y, c, s, after, ix0, ix1, iy0, iy1):
        """The recorded puck of lowest index above ``after`` among the puck cells
        ix0..ix1 x iy0..iy1 of both puck sources, and its true type: (P, 0) if none.
        Called m times, it yields the m sightings in index order (their ranks)."""
        best = self.P
        best_k = 0
        for src in range(self.NSRC):
            F = self.src_factor(src)
            for tk in range(self.K):
                for cy in range(iy0 // F, iy1 // F + 1):
                    lo, hi = self.src_row(src, e, tk, cy, ix0 // F, ix1 // F)
                    for k in range(lo, hi):
                        p2, gxk, gyk = self.src_item(src, e, k)
                        if after < p2 and p2 < best:
                            if self.sees_puck(e, i, t, x, y, c, s, p2, gxk - x, gyk - y, True):
                                best = p2
                                best_k = tk
        return best, best_k

    @ti.func
    def next_robot_seen(self, e, i, t, x, y, c, s, after, jx0, jx1, jy0, jy1):
        """The recorded beacon of lowest robot id above ``after`` among the robot cells
        jx0..jx1 x jy0..jy1: (its slot, its id), or (-1, -1) if none. Called n times, it
        yields the n sightings in id order (their ranks)."""
        best = -1
        best_id = -1
        for cy in range(jy0, jy1 + 1):
            lo, hi = self.robot_row(e, cy, jx0, jx1)
            for k in range(lo, hi):
                j = self.rg_idx[e, k]
                rid = self.rid[e, j]
                if after < rid and (best < 0 or rid < best_id) and j != i and \
                        self.alive[e, j] == ACTIVE:
                    if self.sees_robot(e, i, t, x, y, c, s, j, self.rx[e, j] - x,
                                       self.ry[e, j] - y, True):
                        best = j
                        best_id = rid
        return best, best_id

    @ti.func
    def observe_grid(self, e, i, t, x, y, c, s):
        """Observing (robot-parallel): the same result as :meth:`observe_scan`, with the
        candidates taken from the grids in arbitrary order. Each sighting's rank by index
        among the m sightings fixes its ring-buffer slot, as if pushed in index order.
        The first pass keeps up to ``OBS_CAP`` sightings in registers and ranks them there;
        an observation with more (a crowded cone) takes them one by one in index order
        instead, a pass over the candidates each (one call site of the camera's tests per
        kind of object, not two: the occlusion code is inlined at every call site). Whether
        the camera records an object is a pure function of the world and the keyed draws,
        so every pass over the candidates agrees with the others."""
        CAP = ti.static(self.OBS_REGISTERS)
        cap = self.obs_cap
        ix0, ix1, iy0, iy1 = self.cone_box(x, y, c, s, self.inv_cell, self.G)
        own = self.task[e, i]
        m = 0
        mown = 0
        seen_p = ti.Vector([0] * CAP, dt=ti.i32)  # puck index of each kept sighting
        seen_k = ti.Vector([0] * CAP, dt=ti.i32)  # and its true type
        for src in range(self.NSRC):
            F = self.src_factor(src)
            for tk in range(self.K):
                for cy in range(iy0 // F, iy1 // F + 1):
                    lo, hi = self.src_row(src, e, tk, cy, ix0 // F, ix1 // F)
                    for k in range(lo, hi):
                        gp, gxk, gyk = self.src_item(src, e, k)
                        if self.sees_puck(e, i, t, x, y, c, s, gp, gxk - x,
                                          gyk - y, True):
                            if m < cap:
                                seen_p[m] = gp
                                seen_k[m] = tk
                            m += 1
                            if tk == own:
                                mown += 1
        if m > 0:
            H = self.hp[e]
            h = self.ph_head[e, i]
            L = self.ph_len[e, i]
            if m <= cap:
                for a in range(m):
                    r = 0
                    for b in range(m):
                        if seen_p[b] < seen_p[a]:
                            r += 1
                    v = self.reported_colour(e, i, t, seen_p[a], rng.MISCLASSIFY_PUCK,
                                             seen_k[a])
                    self.push_ranked(self.ph_buf, self.ph_cnt, H, h, L, e, i, r, m, v)
            else:
                # a crowded cone: the sightings one by one in index order (rank r)
                last = -1
                for r in range(m):
                    p, tk = self.next_puck_seen(e, i, t, x, y, c, s, last, ix0, ix1, iy0, iy1)
                    v = self.reported_colour(e, i, t, p, rng.MISCLASSIFY_PUCK, tk)
                    self.push_ranked(self.ph_buf, self.ph_cnt, H, h, L, e, i, r, m, v)
                    last = p
            self.finish_ranked(self.ph_head, self.ph_len, H, h, L, e, i, m)
        jx0, jx1, jy0, jy1 = self.cone_box(x, y, c, s, self.inv_rcell, self.RG)
        n = 0
        nown = 0
        seen_j = ti.Vector([0] * CAP, dt=ti.i32)  # slot of each kept beacon sighting
        for cy in range(jy0, jy1 + 1):
            lo, hi = self.robot_row(e, cy, jx0, jx1)
            for k in range(lo, hi):
                j = self.rg_idx[e, k]
                if j != i and self.alive[e, j] == ACTIVE and self.sees_robot(
                        e, i, t, x, y, c, s, j, self.rx[e, j] - x, self.ry[e, j] - y, True):
                    if n < cap:
                        seen_j[n] = j
                    n += 1
                    if self.task[e, j] == own:
                        nown += 1
        if n > 0:
            H = self.hr[e]
            h = self.rh_head[e, i]
            L = self.rh_len[e, i]
            if n <= cap:
                for a in range(n):
                    j = seen_j[a]
                    r = 0
                    for b in range(n):
                        if self.rid[e, seen_j[b]] < self.rid[e, j]:
                            r += 1
                    v = self.reported_colour(e, i, t, self.rid[e, j], rng.MISCLASSIFY_ROBOT,
                                             self.task[e, j])
                    self.push_ranked(self.rh_buf, self.rh_cnt, H, h, L, e, i, r, n, v)
            else:
                # a crowded cone: the sightings one by one in robot-id order (rank r)
                last = -1
                for r in range(n):
                    j, rid = self.next_robot_seen(e, i, t, x, y, c, s, last, jx0, jx1, jy0,
                                                  jy1)
                    v = self.reported_colour(e, i, t, rid, rng.MISCLASSIFY_ROBOT,
                                             self.task[e, j])
                    self.push_ranked(self.rh_buf, self.rh_cnt, H, h, L, e, i, r, n, v)
                    last = rid
            self.finish_ranked(self.rh_head, self.rh_len, H, h, L, e, i, n)
        self.count_observation(e, i, own, m, n, mown, nown)

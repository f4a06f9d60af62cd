"""Perturbations of the swarm and its environment, applied between kernel launches.

These are the world-side operations behind the schedule's ``fail``, ``add`` and ``pucks``
events (the paper's robustness claim: "individual robot failure", a changing environment).
Which robots fail, and where new robots and pucks go, is drawn by the caller with a NumPy
generator keyed by (seed, run id, event), so results stay reproducible and independent of
threads and drivers. Every operation works on the logical (robot-id) order of the state and
marks the puck grids for a rebuild.

- :meth:`PerturbationsMixin.fail_robots`: ``stop`` (the robot halts, its beacon goes dark,
  it remains an echo and an obstacle) or ``remove`` (it leaves the arena);
- :meth:`PerturbationsMixin.add_robots`: new robots in empty slots, at random free spots,
  with empty histories;
- :meth:`PerturbationsMixin.set_puck_count`: pucks removed at random or added at random
  free spots, keeping the current type shares (:meth:`PerturbationsMixin.set_source_count`:
  those of one puck source, in its slots and region).
"""

import math

import numpy as np
import taichi as ti

from lmms.kernels import placement
from lmms.kernels.status import ACTIVE, GONE, STOPPED
from lmms.schedule import target_counts

FAIL_MODES = {"stop": STOPPED, "remove": GONE}


class PerturbationsMixin:
    """Robot failures and additions, puck count changes. Mixed into :class:`World`."""

    def robot_status(self) -> np.ndarray:
        """(E, N) status of every robot slot, by robot id: GONE, ACTIVE or STOPPED."""
        return self.state()["alive"]

    def fail_robots(self, e: int, robot_ids, mode: str = "stop") -> None:
        """Robots ``robot_ids`` of environment ``e`` fail: ``mode`` "stop" or "remove".
        Only ACTIVE robots can fail."""
        if mode not in FAIL_MODES:
            raise ValueError(f"fail mode must be one of {sorted(FAIL_MODES)}, got {mode!r}")
        ids = np.asarray(robot_ids, dtype=np.int64)
        alive = self.robot_status()
        if ids.size and np.any(alive[e, ids] != ACTIVE):
            raise ValueError("only active robots can fail")
        alive[e, ids] = FAIL_MODES[mode]
        self.load_state({"alive": alive})

    def add_robots(self, e: int, tasks, g: np.random.Generator) -> np.ndarray:
        """New ACTIVE robots in environment ``e``, one per entry of ``tasks`` (their task
        indices), in the lowest empty slots, at uniform random spots clear of every robot
        body (the new ones' included) and puck, with a uniform heading, empty histories and
        a fresh wander timer. Returns their robot ids. Raises ValueError when the slots run
        out."""
        tasks = np.asarray(tasks, dtype=np.int32)
        st = self.state()
        free = np.flatnonzero(st["alive"][e] == GONE)[:len(tasks)]
        if len(free) < len(tasks):
            raise ValueError(f"no room for {len(tasks)} more robots: capacity {self.N}")
        present = st["alive"][e] != GONE
        pucks = st["ptype"][e] >= 0
        # clear of every body in the arena, of every puck, and of each other
        x, y = placement.place_free(
            g, len(tasks), self.R - self.RR, st["rx"][e, present], st["ry"][e, present],
            2.0 * self.RR, 2.0 * self.RR,
            more=((st["px"][e, pucks], st["py"][e, pucks], self.RR + self.PR),),
            region=self.robot_region())
        th = g.uniform(-math.pi, math.pi, len(tasks))
        st["rx"][e, free], st["ry"][e, free] = x, y
        st["hc"][e, free], st["hs"][e, free] = np.cos(th), np.sin(th)
        st["task"][e, free] = tasks
        st["alive"][e, free] = ACTIVE
        st["wtimer"][e, free] = g.uniform(self.ws_min, self.ws_max, len(tasks))
        for k in ("odo", "wphase", "wrate", "avoid_dir", "beh", "accept"):
            st[k][e, free] = 0
        st["last_obs"][e, free] = -1
        st.pop("heading")
        self.load_state(st)
        mask = np.zeros(self.N, dtype=np.int32)
        mask[free] = 1
        self._empty_histories(e, mask)
        return free

    def set_puck_count(self, e: int, count: int, g: np.random.Generator,
                       fractions=None) -> None:
        """Environment ``e`` gets ``count`` pucks: the type counts are those nearest to
        ``fractions`` (default: the current type shares; largest remainder); surplus pucks of
        a type are removed at random, missing ones added at uniform random free spots (within
        the wall clearance, clear of robots and pucks) in the lowest empty slots. With puck
        sources use :meth:`set_source_count`."""
        if self.sc.pucks.sources:
            raise ValueError("with puck sources (pucks.sources) a source's count changes: "
                             "set_source_count")
        if int(count) > self.P:
            raise ValueError(f"no room for {count} pucks: capacity {self.P}")
        self._set_count_in(e, 0, self.P, count, g, fractions, self.puck_region())

    def set_source_count(self, e: int, k: int, count: int, g: np.random.Generator,
                         fractions=None) -> None:
        """Puck source ``k`` of environment ``e`` gets ``count`` pucks, in its slots
        (:func:`lmms.scenario.source_slots`), as :meth:`set_puck_count` does for all of them:
        new ones on its region's free floor, clear of robots and of every puck."""
        _, lo, hi = self.puck_sources()[k]
        if int(count) > hi - lo:
            raise ValueError(f"no room for {count} pucks in source {k}: {hi - lo} slots")
        self._set_count_in(e, lo, hi, count, g, fractions, self.source_placement(k))

    def _set_count_in(self, e: int, lo: int, hi: int, count: int, g: np.random.Generator,
                      fractions, region) -> None:
        """The pucks of slots [lo, hi) of environment ``e`` become ``count`` (see
        :meth:`set_puck_count`); new ones drawn on ``region``."""
        st = self.state()
        types = st["ptype"][e]
        mine = types[lo:hi]  # a view: changes go into ``types``
        have = np.bincount(mine[mine >= 0], minlength=self.K)
        if fractions is None:
            if have.sum() == 0:
                raise ValueError("no pucks left to take the type shares from")
            fractions = have / have.sum()
        want = target_counts(int(count), fractions)
        for k in range(self.K):
            if want[k] < have[k]:
                idx = np.flatnonzero(mine == k)
                mine[g.choice(idx, size=have[k] - want[k], replace=False)] = -1
        add = np.repeat(np.arange(self.K, dtype=np.int32), np.maximum(0, want - have))
        if len(add):
            free = lo + np.flatnonzero(mine < 0)[:len(add)]
            robots = st["alive"][e] != 0
            keep = types >= 0
            x, y = placement.place_free(
                g, len(add), self.puck_lim, st["rx"][e, robots], st["ry"][e, robots],
                self.RR + self.PR, 2.0 * self.PR,
                more=((st["px"][e, keep], st["py"][e, keep], 2.0 * self.PR),),
                region=region)
            st["px"][e, free], st["py"][e, free] = x, y
            types[free] = add
        st["ptype"][e] = types
        self.load_state({"px": st["px"], "py": st["py"], "ptype": st["ptype"]})

    def _empty_histories(self, e: int, mask: np.ndarray) -> None:
        """Empty the histories of the robots of environment ``e`` with ``mask[i]`` set."""
        self._to_logical()
        self._empty_histories_kernel(e, mask)

    @ti.kernel
    def _empty_histories_kernel(self, e: ti.i32, mask: ti.types.ndarray()):
        for i in range(self.N):
            if mask[i] != 0:
                self.ph_head[e, i] = 0
                self.ph_len[e, i] = 0
                self.rh_head[e, i] = 0
                self.rh_len[e, i] = 0
                for k in range(self.K):
                    self.ph_cnt[e, i, k] = 0
                    self.rh_cnt[e, i, k] = 0

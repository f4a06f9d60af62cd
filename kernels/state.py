"""The world's Taichi fields, their allocation, state I/O and the robots' memory order.

Struct of arrays with a leading environment axis (as in VMAS): robots ``(E, N)``, pucks
``(E, P)``, histories ``(E, N, H)``. All fields of one world live in one SNode tree, freed by
:meth:`World.close` (a process has a limited number of trees).

The robot-parallel driver keeps robots in memory in spatial order (re-sorted every few
ticks); slot i then holds robot ``rid[e, i]``. Everything that depends on identity (random
streams, tie-breaks, sighting order) uses ``rid``, so the order in memory never changes a
result; :meth:`StateMixin.state` and friends put robots back in id order first.
"""

import numpy as np
import taichi as ti

from lmms.kernels import sampling

_DTYPE_BYTES = {ti.f32: 4, ti.i32: 4, ti.i8: 1, ti.i64: 8}

# State-dict keys -> field attributes, in packing order: robot floats, robot ints, puck
# floats, puck ints. ``hc``/``hs`` are the heading's unit vector (cos, sin).
ROBOT_FLOAT_KEYS = (("rx", "rx"), ("ry", "ry"), ("hc", "head_cos"), ("hs", "head_sin"),
                    ("odo", "odo"), ("wtimer", "wtimer"), ("wrate", "wrate"))
ROBOT_INT_KEYS = (("task", "task"), ("alive", "alive"), ("wphase", "wphase"),
                  ("avoid_dir", "avoid_dir"), ("beh", "beh"), ("accept", "accept"),
                  ("last_obs", "last_obs"))
PUCK_FLOAT_KEYS = (("px", "px"), ("py", "py"))
PUCK_INT_KEYS = (("ptype", "ptype"),)
_PACKS = ((ROBOT_FLOAT_KEYS, np.float32), (ROBOT_INT_KEYS, np.int32),
          (PUCK_FLOAT_KEYS, np.float32), (PUCK_INT_KEYS, np.int32))
HISTORY_KEYS = ("ph_buf", "ph_head", "ph_len", "ph_cnt", "rh_buf", "rh_head", "rh_len",
                "rh_cnt")


class StateMixin:
    """Field allocation, state I/O and permutation. Mixed into :class:`World`."""

    # ------------------------------------------------------------------ allocation

    def _allocate(self) -> None:
        """Every field of the world, in one SNode tree."""
        self._fb = ti.FieldsBuilder()
        self._nbytes = 0
        self._alloc_environments()
        self._alloc_robots()
        self._alloc_histories()
        self._alloc_pucks()
        self._alloc_grids()
        self._alloc_scratch()
        self._alloc_metrics()
        self._alloc_rule()
        self._tree = self._fb.finalize()
        del self._fb
        self._closed = False
        self._fill_rule()
        self.rg_on.fill(1)
        # what a permutation of the robots moves (robot-parallel driver)
        self._perm_f = [self.rx, self.ry, self.head_cos, self.head_sin, self.odo, self.wtimer,
                        self.wrate]
        self._perm_i = [self.task, self.alive, self.wphase, self.avoid_dir, self.beh,
                        self.accept, self.last_obs, self.rid, self.ph_head, self.ph_len,
                        self.rh_head, self.rh_len]
        self._perm_h = [(self.ph_buf, self.HPmax), (self.rh_buf, self.HRmax)]
        self._perm_k = [self.ph_cnt, self.rh_cnt]
        # what state() / load_state() pack
        self._frf = [getattr(self, a) for _, a in ROBOT_FLOAT_KEYS]
        self._fri = [getattr(self, a) for _, a in ROBOT_INT_KEYS]
        self._fpf = [getattr(self, a) for _, a in PUCK_FLOAT_KEYS]
        self._fpi = [getattr(self, a) for _, a in PUCK_INT_KEYS]

    def _field(self, dtype, shape):
        """A dense field of ``shape`` in this world's tree (its bytes counted)."""
        self._nbytes += int(np.prod(shape)) * _DTYPE_BYTES[dtype]
        x = ti.field(dtype)
        self._fb.dense(ti.ij if len(shape) == 2 else (ti.i if len(shape) == 1 else ti.ijk),
                       shape).place(x)
        return x

    def _alloc_environments(self) -> None:
        f, E = self._field, self.E
        self.run_id = f(ti.i32, (E,))
        self.hp = f(ti.i32, (E,))  # puck history length of each environment
        self.hr = f(ti.i32, (E,))  # robot history length
        self.tick = f(ti.i32, (E,))

    def _alloc_robots(self) -> None:
        f, E, N = self._field, self.E, self.N
        self.rx, self.ry = f(ti.f32, (E, N)), f(ti.f32, (E, N))
        # the heading as a unit vector (cos, sin): no trig per tick
        self.head_cos, self.head_sin = f(ti.f32, (E, N)), f(ti.f32, (E, N))
        # the candidate pose and task of the tick (phase 1), committed in phase 3
        self.cand_x, self.cand_y = f(ti.f32, (E, N)), f(ti.f32, (E, N))
        self.cand_cos, self.cand_sin = f(ti.f32, (E, N)), f(ti.f32, (E, N))
        self.task, self.next_task = f(ti.i32, (E, N)), f(ti.i32, (E, N))
        self.alive = f(ti.i32, (E, N))
        self.rid = f(ti.i32, (E, N))  # robot id held by each memory slot
        self.perm = f(ti.i32, (E, N))
        self.odo = f(ti.f32, (E, N))  # odometry since the last observation, m
        self.accept = f(ti.i32, (E, N))
        env = self.driver == "env"  # neighbour lists: env-parallel driver only
        self.nb_cnt = f(ti.i32, (E, N) if env else (1, 1))
        self.nb_list = f(ti.i32, (E, N, self.NB) if env else (1, 1, 1))
        self.beh = f(ti.i32, (E, N))
        self.avoid_dir = f(ti.i32, (E, N))
        self.wphase = f(ti.i32, (E, N))  # wandering: 0 straight, 1 arc
        self.wtimer = f(ti.f32, (E, N))  # wandering: s left in the phase
        self.wrate = f(ti.f32, (E, N))  # wandering: turn rate of the arc, rad/s
        self.last_obs = f(ti.i32, (E, N))  # tick of the last observation, -1: none yet

    def _alloc_histories(self) -> None:
        f, E, N, K = self._field, self.E, self.N, self.K
        self.ph_buf = f(ti.i8, (E, N, self.HPmax))
        self.ph_head, self.ph_len = f(ti.i32, (E, N)), f(ti.i32, (E, N))
        self.ph_cnt = f(ti.i32, (E, N, K))
        self.rh_buf = f(ti.i8, (E, N, self.HRmax))
        self.rh_head, self.rh_len = f(ti.i32, (E, N)), f(ti.i32, (E, N))
        self.rh_cnt = f(ti.i32, (E, N, K))

    def _alloc_pucks(self) -> None:
        f, E, P = self._field, self.E, self.P
        self.px, self.py = f(ti.f32, (E, P)), f(ti.f32, (E, P))
        self.ptype = f(ti.i32, (E, P))  # -1: no puck in this slot
        self.pclaim = f(ti.i32, (E, P))  # lowest robot id grasping it this tick; N: none

    def _alloc_grids(self) -> None:
        f, E, P, N = self._field, self.E, self.P, self.N
        # puck grid, keyed by (type, cell), with sorted copies of positions and types
        self.g_start = f(ti.i32, (E, self.K * self.G2 + 1))
        self.g_fill = f(ti.i32, (E, self.K * self.G2))
        self.g_idx = f(ti.i32, (E, P))
        self.g_x, self.g_y = f(ti.f32, (E, P)), f(ti.f32, (E, P))
        self.g_slot = f(ti.i32, (E, P))  # each puck's slot in g_idx; -1: none (overflow)
        self.g_dirty = f(ti.i32, (E,))
        # robot grid (robot-parallel driver)
        self.rg_start = f(ti.i32, (E, self.RG * self.RG + 1))
        self.rg_fill = f(ti.i32, (E, self.RG * self.RG))
        self.rg_idx = f(ti.i32, (E, N))
        self.rg_on = f(ti.i32, (E,))  # always 1: "rebuild this environment's robot grid"
        self.scan_sum = f(ti.i32, (E, self.SCAN_BLOCKS))
        # robot-parallel driver only (else one slot each): the next tick's robot-grid
        # counts, the overflow grid, the tick's claimed pucks, flags for the whole tick
        robot = self.driver == "robot"
        er = E if robot else 1
        self.rg_cnt = f(ti.i32, (er, self.RG * self.RG if robot else 1))
        ol, kc = (self.OL, self.K * self.OG2) if robot else (1, 1)
        self.o_list = f(ti.i32, (er, ol))
        self.o_n = f(ti.i32, (er,))  # pucks put on the list (may exceed OL: then full sort)
        self.o_changed = f(ti.i32, (er,))  # the list changed since build_overflow
        self.o_start = f(ti.i32, (er, kc + 1))
        self.o_fill = f(ti.i32, (er, kc))
        self.o_idx = f(ti.i32, (er, ol))
        self.o_x, self.o_y = f(ti.f32, (er, ol)), f(ti.f32, (er, ol))
        cl = self.CL if robot else 1
        self.claims = f(ti.i32, (er, cl))  # pucks claimed this tick, in arbitrary order
        self.n_claims = f(ti.i32, (er,))
        # [0]: the most claims of any environment this tick; [1]: some environment needs a
        # full puck-grid sort this tick (the bounds of the consume and sort loops)
        self.tick_flags = f(ti.i32, (2,))
        self.s_acc = f(ti.i32, (er, 2 * self.K + 1 if robot else 1))  # a sample's counts
        # the in-tick full sort's scratch (:meth:`GridsMixin.merge_puck_grids_parallel`)
        self.m_start = f(ti.i32, (er, self.K * self.G2 + 1) if robot else (1, 1))
        pm = (er, P) if robot else (1, 1)
        self.m_idx = f(ti.i32, pm)
        self.m_x, self.m_y = f(ti.f32, pm), f(ti.f32, pm)
        # per robot, this tick: 1 if no body is within collision reach (the sonar's loop
        # finds out; resolve then skips its own grid scan); transient, never part of state
        self.move_free = f(ti.i8, (E, N) if robot else (1, 1))

    def _alloc_scratch(self) -> None:
        """Scratch for permuting robot data (robot-parallel driver only)."""
        f = self._field
        robot = self.driver == "robot"
        shp = (self.E, self.N) if robot else (1, 1)
        self.tmp_f = f(ti.f32, shp)
        self.tmp_i = f(ti.i32, shp)
        self.tmp_h = f(ti.i8, shp + (max(self.HPmax, self.HRmax),) if robot else (1, 1, 1))
        self.tmp_k = f(ti.i32, shp + (self.K,) if robot else (1, 1, 1))
        self._ticks_since_sort = 0

    def _alloc_metrics(self) -> None:
        """See :mod:`lmms.kernels.sampling` for the slots."""
        f, E, K = self._field, self.E, self.K
        self.m_samp = f(ti.i32, (E, self.S, self.N_SLOTS))
        self.acc_collected = f(ti.i32, (E, K))
        self.m_switches = f(ti.i32, (E, self.W))
        self.m_totals = f(ti.i64, (E, sampling.N_TOTALS))  # 64-bit: sums over 10^6 robots x h
        self.m_intervals = f(ti.i64, (E, sampling.N_INTERVAL_STATS))

    # ------------------------------------------------------------------ state I/O

    def state(self) -> dict:
        """Copy of the world's state as NumPy arrays: robots (E, N) by robot id, pucks
        (E, P), ``tick`` (E,). ``hc``, ``hs`` are the heading's unit vector; ``heading``
        (rad) is derived from it."""
        self._to_logical()
        E, N, P = self.E, self.N, self.P
        shapes = ((E, N), (E, N), (E, P), (E, P))
        arrays = [np.zeros(shp + (len(keys),), dt)
                  for (keys, dt), shp in zip(_PACKS, shapes, strict=True)]
        tk = np.zeros(E, np.int32)
        self._get_state(*arrays, tk)
        st = {}
        for (keys, _), arr in zip(_PACKS, arrays, strict=True):
            for k, (name, _attr) in enumerate(keys):
                st[name] = arr[..., k].copy()
        st["tick"] = tk
        st["heading"] = np.arctan2(st["hs"], st["hc"])
        return st

    def load_state(self, st: dict) -> None:
        """Write back a state dict (all keys of :meth:`state`, or a subset). Positions in m.
        A ``heading`` entry (rad) that differs from atan2(hs, hc) replaces that robot's unit
        heading vector. Marks the puck grids for rebuilding. Histories and metrics are left
        as they are (see :meth:`clear`)."""
        cur = self.state()
        if "heading" in st:
            hc = np.asarray(st.get("hc", cur["hc"]), np.float32).copy()
            hs = np.asarray(st.get("hs", cur["hs"]), np.float32).copy()
            h = np.asarray(st["heading"], np.float64)
            changed = h != np.arctan2(hs, hc)
            hc[changed] = np.cos(h[changed])
            hs[changed] = np.sin(h[changed])
            st = dict(st, hc=hc, hs=hs)
        unknown = set(st) - set(cur)
        if unknown:
            raise KeyError(f"unknown state keys: {sorted(unknown)}")
        packs = []
        for keys, dtype in _PACKS:
            packs.append(np.ascontiguousarray(
                np.stack([np.asarray(st.get(k, cur[k]), dtype) for k, _ in keys], axis=-1)))
        tk = np.ascontiguousarray(np.asarray(st.get("tick", cur["tick"]), np.int32))
        self._set_state(*packs, tk)

    def histories(self) -> dict:
        """Ring buffers, heads, lengths and running counts of both histories (NumPy), by
        robot id (see :mod:`lmms.kernels.histories`)."""
        self._to_logical()
        return {k: getattr(self, k).to_numpy() for k in HISTORY_KEYS}

    @ti.kernel
    def _get_state(self, rf: ti.types.ndarray(), ri: ti.types.ndarray(),
                   pf: ti.types.ndarray(), pi: ti.types.ndarray(), tk: ti.types.ndarray()):
        for e in range(self.E):
            tk[e] = self.tick[e]
            for i in range(self.N):
                for k in ti.static(range(len(self._frf))):
                    rf[e, i, k] = self._frf[k][e, i]
                for k in ti.static(range(len(self._fri))):
                    ri[e, i, k] = self._fri[k][e, i]
            for p in range(self.P):
                for k in ti.static(range(len(self._fpf))):
                    pf[e, p, k] = self._fpf[k][e, p]
                for k in ti.static(range(len(self._fpi))):
                    pi[e, p, k] = self._fpi[k][e, p]

    @ti.kernel
    def _set_state(self, rf: ti.types.ndarray(), ri: ti.types.ndarray(),
                   pf: ti.types.ndarray(), pi: ti.types.ndarray(), tk: ti.types.ndarray()):
        for e in range(self.E):
            self.tick[e] = tk[e]
            for i in range(self.N):
                self.rid[e, i] = i
                for k in ti.static(range(len(self._frf))):
                    self._frf[k][e, i] = rf[e, i, k]
                for k in ti.static(range(len(self._fri))):
                    self._fri[k][e, i] = ri[e, i, k]
            for p in range(self.P):
                for k in ti.static(range(len(self._fpf))):
                    self._fpf[k][e, p] = pf[e, p, k]
                for k in ti.static(range(len(self._fpi))):
                    self._fpi[k][e, p] = pi[e, p, k]
                self.pclaim[e, p] = self.N
            self.g_dirty[e] = 1

    @ti.kernel
    def _clear_kernel(self, mask: ti.types.ndarray()):
        for e in range(self.E):
            if mask[e] != 0:
                for i in range(self.N):
                    self.ph_head[e, i] = 0
                    self.ph_len[e, i] = 0
                    self.rh_head[e, i] = 0
                    self.rh_len[e, i] = 0
                    for h in range(self.HPmax):
                        self.ph_buf[e, i, h] = ti.i8(0)
                    for h in range(self.HRmax):
                        self.rh_buf[e, i, h] = ti.i8(0)
                    for k in range(self.K):
                        self.ph_cnt[e, i, k] = 0
                        self.rh_cnt[e, i, k] = 0
                for s in range(self.S):
                    for k in range(self.N_SLOTS):
                        self.m_samp[e, s, k] = 0
                for k in range(self.K):
                    self.acc_collected[e, k] = 0
                for w in range(self.W):
                    self.m_switches[e, w] = 0
                for k in range(sampling.N_TOTALS):
                    self.m_totals[e, k] = ti.i64(0)
                for k in range(sampling.N_INTERVAL_STATS):
                    self.m_intervals[e, k] = ti.i64(0)
                for p in range(self.P):
                    self.pclaim[e, p] = self.N
                self.rebuild_grid(e)
                self.sample(e, self.tick[e] // self.ticks_per_sample)

    # ------------------------------------------------------------------ memory order

    def _to_logical(self) -> None:
        """Put robots back in id order (slot i holds robot i): before reading or writing
        state from Python."""
        if self.driver == "robot":
            self._perm_logical()
            self._permute()
            self._ticks_since_sort = 0

    def _sort_spatially(self) -> None:
        """Robot-parallel driver: store robots in grid-cell order for memory locality."""
        self._perm_spatial()
        self._permute()

    @ti.kernel
    def _perm_logical(self):
        for e, i in self.rid:
            self.perm[e, self.rid[e, i]] = i

    @ti.kernel
    def _permute(self):
        """Slot k takes what slot perm[e, k] held, for every per-robot field."""
        for q in ti.static(range(len(self._perm_f))):
            for e, k in ti.ndrange(self.E, self.N):
                self.tmp_f[e, k] = self._perm_f[q][e, self.perm[e, k]]
            for e, k in ti.ndrange(self.E, self.N):
                self._perm_f[q][e, k] = self.tmp_f[e, k]
        for q in ti.static(range(len(self._perm_i))):
            for e, k in ti.ndrange(self.E, self.N):
                self.tmp_i[e, k] = self._perm_i[q][e, self.perm[e, k]]
            for e, k in ti.ndrange(self.E, self.N):
                self._perm_i[q][e, k] = self.tmp_i[e, k]
        for q in ti.static(range(len(self._perm_h))):
            for e, k in ti.ndrange(self.E, self.N):
                for h in range(self._perm_h[q][1]):
                    self.tmp_h[e, k, h] = self._perm_h[q][0][e, self.perm[e, k], h]
            for e, k in ti.ndrange(self.E, self.N):
                for h in range(self._perm_h[q][1]):
                    self._perm_h[q][0][e, k, h] = self.tmp_h[e, k, h]
        for q in ti.static(range(len(self._perm_k))):
            for e, k in ti.ndrange(self.E, self.N):
                for c in range(self.K):
                    self.tmp_k[e, k, c] = self._perm_k[q][e, self.perm[e, k], c]
            for e, k in ti.ndrange(self.E, self.N):
                for c in range(self.K):
                    self._perm_k[q][e, k, c] = self.tmp_k[e, k, c]

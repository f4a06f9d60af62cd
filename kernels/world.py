"""The embodied world: robots, pucks, sensors and controller as Taichi fields and kernels.

Layout (struct of arrays, leading environment axis, as in VMAS): robots ``(E, N)``, pucks
``(E, P)``, histories ``(E, N, H)`` ring buffers with running per-type counts ``(E, N, K)``.
One environment is one independent run; environments may differ in seed/run id and in history
lengths (so one batch can hold a whole parameter study).

A tick (``dt`` seconds) is synchronous: every robot senses the world as it was at the start of
the tick, then all act. Phases of one tick in one environment:

1. ``sense_act`` per robot: Observing (odometry since the last observation >= 2 m: record every
   puck and beacon in the camera cone, apply the transition rule), then the motion behaviour by
   the priority of paper Table I: Avoiding (sonar echo within range) > Grasping (break-beam on)
   > Visual Servoing (desired-type puck in the cone) > Wandering. Writes a candidate pose.
2. ``resolve`` per robot: a candidate move is accepted only if it keeps the body inside the wall
   and clear of every other robot's old *and* candidate position (as Stage does, a blocked robot
   stalls; rotation is always allowed). Any mix of accepted and rejected moves is then
   overlap-free, and the rule does not depend on the order robots are visited.
3. ``commit`` per robot: the new pose, task and odometry.
4. pucks: a claimed puck (lowest robot index wins, via atomic min) is consumed and a puck of the
   same type appears at a uniformly random free spot.
5. metrics, at sample boundaries.

Randomness comes from :mod:`lmms.kernels.rng` keyed by (seed, run, entity, tick, purpose), so a
run is bit-identical for any thread count. Per-robot logic is written once as ``ti.func``
methods; ``advance_env`` is the env-parallel driver (outer parallel loop over environments,
each running many ticks serially within one launch).
"""

import math

import numpy as np
import taichi as ti

from lmms.kernels import fastmath, rng
from lmms.schedule import target_counts

# Behaviour codes (what moved the robot in the last tick).
WANDERING = 0
AVOIDING = 1
VISUAL_SERVOING = 2
GRASPING = 3
BEHAVIOURS = ("wandering", "avoiding", "visual_servoing", "grasping")

AVOID_SIGN = 5  # rng purpose for breaking a head-on tie when starting to avoid

_BIG = 1.0e9
_DTYPE_BYTES = {ti.f32: 4, ti.i32: 4, ti.i8: 1, ti.i64: 8}


def _placement_rng(seed: int, run: int, what: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), int(run), 0x504C4143, what])


@ti.data_oriented
class World:
    """E independent environments of one scenario, on the Taichi runtime already initialised.

    ``driver``: "env" (environments in parallel, many ticks per launch: small swarms, many
    runs) or "robot" (one tick per launch, parallel over every robot and puck, neighbours
    from uniform grids: large swarms); both give identical results.
    ``run_ids`` (E,) label each environment's random streams (default 0..E-1);
    ``puck_histories`` / ``robot_histories`` (E,) override the scenario's history lengths per
    environment. Call :meth:`reset` before :meth:`advance`, and :meth:`close` when done (frees
    the fields' SNode tree; a process has a limited number of them).
    """

    def __init__(self, sc, n_envs: int, *, seed: int | None = None, run_ids=None,
                 puck_histories=None, robot_histories=None, driver: str = "env"):
        if driver not in ("env", "robot"):
            raise ValueError(f"driver must be 'env' or 'robot', got {driver!r}")
        self.driver = driver
        self.sc = sc
        E = self.E = int(n_envs)
        N = self.N = int(sc.robots.count)
        P = self.P = int(sc.pucks.count)
        K = self.K = int(len(sc.tasks.names))
        self.seed = int(sc.run.seed if seed is None else seed) & 0xFFFFFFFF
        self.run_ids = np.arange(E, dtype=np.int32) if run_ids is None else np.asarray(
            run_ids, dtype=np.int32)
        hp = np.full(E, sc.controller.puck_history) if puck_histories is None else np.asarray(
            puck_histories)
        hr = np.full(E, sc.controller.robot_history) if robot_histories is None else np.asarray(
            robot_histories)
        self.hp_np = hp.astype(np.int32)
        self.hr_np = hr.astype(np.int32)
        HP = self.HPmax = int(self.hp_np.max())
        HR = self.HRmax = int(self.hr_np.max())

        # ---- compile-time constants (SI units, radians) ----
        run = sc.run
        self.dt = float(run.dt)
        self.tps = int(round(run.sample_interval / run.dt))  # ticks per sample
        self.tpw = int(round(run.switch_window / run.dt))  # ticks per switch window
        self.n_ticks_total = int(round(run.duration / run.dt))
        self.S = self.n_ticks_total // self.tps + 1
        self.W = max(1, self.n_ticks_total // self.tpw)
        self.R = float(sc.arena.radius)
        self.RR = 0.5 * float(sc.robots.diameter)
        self.PR = 0.5 * float(sc.pucks.diameter)
        # pucks lie within this radius (the wall clearance of their centres)
        self.puck_lim = self.R - max(self.PR, float(sc.pucks.wall_clearance))
        self.cruise = float(sc.robots.cruise_speed)
        self.vmax = float(sc.robots.max_speed)
        self.wmax = math.radians(sc.robots.max_turn_rate_deg)
        sen = sc.sensors
        self.sonar_range = float(sen.sonar_range)
        n_son = int(sen.sonar_count)
        fov = math.radians(sen.sonar_fov_deg)
        bw = fov / n_son  # each transducer covers its share of the ring: full coverage
        self.sonar_lo = [-0.5 * fov + k * bw for k in range(n_son)]
        self.sonar_hi = [-0.5 * fov + (k + 1) * bw for k in range(n_son)]
        self.sonar_lo_cs = [(math.cos(a), math.sin(a)) for a in self.sonar_lo]
        self.sonar_hi_cs = [(math.cos(a), math.sin(a)) for a in self.sonar_hi]
        self.cam_r2 = float(sen.camera_range) ** 2
        self.cam_half = 0.5 * math.radians(sen.camera_fov_deg)
        self.cam_cos = math.cos(self.cam_half)
        self.cam_cos2 = self.cam_cos ** 2
        self.cam_sin = math.sin(self.cam_half)
        self.cam_r = float(sen.camera_range)
        self.grip_near = self.RR
        self.grip_far = self.RR + float(sen.gripper_depth)
        self.grip_half = 0.5 * float(sen.gripper_width)
        # every point of the jaws is within this distance of the centre
        self.grip_far2 = self.grip_far ** 2 + self.grip_half ** 2
        self.grip_reach = math.sqrt(self.grip_far2)
        ctl = sc.controller
        self.obs_dist = float(ctl.observation_distance)
        self.ws_min, self.ws_max = float(ctl.wander_straight_min), float(ctl.wander_straight_max)
        self.wt_min, self.wt_max = float(ctl.wander_turn_min), float(ctl.wander_turn_max)
        self.wr_min = math.radians(ctl.wander_turn_rate_min_deg)
        self.wr_max = math.radians(ctl.wander_turn_rate_max_deg)
        self.servo_gain = float(ctl.servo_gain)
        self.avoid_rate = math.radians(ctl.avoid_turn_rate_deg)
        self.grasp_any = bool(ctl.grasp_any_type)
        self.respawn_attempts = 64

        # ---- fields ----
        fb = ti.FieldsBuilder()

        self._nbytes = 0

        def f(dtype, shape):
            self._nbytes += int(np.prod(shape)) * _DTYPE_BYTES[dtype]
            x = ti.field(dtype)
            fb.dense(ti.ij if len(shape) == 2 else (ti.i if len(shape) == 1 else ti.ijk),
                     shape).place(x)
            return x

        # per environment
        self.run_id = f(ti.i32, (E,))
        self.hp = f(ti.i32, (E,))
        self.hr = f(ti.i32, (E,))
        self.tick = f(ti.i32, (E,))
        # robots
        # heading is kept as a unit vector (hc, hs) = (cos, sin): no trig per tick
        self.rx, self.ry = f(ti.f32, (E, N)), f(ti.f32, (E, N))
        self.hc, self.hs = f(ti.f32, (E, N)), f(ti.f32, (E, N))
        self.cx, self.cy = f(ti.f32, (E, N)), f(ti.f32, (E, N))
        self.chc, self.chs = f(ti.f32, (E, N)), f(ti.f32, (E, N))
        self.task, self.tnext = f(ti.i32, (E, N)), f(ti.i32, (E, N))
        self.alive = f(ti.i32, (E, N))
        # Robot identity. The robot-parallel driver keeps robots in memory in spatial order
        # (re-sorted every few ticks); slot i then holds robot rid[e, i]. Everything that
        # depends on identity (random streams, tie-breaks, sighting order) uses rid, so the
        # order in memory never changes a result. The env-parallel driver keeps rid = i.
        self.rid = f(ti.i32, (E, N))
        self.perm = f(ti.i32, (E, N))
        self.odo = f(ti.f32, (E, N))
        self.accept = f(ti.i32, (E, N))
        # neighbour lists for sonar and collisions: robots within nb_r at the tick's start
        # (the sonar reach, or the farthest two bodies can close in one tick)
        self.NB = 16 if driver == "env" else 1  # the robot driver uses grids instead
        self.nb_r = max(self.sonar_range + 2 * self.RR, 2 * self.RR + 2 * self.vmax * self.dt
                        ) + 1e-3
        self.nb_cnt = f(ti.i32, (E, N) if driver == "env" else (1, 1))
        self.nb_list = f(ti.i32, (E, N, self.NB) if driver == "env" else (1, 1, 1))
        self.beh = f(ti.i32, (E, N))
        self.avoid_dir = f(ti.i32, (E, N))
        self.wphase = f(ti.i32, (E, N))
        self.wtimer = f(ti.f32, (E, N))
        self.wrate = f(ti.f32, (E, N))
        self.last_obs = f(ti.i32, (E, N))
        # histories: ring buffers + running counts
        self.ph_buf = f(ti.i8, (E, N, HP))
        self.ph_head, self.ph_len = f(ti.i32, (E, N)), f(ti.i32, (E, N))
        self.ph_cnt = f(ti.i32, (E, N, K))
        self.rh_buf = f(ti.i8, (E, N, HR))
        self.rh_head, self.rh_len = f(ti.i32, (E, N)), f(ti.i32, (E, N))
        self.rh_cnt = f(ti.i32, (E, N, K))
        # pucks
        self.px, self.py = f(ti.f32, (E, P)), f(ti.f32, (E, P))
        self.ptype = f(ti.i32, (E, P))  # -1: no puck in this slot
        self.pclaim = f(ti.i32, (E, P))  # N: unclaimed
        # uniform grid over the pucks of each environment, rebuilt (counting sort, by cell
        # then index) only when a puck moves or changes type: pucks are static otherwise
        # about one puck per cell, never finer than a quarter of the camera range
        self.cell = float(max(sen.camera_range / 4.0, math.sqrt(sc.arena.area / max(P, 1))))
        self.G = int(math.ceil(2.0 * self.R / self.cell))
        # keyed by (type, cell): the pucks of one type in one grid row are contiguous
        self.G2 = self.G * self.G
        self.g_start = f(ti.i32, (E, K * self.G2 + 1))
        self.g_fill = f(ti.i32, (E, K * self.G2))
        self.g_idx = f(ti.i32, (E, P))
        self.g_x, self.g_y = f(ti.f32, (E, P)), f(ti.f32, (E, P))
        self.g_type = f(ti.i32, (E, P))
        self.g_dirty = f(ti.i32, (E,))
        # robot-parallel driver: a uniform grid over the alive robots, rebuilt every tick
        # (counting sort; the order inside a cell is arbitrary, every user is order-free)
        self.rcell = float(max(self.nb_r, math.sqrt(sc.arena.area / (4.0 * max(N, 1)))))
        # a multiple of TILE, so that the cells also tile into TILE x TILE blocks
        self.TILE = 8
        self.RG = int(math.ceil(2.0 * self.R / self.rcell / self.TILE)) * self.TILE
        self.rg_start = f(ti.i32, (E, self.RG * self.RG + 1))
        self.rg_fill = f(ti.i32, (E, self.RG * self.RG))
        self.rg_idx = f(ti.i32, (E, N))
        self.rg_on = f(ti.i32, (E,))  # always 1: "rebuild this environment's robot grid"
        self.SCAN_BLOCKS = 64
        self.scan_sum = f(ti.i32, (E, self.SCAN_BLOCKS))
        #: ticks between spatial re-sorts of the robots (robot-parallel driver)
        self.reorder_every = 100
        # scratch for permuting robot data (robot-parallel driver only)
        shp = (E, N) if driver == "robot" else (1, 1)
        self.tmp_f = f(ti.f32, shp)
        self.tmp_i = f(ti.i32, shp)
        self.tmp_h = f(ti.i8, shp + (max(HP, HR),) if driver == "robot" else (1, 1, 1))
        self.tmp_k = f(ti.i32, shp + (K,) if driver == "robot" else (1, 1, 1))
        self._ticks_since_sort = 0
        # metrics
        # per sample: robots per task [0, K), pucks per type [K, 2K), collected per type
        # [2K, 3K), alive robots [3K]
        self.m_samp = f(ti.i32, (E, self.S, 3 * K + 1))
        self.acc_collected = f(ti.i32, (E, K))
        self.m_switches = f(ti.i32, (E, self.W))
        # totals: observations, pucks seen, robots seen, failed respawns
        self.m_cnt = f(ti.i64, (E, 4))  # 64-bit: sums over 10^6 robots x hours
        # intervals between a robot's consecutive observations, in ticks: count, sum, sum of
        # squares (integers: exact in any summation order)
        self.m_ivl = f(ti.i64, (E, 3))
        self._tree = fb.finalize()
        self._closed = False
        self.rg_on.fill(1)
        self._perm_f = [self.rx, self.ry, self.hc, self.hs, self.odo, self.wtimer, self.wrate]
        self._perm_i = [self.task, self.alive, self.wphase, self.avoid_dir, self.beh,
                        self.accept, self.last_obs, self.rid, self.ph_head, self.ph_len,
                        self.rh_head, self.rh_len]
        self._perm_h = [(self.ph_buf, HP), (self.rh_buf, HR)]
        self._perm_k = [self.ph_cnt, self.rh_cnt]
        self._frf = [getattr(self, k) for k in self._RF]
        self._fri = [getattr(self, k) for k in self._RI]
        self._fpf = [getattr(self, k) for k in self._PF]
        self._fpi = [getattr(self, k) for k in self._PI]

    # ------------------------------------------------------------------ life cycle

    def nbytes(self) -> int:
        """Bytes of Taichi field memory this world holds (all environments)."""
        return self._nbytes

    def close(self) -> None:
        """Free the Taichi fields of this world."""
        if not self._closed:
            self._tree.destroy()
            self._closed = True

    def reset(self, env_index=None) -> None:
        """Random initial layout for environments ``env_index`` (None: all).

        Robots: uniform, non-overlapping, inside the wall, uniform heading; the first
        round(f_k * N) robots (by index) forage task k. Pucks: uniform on free floor, the first
        round(f_k * P) of type k. Histories empty, odometry 0, metrics cleared. Drawn with NumPy
        generators keyed by (seed, run id), so a reset is reproducible.
        """
        envs = np.arange(self.E) if env_index is None else np.atleast_1d(env_index)
        st = self.state()
        for e in envs:
            run = int(self.run_ids[e])
            g = _placement_rng(self.seed, run, 1)
            x, y = _place_discs(g, self.N, self.R - self.RR, self.RR)
            st["rx"][e], st["ry"][e] = x, y
            th = g.uniform(-math.pi, math.pi, self.N)
            st["hc"][e], st["hs"][e] = np.cos(th), np.sin(th)
            st["task"][e] = g.permutation(_split(self.N, self.sc.robots.initial_fractions))
            st["alive"][e] = 1
            st["wtimer"][e] = g.uniform(self.ws_min, self.ws_max, self.N)
            gp = _placement_rng(self.seed, run, 2)
            qx, qy = _place_free(gp, self.P, self.puck_lim, x, y, self.RR + self.PR,
                                 2.0 * self.PR)
            st["px"][e], st["py"][e] = qx, qy
            st["ptype"][e] = gp.permutation(_split(self.P, self.sc.tasks.initial_puck_fractions))
            for k in ("odo", "wphase", "wrate", "avoid_dir", "beh", "accept"):
                st[k][e] = 0
            st["last_obs"][e] = -1
            st["tick"][e] = 0
        st.pop("heading")
        self.load_state(st)
        self.clear(envs)

    def clear(self, env_index=None) -> None:
        """Empty the histories, zero odometry-free metrics and record sample 0 (the current
        state) for environments ``env_index`` (None: all). Used after hand-placing a world."""
        mask = np.zeros(self.E, dtype=np.int32)
        mask[np.arange(self.E) if env_index is None else np.atleast_1d(env_index)] = 1
        self.run_id.from_numpy(self.run_ids)
        self.hp.from_numpy(self.hp_np)
        self.hr.from_numpy(self.hr_np)
        self._clear_kernel(mask)

    # robot float, robot int, puck float, puck int state fields, in packing order
    _RF = ("rx", "ry", "hc", "hs", "odo", "wtimer", "wrate")
    _RI = ("task", "alive", "wphase", "avoid_dir", "beh", "accept", "last_obs")
    _PF = ("px", "py")
    _PI = ("ptype",)

    def state(self) -> dict:
        """Copy of the world's state as NumPy arrays: robots (E, N) by robot id, pucks
        (E, P), ``tick`` (E,). ``heading`` (rad) is derived from the unit vector (``hc``,
        ``hs``)."""
        self._to_logical()
        E, N, P = self.E, self.N, self.P
        rf = np.zeros((E, N, len(self._RF)), np.float32)
        ri = np.zeros((E, N, len(self._RI)), np.int32)
        pf = np.zeros((E, P, len(self._PF)), np.float32)
        pi = np.zeros((E, P, len(self._PI)), np.int32)
        tk = np.zeros(E, np.int32)
        self._get_state(rf, ri, pf, pi, tk)
        st = {}
        for names, arr in ((self._RF, rf), (self._RI, ri), (self._PF, pf), (self._PI, pi)):
            for k, name in enumerate(names):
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
        for names, dtype in ((self._RF, np.float32), (self._RI, np.int32),
                             (self._PF, np.float32), (self._PI, np.int32)):
            packs.append(np.ascontiguousarray(
                np.stack([np.asarray(st.get(k, cur[k]), dtype) for k in names], axis=-1)))
        tk = np.ascontiguousarray(np.asarray(st.get("tick", cur["tick"]), np.int32))
        self._set_state(*packs, tk)

    def histories(self) -> dict:
        """Ring buffers, heads, lengths and running counts of both histories (NumPy), by
        robot id."""
        self._to_logical()
        names = ("ph_buf", "ph_head", "ph_len", "ph_cnt", "rh_buf", "rh_head", "rh_len",
                 "rh_cnt")
        return {k: getattr(self, k).to_numpy() for k in names}

    def metrics(self) -> dict:
        """In-kernel metrics as NumPy arrays: ``robots``, ``pucks``, ``collected`` (E, S, K),
        ``alive`` (E, S), ``switches`` (E, W), totals ``obs``, ``pseen``, ``rseen``,
        ``respawn_fail`` (E,), and ``interval_ticks`` (E, 3): count, sum and sum of squares
        of the intervals between consecutive observations of a robot, in ticks. See
        :mod:`lmms.result` for their meaning."""
        K = self.K
        samp = self.m_samp.to_numpy()
        cnt = self.m_cnt.to_numpy()
        return {
            "robots": samp[..., :K], "pucks": samp[..., K:2 * K],
            "collected": samp[..., 2 * K:3 * K], "alive": samp[..., 3 * K],
            "switches": self.m_switches.to_numpy(),
            "obs": cnt[:, 0], "pseen": cnt[:, 1], "rseen": cnt[:, 2],
            "respawn_fail": cnt[:, 3],
            "interval_ticks": self.m_ivl.to_numpy(),  # (E, 3): count, sum, sum of squares
        }

    def compile(self) -> None:
        """Compile this world's stepping kernels now (a few seconds the first time; Taichi
        caches them on disk), so that timing :meth:`advance` measures stepping only."""
        if self.driver == "env":
            self.advance_env(0)
            return
        self._perm_spatial()
        self._permute()
        self.tick_robot(0)

    def advance(self, n_ticks: int) -> None:
        """Advance every environment by ``n_ticks`` ticks with this world's driver."""
        if n_ticks <= 0:
            return
        if self.driver == "env":
            self.advance_env(int(n_ticks))
        else:
            if self.g_dirty.to_numpy().any():
                self._rebuild_dirty()
            for _ in range(int(n_ticks)):
                if self._ticks_since_sort % self.reorder_every == 0:
                    self._sort_spatially()
                self._ticks_since_sort += 1
                self.tick_robot(1)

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

    @ti.func
    def tile_key(self, x, y):
        """Robot-grid cell of (x, y) numbered tile by tile (TILE x TILE cells, tiles and the
        cells inside them row-major): robots close in this order are close in 2-D, so the
        data their sensing touches stays in cache."""
        T = self.TILE
        cx = self.grid_index(x, self.rcell, self.RG)
        cy = self.grid_index(y, self.rcell, self.RG)
        return ((cy // T) * (self.RG // T) + cx // T) * (T * T) + (cy % T) * T + cx % T

    @ti.kernel
    def _perm_spatial(self):
        # a counting sort by tile key, using the robot grid's arrays as scratch (the grid
        # is rebuilt at the start of every tick)
        for e, c in self.rg_fill:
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

    @ti.kernel
    def _rebuild_dirty(self):
        for e in range(self.E):
            if self.g_dirty[e] != 0:
                self.rebuild_grid(e)

    # ------------------------------------------------------------------ kernels

    @ti.kernel
    def advance_env(self, n: ti.i32):
        """Env-parallel driver: environments in parallel, ``n`` ticks serially in each."""
        for e in range(self.E):
            if self.g_dirty[e] != 0:
                self.rebuild_grid(e)
            for _ in range(n):
                self.tick_env(e)

    @ti.kernel
    def tick_robot(self, go: ti.i32):
        """Robot-parallel driver: one tick of every environment, each phase a parallel
        loop over (environment, robot) or (environment, puck), all in one launch.
        ``go`` = 0 runs nothing (used to compile the kernel ahead of timing)."""
        ne = self.E * go
        # robot grid
        for e, c in ti.ndrange(ne, self.RG * self.RG):
            self.rg_fill[e, c] = 0
        for e, i in ti.ndrange(ne, self.N):
            if self.alive[e, i] != 0:
                ti.atomic_add(self.rg_fill[e, self.rcell_of(self.rx[e, i], self.ry[e, i])], 1)
        self.scan_cells(self.rg_fill, self.rg_start, self.RG * self.RG, self.rg_on, ne)
        for e, i in ti.ndrange(ne, self.N):
            if self.alive[e, i] != 0:
                k = ti.atomic_add(self.rg_fill[e, self.rcell_of(self.rx[e, i], self.ry[e, i])],
                                  1)
                self.rg_idx[e, k] = i
        # the tick's phases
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
        # puck grid, where a puck moved
        for e, c in ti.ndrange(ne, self.K * self.G2):
            if self.g_dirty[e] != 0:
                self.g_fill[e, c] = 0
        for e, p in ti.ndrange(ne, self.P):
            if self.g_dirty[e] != 0 and self.ptype[e, p] >= 0:
                ti.atomic_add(self.g_fill[e, self.key_of(e, p)], 1)
        self.scan_cells(self.g_fill, self.g_start, self.K * self.G2, self.g_dirty, ne)
        for e, p in ti.ndrange(ne, self.P):
            if self.g_dirty[e] != 0 and self.ptype[e, p] >= 0:
                k = ti.atomic_add(self.g_fill[e, self.key_of(e, p)], 1)
                self.g_idx[e, k] = p
                self.g_x[e, k] = self.px[e, p]
                self.g_y[e, k] = self.py[e, p]
                self.g_type[e, k] = self.ptype[e, p]
        # samples (counts by atomics: exact, order-free)
        for e in range(ne):
            self.g_dirty[e] = 0
            t1 = self.tick[e] + 1
            if t1 % self.tps == 0 and t1 // self.tps < self.S:
                s = t1 // self.tps
                for k in range(2 * self.K):
                    self.m_samp[e, s, k] = 0
                self.m_samp[e, s, 3 * self.K] = 0
                for k in range(self.K):
                    self.m_samp[e, s, 2 * self.K + k] = self.acc_collected[e, k]
                    self.acc_collected[e, k] = 0
        for e, i in ti.ndrange(ne, self.N):
            t1 = self.tick[e] + 1
            if t1 % self.tps == 0 and t1 // self.tps < self.S and self.alive[e, i] != 0:
                s = t1 // self.tps
                ti.atomic_add(self.m_samp[e, s, self.task[e, i]], 1)
                ti.atomic_add(self.m_samp[e, s, 3 * self.K], 1)
        for e, p in ti.ndrange(ne, self.P):
            t1 = self.tick[e] + 1
            if t1 % self.tps == 0 and t1 // self.tps < self.S and self.ptype[e, p] >= 0:
                ti.atomic_add(self.m_samp[e, t1 // self.tps, self.K + self.ptype[e, p]], 1)
        for e in range(ne):
            self.tick[e] += 1

    @ti.func
    def scan_cells(self, fill: ti.template(), start: ti.template(), n: ti.template(),
                   on: ti.template(), ne):
        """Exclusive prefix sum of ``fill`` (E, n) into ``start`` (E, n + 1) for the
        first ``ne`` environments with ``on[e] != 0``, in SCAN_BLOCKS parallel blocks; afterwards
        ``fill`` = ``start`` (the scatter cursors of a counting sort)."""
        B = self.SCAN_BLOCKS
        for e, b in ti.ndrange(ne, B):
            if on[e] != 0:
                acc = 0
                for c in range(b * n // B, (b + 1) * n // B):
                    acc += fill[e, c]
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
                    v = fill[e, c]
                    start[e, c] = acc
                    fill[e, c] = acc
                    acc += v

    @ti.kernel
    def _get_state(self, rf: ti.types.ndarray(), ri: ti.types.ndarray(),
                   pf: ti.types.ndarray(), pi: ti.types.ndarray(), tk: ti.types.ndarray()):
        for e in range(self.E):
            tk[e] = self.tick[e]
            for i in range(self.N):
                for k in ti.static(range(len(self._RF))):
                    rf[e, i, k] = self._frf[k][e, i]
                for k in ti.static(range(len(self._RI))):
                    ri[e, i, k] = self._fri[k][e, i]
            for p in range(self.P):
                for k in ti.static(range(len(self._PF))):
                    pf[e, p, k] = self._fpf[k][e, p]
                for k in ti.static(range(len(self._PI))):
                    pi[e, p, k] = self._fpi[k][e, p]

    @ti.kernel
    def _set_state(self, rf: ti.types.ndarray(), ri: ti.types.ndarray(),
                   pf: ti.types.ndarray(), pi: ti.types.ndarray(), tk: ti.types.ndarray()):
        for e in range(self.E):
            self.tick[e] = tk[e]
            for i in range(self.N):
                self.rid[e, i] = i
                for k in ti.static(range(len(self._RF))):
                    self._frf[k][e, i] = rf[e, i, k]
                for k in ti.static(range(len(self._RI))):
                    self._fri[k][e, i] = ri[e, i, k]
            for p in range(self.P):
                for k in ti.static(range(len(self._PF))):
                    self._fpf[k][e, p] = pf[e, p, k]
                for k in ti.static(range(len(self._PI))):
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
                    for k in range(3 * self.K + 1):
                        self.m_samp[e, s, k] = 0
                for k in range(self.K):
                    self.acc_collected[e, k] = 0
                for w in range(self.W):
                    self.m_switches[e, w] = 0
                for k in range(4):
                    self.m_cnt[e, k] = ti.i64(0)
                for k in range(3):
                    self.m_ivl[e, k] = ti.i64(0)
                for p in range(self.P):
                    self.pclaim[e, p] = self.N
                self.rebuild_grid(e)
                self.sample(e, self.tick[e] // self.tps)

    @ti.func
    def tick_env(self, e):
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
        if t1 % self.tps == 0:
            s = t1 // self.tps
            if s < self.S:
                self.sample(e, s)

    @ti.func
    def rebuild_grid(self, e):
        """Counting sort of environment e's pucks by (type, cell), stable in puck index."""
        G2 = self.K * self.G2
        for c in range(G2):
            self.g_fill[e, c] = 0
        for p in range(self.P):
            if self.ptype[e, p] >= 0:
                self.g_fill[e, self.key_of(e, p)] += 1
        acc = 0
        for c in range(G2):
            self.g_start[e, c] = acc
            acc += self.g_fill[e, c]
            self.g_fill[e, c] = self.g_start[e, c]
        self.g_start[e, G2] = acc
        for p in range(self.P):
            tp = self.ptype[e, p]
            if tp >= 0:
                c = self.key_of(e, p)
                k = self.g_fill[e, c]
                self.g_fill[e, c] = k + 1
                self.g_idx[e, k] = p
                self.g_x[e, k] = self.px[e, p]
                self.g_y[e, k] = self.py[e, p]
                self.g_type[e, k] = tp
        self.g_dirty[e] = 0

    @ti.func
    def key_of(self, e, p):
        """Puck grid key of puck p: type * G^2 + cell."""
        return self.ptype[e, p] * self.G2 + self.cell_of(self.px[e, p], self.py[e, p])

    @ti.func
    def puck_row(self, e, k, cy, ix0, ix1):
        """Range [lo, hi) of the sorted puck arrays holding type-k pucks of row cy,
        columns ix0..ix1."""
        base = k * self.G2 + cy * self.G
        return self.g_start[e, base + ix0], self.g_start[e, base + ix1 + 1]

    @ti.func
    def cell_index(self, v):
        return self.grid_index(v, self.cell, self.G)

    @ti.func
    def cell_of(self, x, y):
        return self.cell_index(y) * self.G + self.cell_index(x)

    @ti.func
    def grid_index(self, v, cell: ti.template(), G: ti.template()):
        """Column (or row) of coordinate v in a G x G grid of ``cell``-metre cells laid
        over the arena's bounding square (clamped at the edges)."""
        return ti.max(0, ti.min(G - 1, ti.cast(ti.floor((v + self.R) / cell), ti.i32)))

    @ti.func
    def rcell_of(self, x, y):
        return (self.grid_index(y, self.rcell, self.RG) * self.RG
                + self.grid_index(x, self.rcell, self.RG))

    @ti.func
    def cone_box(self, x, y, c, s, cell: ti.template(), G: ti.template()):
        """Columns and rows (ix0, ix1, iy0, iy1) of the grid cells under the bounding box
        of the camera cone of a robot at (x, y) heading (c, s)."""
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
        if ti.static(self.cam_half >= 0.5 * math.pi):
            x0, x1, y0, y1 = -rc, rc, -rc, rc
        return (self.grid_index(x + x0, cell, G), self.grid_index(x + x1, cell, G),
                self.grid_index(y + y0, cell, G), self.grid_index(y + y1, cell, G))

    # ---- per-robot logic (shared by every driver) ----

    @ti.func
    def sense_act(self, e, i, t, rp: ti.template()):
        """Phase 1 for robot i: observe, choose a behaviour, write the candidate pose."""
        x = self.rx[e, i]
        y = self.ry[e, i]
        c = self.hc[e, i]
        s = self.hs[e, i]
        task = self.task[e, i]
        v = 0.0
        w = 0.0
        if self.alive[e, i] != 0:
            if self.odo[e, i] >= self.obs_dist:
                if ti.static(rp):
                    self.observe_grid(e, i, x, y, c, s)
                else:
                    self.observe_scan(e, i, x, y, c, s)
                task = self.decide(e, i, t, task)
                self.odo[e, i] = 0.0
                last = self.last_obs[e, i]
                if last >= 0:
                    d = ti.cast(t - last, ti.i64)
                    self.m_ivl[e, 0] += ti.i64(1)
                    self.m_ivl[e, 1] += d
                    self.m_ivl[e, 2] += d * d
                self.last_obs[e, i] = t
            near, bearing = self.sonar(e, i, x, y, c, s, rp)
            beh = WANDERING
            if near < self.sonar_range:
                beh = AVOIDING
                if self.avoid_dir[e, i] == 0:
                    d = 1
                    if bearing > 0.0:
                        d = -1
                    elif bearing == 0.0:
                        u = rng.uniform(self.seed, self.run_id[e], self.rid[e, i], t, AVOID_SIGN)
                        if u < 0.5:
                            d = -1
                    self.avoid_dir[e, i] = d
                w = self.avoid_dir[e, i] * self.avoid_rate
            else:
                self.avoid_dir[e, i] = 0
                beam_p, found, sf, sl = self.puck_scan(e, i, x, y, c, s, task)
                if beam_p >= 0:
                    beh = GRASPING
                    ti.atomic_min(self.pclaim[e, beam_p], self.rid[e, i])
                elif found != 0:
                    beh = VISUAL_SERVOING
                    v = self.cruise
                    w = self.servo_gain * fastmath.atan2(sl, sf)
                else:
                    v, w = self.wander(e, i, t)
            self.beh[e, i] = beh
        v = ti.min(v, self.vmax)
        w = ti.max(-self.wmax, ti.min(self.wmax, w))
        # Rotate the heading by w*dt (Taylor series to the 7th order: exact to f32 for any
        # turn a tick allows), renormalise, then move along the new heading.
        nc = c
        ns = s
        if w != 0.0:
            a = w * self.dt
            a2 = a * a
            ca = 1.0 - a2 / 2.0 * (1.0 - a2 / 12.0 * (1.0 - a2 / 30.0))
            sa = a * (1.0 - a2 / 6.0 * (1.0 - a2 / 20.0 * (1.0 - a2 / 42.0)))
            nc = c * ca - s * sa
            ns = s * ca + c * sa
            inv = 1.0 / ti.sqrt(nc * nc + ns * ns)
            nc *= inv
            ns *= inv
        self.chc[e, i] = nc
        self.chs[e, i] = ns
        self.cx[e, i] = x + v * self.dt * nc
        self.cy[e, i] = y + v * self.dt * ns
        self.tnext[e, i] = task

    @ti.func
    def observe_scan(self, e, i, x, y, c, s):
        """Observing (env-parallel): push every puck, then every beacon, in the camera cone
        into the histories, each in index order."""
        npk = 0
        for p in range(self.P):
            tp = self.ptype[e, p]
            if tp >= 0:
                if self.in_cone(self.px[e, p] - x, self.py[e, p] - y, c, s):
                    self.push_puck(e, i, tp)
                    npk += 1
        nrb = 0
        for j in range(self.N):
            if j != i and self.alive[e, j] != 0:
                if self.in_cone(self.rx[e, j] - x, self.ry[e, j] - y, c, s):
                    self.push_robot(e, i, self.task[e, j])
                    nrb += 1
        self.m_cnt[e, 0] += 1
        self.m_cnt[e, 1] += npk
        self.m_cnt[e, 2] += nrb

    @ti.func
    def observe_grid(self, e, i, x, y, c, s):
        """Observing (robot-parallel): the same result as :meth:`observe_scan`, with the
        candidates taken from the grids in arbitrary order. Each sighting's rank by index
        among the m sightings fixes its ring-buffer slot, as if pushed in index order; only
        the last H ranks can survive, so the others are skipped."""
        ix0, ix1, iy0, iy1 = self.cone_box(x, y, c, s, self.cell, self.G)
        m = 0
        for tk in ti.static(range(self.K)):
            for cy in range(iy0, iy1 + 1):
                lo, hi = self.puck_row(e, tk, cy, ix0, ix1)
                for k in range(lo, hi):
                    if self.in_cone(self.g_x[e, k] - x, self.g_y[e, k] - y, c, s):
                        m += 1
        if m > 0:
            H = self.hp[e]
            h = self.ph_head[e, i]
            for tk in ti.static(range(self.K)):
                for cy in range(iy0, iy1 + 1):
                    lo, hi = self.puck_row(e, tk, cy, ix0, ix1)
                    for k in range(lo, hi):
                        if self.in_cone(self.g_x[e, k] - x, self.g_y[e, k] - y, c, s):
                            p = self.g_idx[e, k]
                            r = 0
                            if m > 1:
                                for tk2 in ti.static(range(self.K)):
                                    for cy2 in range(iy0, iy1 + 1):
                                        lo2, hi2 = self.puck_row(e, tk2, cy2, ix0, ix1)
                                        for k2 in range(lo2, hi2):
                                            if self.g_idx[e, k2] < p and self.in_cone(
                                                    self.g_x[e, k2] - x, self.g_y[e, k2] - y,
                                                    c, s):
                                                r += 1
                            if r >= m - H:
                                self.ph_buf[e, i, (h + r) % H] = ti.cast(tk, ti.i8)
            self.ph_head[e, i] = (h + m) % H
            self.ph_len[e, i] = ti.min(H, self.ph_len[e, i] + m)
            for k in range(self.K):
                self.ph_cnt[e, i, k] = 0
            for k in range(self.ph_len[e, i]):
                self.ph_cnt[e, i, ti.cast(self.ph_buf[e, i, k], ti.i32)] += 1
        jx0, jx1, jy0, jy1 = self.cone_box(x, y, c, s, self.rcell, self.RG)
        n = 0
        for cy in range(jy0, jy1 + 1):
            for k in range(self.rg_start[e, cy * self.RG + jx0],
                           self.rg_start[e, cy * self.RG + jx1 + 1]):
                j = self.rg_idx[e, k]
                if j != i and self.in_cone(self.rx[e, j] - x, self.ry[e, j] - y, c, s):
                    n += 1
        if n > 0:
            H = self.hr[e]
            h = self.rh_head[e, i]
            for cy in range(jy0, jy1 + 1):
                for k in range(self.rg_start[e, cy * self.RG + jx0],
                               self.rg_start[e, cy * self.RG + jx1 + 1]):
                    j = self.rg_idx[e, k]
                    if j != i and self.in_cone(self.rx[e, j] - x, self.ry[e, j] - y, c, s):
                        r = 0
                        if n > 1:
                            for cy2 in range(jy0, jy1 + 1):
                                for k2 in range(self.rg_start[e, cy2 * self.RG + jx0],
                                                self.rg_start[e, cy2 * self.RG + jx1 + 1]):
                                    j2 = self.rg_idx[e, k2]
                                    if self.rid[e, j2] < self.rid[e, j] and j2 != i and \
                                            self.in_cone(
                                            self.rx[e, j2] - x, self.ry[e, j2] - y, c, s):
                                        r += 1
                        if r >= n - H:
                            self.rh_buf[e, i, (h + r) % H] = ti.cast(self.task[e, j], ti.i8)
            self.rh_head[e, i] = (h + n) % H
            self.rh_len[e, i] = ti.min(H, self.rh_len[e, i] + n)
            for k in range(self.K):
                self.rh_cnt[e, i, k] = 0
            for k in range(self.rh_len[e, i]):
                self.rh_cnt[e, i, ti.cast(self.rh_buf[e, i, k], ti.i32)] += 1
        self.m_cnt[e, 0] += 1
        self.m_cnt[e, 1] += m
        self.m_cnt[e, 2] += n

    @ti.func
    def decide(self, e, i, t, task):
        """After an observation: the transition rule (paper Eq. 1-2) on the updated
        histories. Returns the (possibly new) task."""
        new_task = task
        lp = self.ph_len[e, i]
        lr = self.rh_len[e, i]
        if lp > 0 and lr > 0:
            r_own = ti.cast(self.rh_cnt[e, i, task], ti.f32) / ti.cast(lr, ti.f32)
            p_own = ti.cast(self.ph_cnt[e, i, task], ti.f32) / ti.cast(lp, ti.f32)
            prob = switch_probability(r_own, p_own)
            if rng.uniform(self.seed, self.run_id[e], self.rid[e, i], t,
                           rng.OBSERVE_SWITCH) < prob:
                new_task = (task + 1) % self.K
                wi = t // self.tpw
                if wi < self.W:
                    self.m_switches[e, wi] += 1
        return new_task

    @ti.func
    def in_cone(self, dx, dy, c, s):
        """Is the point (dx, dy) relative to the robot inside the camera cone?"""
        d2 = dx * dx + dy * dy
        res = False
        if d2 <= self.cam_r2:
            f = dx * c + dy * s
            if ti.static(self.cam_half < 0.5 * math.pi):
                res = f > 0.0 and f * f >= self.cam_cos2 * d2
            else:
                res = f >= self.cam_cos * ti.sqrt(d2)
        return res

    @ti.func
    def push_puck(self, e, i, v):
        H = self.hp[e]
        head = self.ph_head[e, i]
        if self.ph_len[e, i] == H:
            self.ph_cnt[e, i, ti.cast(self.ph_buf[e, i, head], ti.i32)] -= 1
        else:
            self.ph_len[e, i] += 1
        self.ph_buf[e, i, head] = ti.cast(v, ti.i8)
        self.ph_cnt[e, i, v] += 1
        head += 1
        if head == H:
            head = 0
        self.ph_head[e, i] = head

    @ti.func
    def push_robot(self, e, i, v):
        H = self.hr[e]
        head = self.rh_head[e, i]
        if self.rh_len[e, i] == H:
            self.rh_cnt[e, i, ti.cast(self.rh_buf[e, i, head], ti.i32)] -= 1
        else:
            self.rh_len[e, i] += 1
        self.rh_buf[e, i, head] = ti.cast(v, ti.i8)
        self.rh_cnt[e, i, v] += 1
        head += 1
        if head == H:
            head = 0
        self.rh_head[e, i] = head

    @ti.func
    def sonar(self, e, i, x, y, c, s, rp: ti.template()):
        """Nearest echo over the sonar ring: (distance from the body surface in m, bearing in
        rad, positive to the left). Each transducer covers an equal share of the ring's span;
        walls and robots echo, pucks do not. Returns (1e9, 0) when nothing is in range."""
        best = _BIG
        bear = 0.0
        rho2 = x * x + y * y
        rho = ti.sqrt(rho2)
        if self.R - rho - self.RR < self.sonar_range:
            # The wall is nearest along the outward direction; along other directions the
            # distance grows with the angle away from it, so the nearest wall point a
            # transducer sees is at the direction of its sector closest to the outward one.
            beta = fastmath.atan2(c * y - s * x, c * x + s * y)
            # nearest direction to beta inside any transducer's sector: beta itself, or a
            # sector edge (whose cosine and sine are compile-time constants)
            gap = _BIG
            ang = 0.0
            ca = 1.0
            sa = 0.0
            for k in ti.static(range(len(self.sonar_lo))):
                lo = self.sonar_lo[k]
                hi = self.sonar_hi[k]
                if beta >= lo and beta <= hi:
                    gap = 0.0
                    ang = beta
                elif beta < lo and lo - beta < gap:
                    gap = lo - beta
                    ang = lo
                    ca = self.sonar_lo_cs[k][0]
                    sa = self.sonar_lo_cs[k][1]
                elif beta > hi and beta - hi < gap:
                    gap = beta - hi
                    ang = hi
                    ca = self.sonar_hi_cs[k][0]
                    sa = self.sonar_hi_cs[k][1]
            dist = 0.0
            if gap == 0.0:  # the outward direction itself: the wall is R - rho away
                dist = self.R - rho - self.RR
            else:
                ux = c * ca - s * sa
                uy = s * ca + c * sa
                pu = x * ux + y * uy
                dist = -pu + ti.sqrt(ti.max(0.0, pu * pu + self.R * self.R - rho2)) - self.RR
            best = dist
            bear = ang
        bj = -1  # the wall counts as index -1: it wins exact ties
        if ti.static(rp):
            gx = self.grid_index(x, self.rcell, self.RG)
            gy = self.grid_index(y, self.rcell, self.RG)
            for cy in range(ti.max(0, gy - 1), ti.min(self.RG - 1, gy + 1) + 1):
                row = cy * self.RG
                for k in range(self.rg_start[e, row + ti.max(0, gx - 1)],
                               self.rg_start[e, row + ti.min(self.RG - 1, gx + 1) + 1]):
                    j = self.rg_idx[e, k]
                    if j != i:
                        best, bear, bj = self.sonar_robot(e, j, x, y, c, s, best, bear, bj)
        else:
            n_nb = self.nb_cnt[e, i]
            if n_nb <= self.NB:
                for k in range(n_nb):
                    best, bear, bj = self.sonar_robot(e, self.nb_list[e, i, k], x, y, c, s,
                                                      best, bear, bj)
            else:  # the neighbour list overflowed: every robot is a candidate
                for j in range(self.N):
                    if j != i and self.alive[e, j] != 0:
                        best, bear, bj = self.sonar_robot(e, j, x, y, c, s, best, bear, bj)
        return best, bear

    @ti.func
    def sonar_robot(self, e, j, x, y, c, s, best, bear, best_j):
        """Update the nearest echo (best, bear, best_j) with robot j's body (ties: lowest
        index, so the candidates' order does not matter)."""
        dx = self.rx[e, j] - x
        dy = self.ry[e, j] - y
        d2 = dx * dx + dy * dy
        nb = best
        nbear = bear
        nj = best_j
        if d2 < (self.sonar_range + 2.0 * self.RR) ** 2:
            d = ti.sqrt(d2)
            bj = fastmath.atan2(c * dy - s * dx, dx * c + dy * s)
            half = ti.asin(ti.min(1.0, self.RR / ti.max(d, 1e-6)))
            seen = False
            for k in ti.static(range(len(self.sonar_lo))):
                if bj + half >= self.sonar_lo[k] and bj - half <= self.sonar_hi[k]:
                    seen = True
            dist = d - 2.0 * self.RR
            me = self.rid[e, j]
            if seen and (dist < best or (dist == best and me < best_j)):
                nb = dist
                nbear = bj
                nj = me
        return nb, nbear, nj

    @ti.func
    def build_neighbours(self, e):
        """Env-parallel neighbour lists: for each robot, the alive robots within ``nb_r`` at
        the start of the tick, in index order (each pair tested once). A list that would
        exceed ``NB`` entries is marked NB + 1 and its users scan every robot instead."""
        for i in range(self.N):
            self.nb_cnt[e, i] = 0
        r2 = self.nb_r * self.nb_r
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
        k = self.nb_cnt[e, i]
        if k < self.NB:
            self.nb_list[e, i, k] = j
            self.nb_cnt[e, i] = k + 1
        else:
            self.nb_cnt[e, i] = self.NB + 1

    @ti.func
    def puck_scan(self, e, i, x, y, c, s, task):
        """The break-beam (lowest-index puck between the jaws) and the nearest puck of the
        desired type in the camera cone (ties: lowest index). The jaws lie within
        ``grip_reach`` of the centre, so the beam looks only at the cells around the robot;
        the servo search only at the desired type's cells under the cone's bounding box.
        Returns (beam puck or -1, found flag, forward and left offsets of the target in m)."""
        beam_p = self.P
        bx0 = self.cell_index(x - self.grip_reach)
        bx1 = self.cell_index(x + self.grip_reach)
        by0 = self.cell_index(y - self.grip_reach)
        by1 = self.cell_index(y + self.grip_reach)
        # the desired type's jaws are checked in the servo loop below (the jaws lie inside
        # the camera cone); here only the other types, if any colour can be grasped
        for tk in ti.static(range(self.K)):
            if ti.static(self.grasp_any) and tk != task:
                for cy in range(by0, by1 + 1):
                    lo, hi = self.puck_row(e, tk, cy, bx0, bx1)
                    for k in range(lo, hi):
                        dx = self.g_x[e, k] - x
                        dy = self.g_y[e, k] - y
                        f = dx * c + dy * s
                        l = c * dy - s * dx
                        if f >= self.grip_near and f <= self.grip_far and \
                                ti.abs(l) <= self.grip_half:
                            beam_p = ti.min(beam_p, self.g_idx[e, k])
        ix0, ix1, iy0, iy1 = self.cone_box(x, y, c, s, self.cell, self.G)
        best = _BIG
        best_p = self.P
        bf = 0.0
        bl = 0.0
        found = 0
        for cy in range(iy0, iy1 + 1):
            # the desired type's pucks of one grid row are contiguous in the sorted arrays
            lo, hi = self.puck_row(e, task, cy, ix0, ix1)
            for k in range(lo, hi):
                dx = self.g_x[e, k] - x
                dy = self.g_y[e, k] - y
                d2 = dx * dx + dy * dy
                if d2 <= self.grip_far2:
                    f = dx * c + dy * s
                    l = c * dy - s * dx
                    if f >= self.grip_near and f <= self.grip_far and \
                            ti.abs(l) <= self.grip_half:
                        beam_p = ti.min(beam_p, self.g_idx[e, k])
                if d2 <= self.cam_r2 and d2 <= best:
                    p = self.g_idx[e, k]
                    if (d2 < best or p < best_p) and self.in_cone(dx, dy, c, s):
                        best = d2
                        best_p = p
                        bf = dx * c + dy * s
                        bl = c * dy - s * dx
                        found = 1
        if beam_p == self.P:
            beam_p = -1
        return beam_p, found, bf, bl

    @ti.func
    def wander(self, e, i, t):
        """Wandering: straight for U(ws_min, ws_max) s, then an arc at +-U(wr_min, wr_max)
        rad/s for U(wt_min, wt_max) s, and so on. The timer runs only while wandering."""
        timer = self.wtimer[e, i] - self.dt
        rate = self.wrate[e, i]
        run = self.run_id[e]
        me = self.rid[e, i]
        if timer <= 0.0:
            if self.wphase[e, i] == 0:
                self.wphase[e, i] = 1
                u = rng.uniform(self.seed, run, me, t, rng.WANDER_DURATION)
                timer += self.wt_min + (self.wt_max - self.wt_min) * u
                mag = self.wr_min + (self.wr_max - self.wr_min) * rng.uniform(
                    self.seed, run, me, t, rng.WANDER_RATE)
                rate = mag
                if rng.uniform(self.seed, run, me, t, rng.WANDER_SIGN) < 0.5:
                    rate = -mag
            else:
                self.wphase[e, i] = 0
                u = rng.uniform(self.seed, run, me, t, rng.WANDER_DURATION)
                timer += self.ws_min + (self.ws_max - self.ws_min) * u
                rate = 0.0
        self.wtimer[e, i] = timer
        self.wrate[e, i] = rate
        return self.cruise, rate

    @ti.func
    def resolve(self, e, i, rp: ti.template()):
        """Phase 2: accept robot i's candidate move unless it would leave the arena or overlap
        another robot's old or candidate position."""
        x = self.cx[e, i]
        y = self.cy[e, i]
        ok = 1
        if x != self.rx[e, i] or y != self.ry[e, i]:
            lim = self.R - self.RR
            if x * x + y * y > lim * lim:
                ok = 0
            else:
                if ti.static(rp):
                    gx = self.grid_index(self.rx[e, i], self.rcell, self.RG)
                    gy = self.grid_index(self.ry[e, i], self.rcell, self.RG)
                    for cy in range(ti.max(0, gy - 1), ti.min(self.RG - 1, gy + 1) + 1):
                        row = cy * self.RG
                        for k in range(self.rg_start[e, row + ti.max(0, gx - 1)],
                                       self.rg_start[e, row + ti.min(self.RG - 1, gx + 1) + 1]):
                            j = self.rg_idx[e, k]
                            if j != i and self.blocks(e, j, x, y):
                                ok = 0
                elif self.nb_cnt[e, i] <= self.NB:
                    for k in range(self.nb_cnt[e, i]):
                        if self.blocks(e, self.nb_list[e, i, k], x, y):
                            ok = 0
                else:
                    for j in range(self.N):
                        if j != i and self.alive[e, j] != 0:
                            if self.blocks(e, j, x, y):
                                ok = 0
        self.accept[e, i] = ok

    @ti.func
    def blocks(self, e, j, x, y):
        """Would a body at (x, y) overlap robot j's old or candidate position?"""
        d2min = (2.0 * self.RR) ** 2
        ax = self.rx[e, j] - x
        ay = self.ry[e, j] - y
        bx = self.cx[e, j] - x
        by = self.cy[e, j] - y
        return ax * ax + ay * ay < d2min or bx * bx + by * by < d2min

    @ti.func
    def commit(self, e, i):
        """Phase 3: the new pose (position only if accepted), task and odometry."""
        if self.accept[e, i] != 0:
            dx = self.cx[e, i] - self.rx[e, i]
            dy = self.cy[e, i] - self.ry[e, i]
            self.odo[e, i] += ti.sqrt(dx * dx + dy * dy)
            self.rx[e, i] = self.cx[e, i]
            self.ry[e, i] = self.cy[e, i]
        self.hc[e, i] = self.chc[e, i]
        self.hs[e, i] = self.chs[e, i]
        self.task[e, i] = self.tnext[e, i]

    # ---- pucks ----

    @ti.func
    def consume(self, e, p, t, rp: ti.template()):
        """A claimed puck is consumed and respawned, same type, at a random free spot."""
        self.acc_collected[e, self.ptype[e, p]] += 1
        self.respawn(e, p, t, rp)
        self.g_dirty[e] = 1

    @ti.func
    def respawn(self, e, p, t, rp: ti.template()):
        """Uniform point on the floor, clear of every robot body and of the pucks not being
        respawned this tick; up to ``respawn_attempts`` tries (counted if all fail)."""
        run = self.run_id[e]
        lim = self.puck_lim
        nx = 0.0
        ny = 0.0
        done = False
        for a in range(self.respawn_attempts):
            if not done:
                u1 = rng.uniform(self.seed, run, p, t, rng.RESPAWN_BASE + 2 * a)
                u2 = rng.uniform(self.seed, run, p, t, rng.RESPAWN_BASE + 2 * a + 1)
                r = lim * ti.sqrt(u1)
                ang = 2.0 * math.pi * u2
                nx = r * ti.cos(ang)
                ny = r * ti.sin(ang)
                free = True
                rr2 = (self.RR + self.PR) ** 2
                pp2 = (2.0 * self.PR) ** 2
                if ti.static(rp):
                    # grids: robots moved at most vmax*dt since theirs was built, far less
                    # than a cell, so the 3 x 3 cells around the spot hold every candidate
                    gx = self.grid_index(nx, self.rcell, self.RG)
                    gy = self.grid_index(ny, self.rcell, self.RG)
                    for cy in range(ti.max(0, gy - 1), ti.min(self.RG - 1, gy + 1) + 1):
                        row = cy * self.RG
                        for k in range(self.rg_start[e, row + ti.max(0, gx - 1)],
                                       self.rg_start[e, row + ti.min(self.RG - 1, gx + 1) + 1]):
                            j = self.rg_idx[e, k]
                            dx = self.rx[e, j] - nx
                            dy = self.ry[e, j] - ny
                            if dx * dx + dy * dy < rr2:
                                free = False
                    hx = self.cell_index(nx)
                    hy = self.cell_index(ny)
                    for tk in ti.static(range(self.K)):
                        for cy in range(ti.max(0, hy - 1), ti.min(self.G - 1, hy + 1) + 1):
                            lo, hi = self.puck_row(e, tk, cy, ti.max(0, hx - 1),
                                                   ti.min(self.G - 1, hx + 1))
                            for k in range(lo, hi):
                                q = self.g_idx[e, k]
                                if q != p and self.pclaim[e, q] == self.N:
                                    dx = self.g_x[e, k] - nx
                                    dy = self.g_y[e, k] - ny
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
                done = free
        if not done:
            self.m_cnt[e, 3] += 1
        self.px[e, p] = nx
        self.py[e, p] = ny

    @ti.func
    def sample(self, e, s):
        """Record robots per task (alive only), pucks per type, alive robots and the pucks
        collected since the previous sample."""
        K = self.K
        for k in range(2 * K):
            self.m_samp[e, s, k] = 0
        n_alive = 0
        for i in range(self.N):
            if self.alive[e, i] != 0:
                n_alive += 1
                self.m_samp[e, s, self.task[e, i]] += 1
        for p in range(self.P):
            tp = self.ptype[e, p]
            if tp >= 0:
                self.m_samp[e, s, K + tp] += 1
        self.m_samp[e, s, 3 * K] = n_alive
        for k in range(K):
            self.m_samp[e, s, 2 * K + k] = self.acc_collected[e, k]
            self.acc_collected[e, k] = 0


@ti.func
def switch_probability(r_own, p_own):
    """Kernel copy of :func:`lmms.rule.switch_probability` (paper Eq. 1-2): leave the task with
    probability (R - P)(1 - P) when the robot history's own-colour share R exceeds the puck
    history's own-colour share P."""
    prob = 0.0
    if r_own > p_own:
        prob = (r_own - p_own) * (1.0 - p_own)
    return prob


# ---------------------------------------------------------------------- placement (NumPy)

def _split(n: int, fractions) -> np.ndarray:
    """Types for n entities: the first round(f_0 n) get type 0, and so on (largest remainder
    rounding so the counts add up to n)."""
    counts = target_counts(n, fractions)
    return np.repeat(np.arange(len(counts), dtype=np.int32), counts)


def _uniform_disc(g: np.random.Generator, n: int, radius: float):
    r = radius * np.sqrt(g.random(n))
    a = g.uniform(0.0, 2.0 * math.pi, n)
    return r * np.cos(a), r * np.sin(a)


def _place_discs(g: np.random.Generator, n: int, radius: float, body_r: float):
    """n non-overlapping discs of radius ``body_r``, uniformly inside a disc of ``radius``."""
    return _rsa(g, n, radius, 2.0 * body_r, np.empty(0), np.empty(0), 0.0)


def _place_free(g: np.random.Generator, n: int, radius: float, ox, oy, clear: float,
                self_clear: float = 0.0):
    """n uniform points in a disc, each at least ``clear`` from every (ox, oy) and
    ``self_clear`` from each other."""
    return _rsa(g, n, radius, self_clear, np.asarray(ox), np.asarray(oy), clear)


def _rsa(g, n, radius, d_self, ox, oy, d_other):
    """Random sequential adsorption in batches: candidates uniform in the disc, kept if at
    least ``d_self`` from every point kept before (and earlier in their batch) and
    ``d_other`` from every (ox, oy). O(n log n) with k-d trees."""
    from scipy.spatial import cKDTree

    other = cKDTree(np.column_stack([ox, oy])) if len(ox) and d_other > 0 else None
    xs = np.empty(0)
    ys = np.empty(0)
    tries = 0
    while len(xs) < n:
        need = n - len(xs)
        batch = max(64, min(2 * need, 200_000))
        tries += batch
        if tries > 200 * n + 10_000:
            raise RuntimeError(f"could not place {n} discs without overlap (arena too full)")
        cx, cy = _uniform_disc(g, batch, radius)
        pts = np.column_stack([cx, cy])
        ok = np.ones(batch, dtype=bool)
        if other is not None:
            ok &= np.isinf(other.query(pts, distance_upper_bound=d_other)[0])
        if d_self > 0 and len(xs):
            kept = cKDTree(np.column_stack([xs, ys]))
            ok &= np.isinf(kept.query(pts, distance_upper_bound=d_self)[0])
        if d_self > 0:
            # within the batch, a candidate loses to any earlier candidate too close to it
            for a, b in sorted(cKDTree(pts).query_pairs(d_self)):
                if ok[a]:
                    ok[b] = False
        idx = np.flatnonzero(ok)[:need]
        xs = np.concatenate([xs, cx[idx]])
        ys = np.concatenate([ys, cy[idx]])
    return xs, ys

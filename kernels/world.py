"""The embodied world: E independent runs of one scenario as one set of Taichi fields.

``World`` is one ``@ti.data_oriented`` class composed of undecorated mixins, one concept per
module (as ARGoS separates sensors, controllers, physics engines, spatial indices and loop
functions); the composition costs nothing at run time:

========================  =====================================================================
module                    what it holds
========================  =====================================================================
``state``                 field allocation, state I/O, the robots' memory order (permutation)
``grids``                 puck and robot grids, tile sort, neighbour lists, cell queries
``sensors``               sonar ring, camera cone, break-beam
``histories``             ring-buffer histories and the Observing behaviour
``controller``            the control step and the transition rule (paper Eq. 1-2)
``behaviours``            Table I arbitration: avoiding, grasping, servoing, wandering
``physics``               candidate pose, collision resolution, commit
``pucks``                 consume and respawn (the task's rules)
``sampling``              in-kernel metrics
``drivers``               the order of a tick, env-parallel and robot-parallel
``perturbations``         robots fail or join, pucks are added or removed (between launches)
``placement``             initial placement (NumPy)
``walls``                 walls and obstacles: collisions, sonar echoes, sight lines, floor
``status``                robot status codes: GONE, ACTIVE, STOPPED
========================  =====================================================================

Randomness comes from :mod:`lmms.kernels.rng` keyed by (seed, run, entity, tick, purpose), so a
run is bit-identical for any thread count and either driver.
"""

import math
import time

import numpy as np
import taichi as ti

from lmms import scenario
from lmms.kernels import placement, runtime
from lmms.kernels.behaviours import (  # noqa: F401  (the behaviour codes, re-exported)
    AVOIDING,
    BEHAVIOURS,
    GRASPING,
    VISUAL_SERVOING,
    WANDERING,
    BehavioursMixin,
)
from lmms.kernels.controller import ControllerMixin, switch_probability  # noqa: F401
from lmms.kernels.drivers import DriversMixin
from lmms.kernels.grids import GridsMixin
from lmms.kernels.histories import HistoriesMixin
from lmms.kernels.params import I32, Param, ParamsMixin
from lmms.kernels.perturbations import PerturbationsMixin
from lmms.kernels.physics import PhysicsMixin
from lmms.kernels.pucks import PucksMixin
from lmms.kernels.sampling import (
    BY_TASK_BASE,
    BY_TASK_STATS,
    INTERVAL_COUNT,
    INTERVAL_SUM,
    INTERVAL_SUM_SQUARES,
    OBSERVATIONS,
    PUCKS_SEEN,
    RESPAWN_FAILURES,
    ROBOTS_SEEN,
    SamplingMixin,
)
from lmms.kernels.sensors import SensorsMixin
from lmms.kernels.snapshot import SnapshotMixin
from lmms.kernels.state import StateMixin
from lmms.kernels.status import ACTIVE, GONE, STOPPED  # noqa: F401  (re-exported)
from lmms.kernels.walls import WallsMixin


@ti.data_oriented
class World(ParamsMixin, StateMixin, GridsMixin, SensorsMixin, HistoriesMixin, ControllerMixin,
            BehavioursMixin, PhysicsMixin, PucksMixin, SamplingMixin, DriversMixin,
            PerturbationsMixin, SnapshotMixin, WallsMixin):
    """E independent environments of one scenario, on the Taichi runtime already initialised.

    ``driver``: "env" (environments in parallel, many ticks per launch: small swarms, many
    runs) or "robot" (neighbours from uniform grids: large swarms); both give identical
    results. The robot driver runs in one of two modes, with identical results:
    ``grid_serial`` False: one tick per launch, every phase parallel over (environment,
    robot) (one large swarm on several threads); True: one loop over the environments, many
    ticks per launch, the robots of each environment serially (several runs, or one thread:
    :meth:`DriversMixin.advance_grid_env`; Taichi runs a loop of fewer than ~1 000 iterations
    on one thread, so a few environments share one). None (default) picks True when there
    are at least as many environments as Taichi threads.
    ``run_ids`` (E,) label each environment's random streams (default 0..E-1);
    ``puck_histories`` / ``robot_histories`` (E,) override the scenario's history lengths per
    environment. ``robot_capacity`` / ``puck_capacity``: slots for robots and pucks (default
    and minimum: the scenario's counts); the slots beyond the scenario's counts start empty
    and are for robots and pucks that perturbations add (:mod:`lmms.kernels.perturbations`).
    ``rule_table``: a tabulated rule's probabilities (:func:`lmms.rule.rule_table` for the
    largest histories), given by a caller whose process has the rule registered (spawned
    workers do not have a script's :func:`lmms.rule.register_rule`); default: looked up.
    Call :meth:`reset` before :meth:`advance`, and :meth:`close` when done (frees the fields'
    SNode tree; a process has a limited number of them).

    What compiles is code, not numbers: every number the kernels read is a run-time
    parameter (:mod:`lmms.kernels.params`) and every field is sized by a size class
    (:mod:`lmms.kernels.shapes`), so a new seed, time step, speed, radius, duration, history
    length or nearby swarm size runs on the kernels already compiled. ``exact_shapes``: size
    the fields by the exact counts instead (tests compare the two: results are identical).
    ``specialize``: compile this world's numbers and exact sizes into its kernels (a compile
    per scenario, as before kernels were shared, for faster stepping: what the runner picks
    for long runs, :data:`lmms.runner.SPECIALIZE_MIN_ROBOT_TICKS`); identical results.
    """

    seed = Param(I32, doc="the run seed's 32 bits as a signed integer (the hash takes u32)")

    def __new__(cls, sc, n_envs: int, *, seed: int | None = None, run_ids=None,
                puck_histories=None, robot_histories=None, driver: str = "env",
                robot_capacity: int | None = None, puck_capacity: int | None = None,
                rule_table=None, grid_serial: bool | None = None,
                exact_shapes: bool = False, specialize: bool = False):
        # Configure a new object (plain Python), then either hand over a closed world of the
        # same engine (same code and capacities: :func:`engine_key`) from this process's
        # pool, whose fields and compiled kernels are reused, or allocate fields anew.
        self = cls._configured(sc, n_envs, seed=seed, run_ids=run_ids,
                               puck_histories=puck_histories, robot_histories=robot_histories,
                               driver=driver, robot_capacity=robot_capacity,
                               puck_capacity=puck_capacity, rule_table=rule_table,
                               grid_serial=grid_serial, exact_shapes=exact_shapes,
                               specialize=specialize)
        key = self._key
        old = runtime.pool_take(key)
        if old is not None:
            old._adopt(self)
            return old
        runtime.before_new_engine()
        self._allocate()
        runtime.mark_used()
        runtime.track(self)
        return self

    def __init__(self, *args, **kwargs):
        """Everything is done in :meth:`__new__` (it may return a pooled world)."""

    @classmethod
    def side_by_side(cls, *specs: dict) -> list["World"]:
        """Several worlds open at once, one per spec (the keyword arguments of ``World``,
        ``sc`` and ``n_envs`` included), returned in the order given: e.g. the two drivers on
        one scenario, stepped in turn and compared. They are built robot-driver worlds first
        (in the order given), then the others: the robot driver's kernels take ~4 times as
        long to compile as the env driver's, and the first world of a program is the one
        whose ids, and kernels, are those of a world built on its own.

        Why not just ``World(...)`` twice: a world's kernels are keyed in Taichi's offline
        cache by their fields' ids, which a program hands out in creation order. The first
        world of a fresh program gets the ids of any process's first world, so its kernels
        are found in the cache; a world built while another is open gets ids that depend on
        everything the program allocated before it, and compiles its kernels anew (tens of
        seconds). So when these engines are not all in this process's pool and no world is
        open, the pool is emptied first: the next world starts a fresh program, and the
        worlds after it get the same ids every time the same engines are built side by side
        in this order, in any process — their kernels, too, are compiled once. When every
        engine is pooled, the pooled worlds are taken (no compile, no load)."""
        cfgs = [cls._configured(**spec) for spec in specs]
        need: dict = {}
        for c in cfgs:
            need[c._key] = need.get(c._key, 0) + 1
        pooled = all(k is not None and runtime.pooled_count(k) >= n for k, n in need.items())
        if not pooled and runtime.live_worlds() == 0:
            runtime.clear_pool()
        order = sorted(range(len(specs)), key=lambda k: cfgs[k].driver != "robot")
        built = {k: cls(**specs[k]) for k in order}
        return [built[k] for k in range(len(specs))]

    @classmethod
    def _configured(cls, sc, n_envs: int, *, seed: int | None = None, run_ids=None,
                    puck_histories=None, robot_histories=None, driver: str = "env",
                    robot_capacity: int | None = None, puck_capacity: int | None = None,
                    rule_table=None, grid_serial: bool | None = None,
                    exact_shapes: bool = False, specialize: bool = False) -> "World":
        """A world configured (its numbers, switches, shape plan and engine key) but with no
        fields: what ``World(...)`` with these arguments would build."""
        self = super().__new__(cls)
        self._configure(sc, n_envs, seed, run_ids, puck_histories, robot_histories, driver,
                        robot_capacity, puck_capacity, rule_table, grid_serial, exact_shapes,
                        specialize)
        return self

    def _configure(self, sc, n_envs, seed, run_ids, puck_histories, robot_histories, driver,
                   robot_capacity, puck_capacity, rule_table, grid_serial, exact_shapes,
                   specialize=False) -> None:
        """Every host-side number and switch of the world, and its shape plan (no fields)."""
        if driver not in ("env", "robot"):
            raise ValueError(f"driver must be 'env' or 'robot', got {driver!r}")
        self.driver = driver
        self._grid_serial = grid_serial
        self._specialize = bool(specialize)
        self._exact_shapes = bool(exact_shapes) or self._specialize
        self.sc = sc
        self._rule_given = rule_table
        self._size(sc, n_envs, seed, run_ids, puck_histories, robot_histories)
        self.N = max(self.n_robots0, int(robot_capacity or 0))
        # with puck sources, each source's slots hold its largest count over the schedule
        self.P = max(self.n_pucks0, int(puck_capacity or 0),
                     scenario.puck_capacity(sc) if sc.pucks.sources else 0)
        # run-time numbers (SI units, radians), each concept's own; the order matters only
        # where one derives from another (grids need the sensor and motion reach)
        self._configure_physics(sc)
        self._configure_sensors(sc)
        self._configure_histories()
        self._configure_controller(sc)
        self._configure_behaviours(sc)
        self._configure_pucks(sc)
        self._configure_walls(sc)
        self._configure_grids(sc)
        self._configure_sampling(sc)
        self._plan_shapes()
        self._prepare_rule()
        # a specialised world's kernels hold its numbers: it has no engine to share
        self._key = None if self._specialize else self._engine_key()

    #: attributes of a configured world that are host data, not code: they never select a
    #: compiled variant (everything else that is not a run-time parameter does: the engine key)
    HOST_ONLY = frozenset({
        "sc", "driver", "_grid_serial", "_rule_given", "host_seed", "run_ids", "hp_np",
        "hr_np", "n_robots0", "n_pucks0", "_prm_host", "plan", "cell", "rcell", "nb_r",
        "free_r", "wt_max", "wr_max", "cam_half", "odo_noise", "_rule_np", "_rule_ri",
        "_rule_pi", "rule_name", "reorder_every", "_ticks_since_sort", "n_ticks_total",
        "_dims", "_geom"})

    def engine_key(self) -> tuple | None:
        """What selects this world's compiled kernels and field shapes (taken when it was
        configured: :meth:`_engine_key`); None for a specialised world, which shares none."""
        return self._key

    def _engine_key(self) -> tuple:
        """What selects this world's compiled kernels and field shapes: its class, driver,
        code switches (sensing options, rule form, K, ...), capacities and parameter layout.
        Two worlds with the same key run on the same kernels (:mod:`lmms.kernels.runtime`'s
        pool); every attribute not listed in :data:`HOST_ONLY` and not a run-time parameter
        is part of it, so a new switch can never be missed (at worst it splits the pool)."""
        items = []
        for k, v in sorted(self.__dict__.items()):
            if k in self.HOST_ONLY:
                continue
            if isinstance(v, (list, np.ndarray)):
                v = ("seq", len(v))
            items.append((k, v))
        dims = tuple(sorted((k, v[0]) for k, v in self._dims.items()))
        vectors = tuple((n, len(v)) for n, v in sorted(self._prm_host.items())
                        if isinstance(v, list))
        return (type(self).__qualname__, self.driver, dims, vectors, tuple(items))

    def _adopt(self, cfg: "World") -> None:
        """Take over ``cfg``'s configuration (a world configured like this one's engine but
        not allocated): this world's fields and compiled kernels now serve it."""
        # every configured attribute is cfg's (the same configuration code set the same names);
        # what only allocation set (fields, the tree, the layout) stays this world's
        self.__dict__.update(cfg.__dict__)
        # the logical shapes follow the new sizes (same capacities: the engine key)
        self._logical = {i: self._resolve(dims)[1] for i, dims in self._fdims.items()}
        self._closed = False
        self._ticks_since_sort = 0
        self._reset_fields()
        self._upload_params()
        self._fill_rule()
        self._fill_walls()
        runtime.track(self)

    def _size(self, sc, n_envs, seed, run_ids, puck_histories, robot_histories) -> None:
        """Initial counts, the seed, run ids and the per-environment history lengths."""
        E = self.E = int(n_envs)
        self.n_robots0 = int(sc.robots.count)
        self.n_pucks0 = int(sc.pucks.count)
        self.K = int(len(sc.tasks.names))
        #: the run seed as an unsigned 32-bit word, for the host-side NumPy streams
        self.host_seed = int(sc.run.seed if seed is None else seed) & 0xFFFFFFFF
        # the kernels take the seed as a compile-time literal, which Taichi types as i32
        # before casting it to the u32 the hash wants: pass the same 32 bits as a signed
        # value, so seeds from 2**31 up compile (and hash exactly as the NumPy twins do)
        self.seed = self.host_seed - (1 << 32) if self.host_seed >= 1 << 31 else self.host_seed
        self.run_ids = np.arange(E, dtype=np.int32) if run_ids is None else np.asarray(
            run_ids, dtype=np.int32)
        hp = np.full(E, sc.controller.puck_history) if puck_histories is None else np.asarray(
            puck_histories)
        hr = np.full(E, sc.controller.robot_history) if robot_histories is None else np.asarray(
            robot_histories)
        self.hp_np = hp.astype(np.int32)
        self.hr_np = hr.astype(np.int32)
        self.HPmax = int(self.hp_np.max())
        self.HRmax = int(self.hr_np.max())

    # ------------------------------------------------------------------ life cycle

    def nbytes(self) -> int:
        """Bytes of Taichi field memory this world holds (all environments)."""
        return self._nbytes

    def close(self) -> None:
        """Done with this world: its fields and compiled kernels go back to this process's
        pool, for the next world of the same engine (:meth:`engine_key`), or are freed when
        the pool has no room (:mod:`lmms.kernels.runtime`)."""
        if not self._closed:
            self._closed = True
            runtime.untrack(self)
            self._pooled_at = time.monotonic()
            runtime.pool_put(self)

    def destroy(self) -> None:
        """Free this world's Taichi fields (its SNode tree) now."""
        self._closed = True
        runtime.untrack(self)
        if self._tree is not None:
            self._tree.destroy()
            self._tree = None

    def reset(self, env_index=None) -> None:
        """Random initial layout for environments ``env_index`` (None: all).

        Robots: the scenario's count, uniform, non-overlapping, inside the wall, uniform
        heading; round(f_k * N) of them, at random, forage task k. Pucks: the scenario's count,
        uniform on free floor, round(f_k * P) of type k at random. Slots beyond the counts are
        empty (robots GONE, pucks of type -1). Histories empty, odometry 0, metrics cleared.
        Drawn with NumPy generators keyed by (seed, run id), so a reset is reproducible.
        """
        envs = np.arange(self.E) if env_index is None else np.atleast_1d(env_index)
        st = self.state()
        n, p = self.n_robots0, self.n_pucks0
        for e in envs:
            run = int(self.run_ids[e])
            g = placement.placement_rng(self.host_seed, run, placement.ROBOTS)
            x, y = placement.place_discs(g, n, self.R - self.RR, self.RR, self.robot_region())
            st["rx"][e], st["ry"][e] = 0.0, 0.0
            st["rx"][e, :n], st["ry"][e, :n] = x, y
            th = g.uniform(-math.pi, math.pi, n)
            st["hc"][e], st["hs"][e] = 1.0, 0.0
            st["hc"][e, :n], st["hs"][e, :n] = np.cos(th), np.sin(th)
            st["task"][e] = 0
            st["task"][e, :n] = g.permutation(
                placement.split_types(n, self.sc.robots.initial_fractions))
            st["alive"][e] = GONE
            st["alive"][e, :n] = ACTIVE
            st["wtimer"][e] = 0.0
            st["wtimer"][e, :n] = g.uniform(self.ws_min, self.ws_max, n)
            gp = placement.placement_rng(self.host_seed, run, placement.PUCKS)
            st["px"][e], st["py"][e] = 0.0, 0.0
            st["ptype"][e] = -1
            if self.sc.pucks.sources:
                self._place_sources(gp, st, e, x, y)
            else:
                qx, qy = placement.place_free(gp, p, self.puck_lim, x, y, self.RR + self.PR,
                                              2.0 * self.PR, region=self.puck_region())
                st["px"][e, :p], st["py"][e, :p] = qx, qy
                st["ptype"][e, :p] = gp.permutation(
                    placement.split_types(p, self.sc.tasks.initial_puck_fractions))
            for k in ("odo", "wphase", "wrate", "avoid_dir", "beh", "accept"):
                st[k][e] = 0
            st["last_obs"][e] = -1
            st["tick"][e] = 0
        st.pop("heading")
        self.load_state(st)
        self.clear(envs)

    def _place_sources(self, gp, st, e, x, y) -> None:
        """Environment ``e``'s pucks with puck sources: each source's in its slots, on its
        region's free floor, clear of the robots at (x, y) and of the pucks placed before,
        its types from its own shares (in source order, from the one generator ``gp``)."""
        for k, (src, (lo, _)) in enumerate(zip(self.sc.pucks.sources,
                                               scenario.source_slots(self.sc), strict=True)):
            hi = lo + int(src.count)  # the rest of its slots: for pucks events to fill
            placed = st["ptype"][e, :lo] >= 0
            px, py = st["px"][e, :lo][placed], st["py"][e, :lo][placed]
            qx, qy = placement.place_free(
                gp, hi - lo, self.puck_lim, x, y, self.RR + self.PR, 2.0 * self.PR,
                more=((px, py, 2.0 * self.PR),), region=self.source_placement(k))
            st["px"][e, lo:hi], st["py"][e, lo:hi] = qx, qy
            st["ptype"][e, lo:hi] = gp.permutation(placement.split_types(
                hi - lo, src.fractions or self.sc.tasks.initial_puck_fractions))

    def clear(self, env_index=None) -> None:
        """Empty the histories, zero odometry-free metrics and record sample 0 (the current
        state) for environments ``env_index`` (None: all). Used after hand-placing a world."""
        mask = np.zeros(self.E, dtype=np.int32)
        mask[np.arange(self.E) if env_index is None else np.atleast_1d(env_index)] = 1
        self.store(self.run_id, self.run_ids)
        self.store(self.hp, self.hp_np)
        self.store(self.hr, self.hr_np)
        self._clear_kernel(mask)

    def metrics(self, sightings: bool = False) -> dict:
        """In-kernel metrics as NumPy arrays: ``robots``, ``pucks``, ``collected`` (E, S, K),
        ``alive`` (E, S), ``switches`` (E, W), totals ``obs``, ``pseen``, ``rseen``,
        ``respawn_fail`` (E,), with puck sources ``regions`` (E, S, K, sources + 1): the
        ACTIVE robots on each task whose centre lies in each source's region (the first
        source holding it, in the scenario's order; the last bucket: in none), and
        ``interval_ticks`` (E, 3): count, sum and sum of squares of the intervals between
        consecutive observations of a robot, in ticks; with
        ``sightings``, also ``by_task`` (E, K, BY_TASK_STATS): the totals by observer task
        (``Result.sightings``). See :mod:`lmms.result` for their meaning."""
        K = self.K
        samp = self.logical(self.m_samp)
        totals = self.logical(self.m_totals)
        intervals = self.logical(self.m_intervals)
        out = {
            "robots": samp[..., :K], "pucks": samp[..., self.SLOT_PUCKS:self.SLOT_COLLECTED],
            "collected": samp[..., self.SLOT_COLLECTED:self.SLOT_ALIVE],
            "alive": samp[..., self.SLOT_ALIVE],
            "switches": self.logical(self.m_switches),
            "obs": totals[:, OBSERVATIONS], "pseen": totals[:, PUCKS_SEEN],
            "rseen": totals[:, ROBOTS_SEEN], "respawn_fail": totals[:, RESPAWN_FAILURES],
            "interval_ticks": intervals[:, [INTERVAL_COUNT, INTERVAL_SUM,
                                            INTERVAL_SUM_SQUARES]],
        }
        if self.walls_on and self.sc.pucks.sources:
            # (E, S, K, sources + 1): robots on each task in each source's region, then in none
            B = len(self.sc.pucks.sources) + 1
            reg = self.logical(self.m_reg)[..., :B * K]
            out["regions"] = reg.reshape(reg.shape[0], reg.shape[1], B, K).transpose(0, 1, 3, 2)
        if sightings:  # asked for by the runner only: the digest of the keys above is pinned
            out["by_task"] = totals[:, BY_TASK_BASE:BY_TASK_BASE + K * BY_TASK_STATS].reshape(
                -1, K, BY_TASK_STATS)
        return out

    @property
    def grid_serial(self) -> bool:
        """Does the robot driver run in its grid-serial mode (class docstring)?"""
        if self._grid_serial is not None:
            return bool(self._grid_serial)
        cur = runtime.current()
        threads = cur[1] if cur is not None and cur[0] == "cpu" else 1 << 30
        return self.E >= threads

    def compile(self) -> None:
        """Compile this world's stepping kernels now (a few seconds the first time; Taichi
        caches them on disk), so that timing :meth:`advance` measures stepping only."""
        if self.driver == "env":
            self.advance_env(0)
            return
        self._perm_spatial()
        self._permute()
        self._count_robots()
        if self.grid_serial:
            self.advance_grid_env(0)
        else:
            self.tick_robot(0, 0)

    def advance(self, n_ticks: int) -> None:
        """Advance every environment by ``n_ticks`` ticks with this world's driver."""
        if n_ticks <= 0:
            return
        if self.driver == "env":
            self.advance_env(int(n_ticks))
        else:
            if self.logical(self.g_dirty).any():
                self._rebuild_dirty_robot()
            # the robots may have moved, come or gone since the last tick's grid counts
            self._count_robots()
            if self.grid_serial:
                # many ticks per launch, up to each spatial re-sort
                done = 0
                while done < n_ticks:
                    if self._ticks_since_sort % self.reorder_every == 0:
                        self._sort_spatially()
                    m = min(int(n_ticks) - done,
                            self.reorder_every - self._ticks_since_sort % self.reorder_every)
                    self.advance_grid_env(m)
                    self._ticks_since_sort += m
                    done += m
                return
            due = self.samples_due(self.logical(self.tick), int(n_ticks))
            for k in range(int(n_ticks)):
                if self._ticks_since_sort % self.reorder_every == 0:
                    self._sort_spatially()
                self._ticks_since_sort += 1
                self.tick_robot(1, int(due[k]))

"""Compile once, run any scenario: numbers are run-time data, shapes come from size classes.

- a second process with a new seed, time step, speed, camera range, duration, history length
  and a nearby swarm size adds no entry to Taichi's offline cache (both drivers);
- a world whose fields are padded to size classes gives bit-identical results to one sized by
  the exact counts (both drivers, with spare robot and puck slots and a tabulated rule);
- a closed world's engine is reused in-process by the next world of the same engine, which
  then gives exactly the results of a new world;
- a kernel that folds two float parameters at trace time is refused (the bit-identity rule of
  :mod:`lmms.kernels.params`);
- the size-class ladder puts nearby sizes together.
"""

import textwrap

import numpy as np
import pytest

from lmms.scenario import ObstacleConfig, Scenario

DRIVERS = ("env", "robot")


def _scenario(i: int) -> Scenario:
    """Scenario 0 (the paper's swarm, H = 30, 100 s) and scenario 1, which differs in every
    kind of number and in its sizes, within the same size classes."""
    sc = Scenario.paper(history=30)
    sc.schedule.events = []
    sc.run.duration = 100.0
    if i == 1:
        sc.run.duration = 130.0
        sc.robots.count, sc.pucks.count = 23, 57
        sc.controller.puck_history = sc.controller.robot_history = 40
        sc.run.dt = 0.05
        sc.robots.cruise_speed = 0.25
        sc.sensors.camera_range = 4.0
        sc.controller.servo_gain = 2.5
        sc.arena.area = 330.0
    return sc


def _outputs(w, ticks: int) -> dict:
    w.reset()
    w.advance(ticks // 3)
    w.advance(ticks - ticks // 3)
    out = {f"state_{k}": v for k, v in w.state().items()}
    out.update({f"hist_{k}": v for k, v in w.histories().items()})
    out.update({f"metric_{k}": v for k, v in w.metrics(sightings=True).items()})
    return out


def _assert_same(a: dict, b: dict, what: str) -> None:
    assert a.keys() == b.keys(), what
    for k in a:
        assert a[k].shape == b[k].shape and np.array_equal(a[k], b[k]), (what, k)


# ------------------------------------------------------------------ no new cache entry

_CHILD = textwrap.dedent("""
    import os, sys
    os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
    from lmms.kernels import runtime
    from lmms.kernels.world import World
    sys.path.insert(0, sys.argv[2])
    from test_compile_once import _outputs, _scenario

    runtime.ensure_init("cpu", 2)
    sc = _scenario(int(sys.argv[1]))
    for driver in ("env", "robot"):
        w = World(sc, 2, seed=11 + int(sys.argv[1]), driver=driver, grid_serial=True)
        _outputs(w, 200)
        w.close()
""")


def _cache_entries(path) -> int:
    return sum(1 for _ in path.rglob("*.tic"))


def _copy_cache(src, dst) -> None:
    """A private copy of the offline cache at ``src``: its kernel files hard-linked (Taichi
    writes each once, under its key's name, and never rewrites it), its index copied (which
    a program rewrites when it ends)."""
    import os
    import shutil

    dst.mkdir()
    for f in (src.iterdir() if src.is_dir() else ()):
        if f.suffix == ".tic":
            os.link(f, dst / f.name)
        elif f.is_file():
            shutil.copy2(f, dst / f.name)


def test_new_numbers_and_nearby_sizes_compile_nothing(tmp_path, run_children, monkeypatch,
                                                       ti_runtime):
    """Process 1 runs scenario 0 with both drivers in a private copy of this run's offline
    cache (it loads what the suite compiled so far and stores what it lacks); process 2 runs
    scenario 1 (new seed, dt, cruise speed, camera range, servo gain, arena area, duration,
    history length, robot and puck counts): it adds no cache entry. (From an empty cache
    the test is the same, only slower: process 1 compiles both drivers' kernels.)"""
    import pathlib

    import taichi as ti

    cache = tmp_path / "cache"
    _copy_cache(pathlib.Path(ti.lang.impl.current_cfg().offline_cache_file_path), cache)
    monkeypatch.setenv("TI_OFFLINE_CACHE_FILE_PATH", str(cache))
    here = str(pathlib.Path(__file__).parent)
    run_children(_CHILD, {0: [0, here]})
    first = _cache_entries(cache)
    assert first > 10  # the kernels of both drivers were stored
    run_children(_CHILD, {1: [1, here]})
    assert _cache_entries(cache) == first


# ------------------------------------------------------------------ padded == exact

@pytest.mark.parametrize("driver", DRIVERS)
def test_padded_world_equals_exact_world(ti_runtime, driver):
    """Scenario 1 (23 robots in 64 slots, 57 pucks in 64, H = 40 in 64-entry buffers, 3
    environments in 4, 14 samples in 16), with spare slots for added robots and pucks, gives
    the same state, histories and metrics as the world sized by its exact counts."""
    from lmms.kernels.world import World

    sc = _scenario(1)
    ticks = 400
    outs = {}
    for exact in (True, False):
        w = World(sc, 3, seed=5, driver=driver, robot_capacity=30, puck_capacity=70,
                  exact_shapes=exact)
        assert w.plan.padded != exact
        outs[exact] = _outputs(w, ticks)
        w.close()
    _assert_same(outs[True], outs[False], f"{driver}: exact vs padded")
    assert outs[True]["metric_obs"].sum() > 50  # the robots observed, so it is a real run


def test_padded_tabulated_rule_equals_exact(ti_runtime):
    """A tabulated rule (its table and index grids stored flat in size-classed fields, with
    run-time strides) gives the same results padded and exact."""
    from lmms import rule as rules
    from lmms.kernels.world import World

    name = "test-compile-once-half"
    rules.register_rule(name, lambda r, p: 0.5 * rules.switch_probability(r, p))
    sc = _scenario(0)
    sc.controller.rule = name
    outs = {}
    for exact in (True, False):
        w = World(sc, 2, seed=3, exact_shapes=exact)
        outs[exact] = _outputs(w, 600)
        w.close()
    _assert_same(outs[True], outs[False], "tabulated rule: exact vs padded")
    assert outs[True]["metric_switches"].sum() > 0


# ------------------------------------------------------------------ the engine pool

@pytest.mark.parametrize("driver", DRIVERS)
def test_closed_world_is_reused_and_starts_clean(ti_runtime, driver):
    """Scenario 0's closed world serves scenario 1 (same engine): the same object, no new
    fields, and scenario 1's results are those of a world of its own exact shape."""
    from lmms.kernels import runtime
    from lmms.kernels.world import World

    a = World(_scenario(0), 2, seed=1, driver=driver)
    key = a.engine_key()
    _outputs(a, 300)
    a.close()
    # scenario 1 with spare slots: the shape of test_padded_world_equals_exact_world, whose
    # exact world (c below) is then the same engine, compiled once for both tests
    shape = dict(robot_capacity=30, puck_capacity=70)
    b = World(_scenario(1), 3, seed=2, driver=driver, **shape)
    assert b is a and b.engine_key() == key
    assert runtime.live_worlds() >= 1  # b is alive again, out of the pool
    # before its reset it holds what a new world holds: nothing of a's run is left (rg_on is
    # 1 in every world; snapshot() itself writes perm, putting robots in id order)
    stale = [k for k, v in b.snapshot().items() if k not in ("rg_on", "perm") and np.any(v)]
    assert not stale, stale
    got = _outputs(b, 300)
    b.close()
    c = World(_scenario(1), 3, seed=2, driver=driver, exact_shapes=True, **shape)
    assert c is not a
    want = _outputs(c, 300)
    c.close()
    _assert_same(want, got, f"{driver}: pooled vs new world")


def test_side_by_side_takes_pooled_worlds_or_starts_from_an_empty_pool(ti_runtime):
    """``World.side_by_side``: a pair whose engines are both pooled is taken from the pool
    (the same objects, nothing dropped); a pair with an engine that is not pooled, while no
    world is open, starts from an empty pool (the worlds are new objects, built in order in
    a fresh program, so the second one's field ids repeat)."""
    from lmms.kernels import runtime
    from lmms.kernels.world import World

    specs = [dict(sc=_scenario(0), n_envs=2, seed=1, driver=d) for d in DRIVERS]
    first = World.side_by_side(*specs)
    for w in first:
        w.close()
    assert runtime.pooled_worlds() >= 2 and runtime.live_worlds() == 0
    again = World.side_by_side(*(dict(s, sc=_scenario(1), seed=2) for s in specs))
    assert [id(w) for w in again] == [id(w) for w in first]
    for w in again:
        w.close()
    # an engine of its own, never pooled (test_padded_world_equals_exact_world's exact one)
    other = dict(specs[1], sc=_scenario(1), n_envs=3, robot_capacity=30, puck_capacity=70,
                 exact_shapes=True)
    mixed = World.side_by_side(specs[0], other)
    try:
        assert all(w is not v for w in mixed for v in first)
        assert runtime.pooled_worlds() == 0  # the pool was emptied before the first build
        assert mixed[0].engine_key() == first[0].engine_key()
    finally:
        for w in mixed:
            w.close()


def test_engine_key_ignores_numbers_and_sizes_not_switches():
    """The engine key (what selects compiled code) is the same for scenarios 0 and 1 and for
    every sensing option that is a run-time switch, and changes with a compiled-in code
    switch (the cone's form, the arena's kind, the number of tasks) or another size
    class."""
    from lmms.kernels.world import World

    def key(sc, **kw):
        return World._configured(sc, kw.pop("envs", 2), driver=kw.pop("driver", "env"),
                                 **kw).engine_key()

    assert key(_scenario(0)) == key(_scenario(1))
    for driver in DRIVERS:
        noisy = _scenario(0)
        noisy.sensors.camera_occlusion = "full"
        noisy.sensors.camera_pucks_occlude = True
        noisy.sensors.camera_detect_probability = 0.5
        noisy.sensors.camera_far_detect_probability = 0.5
        noisy.sensors.camera_falloff = "apparent_size"
        noisy.sensors.camera_misclassify_probability = 0.1
        noisy.sensors.odometry_noise = 0.1
        noisy.controller.grasp_any_type = False
        assert key(noisy, driver=driver) == key(_scenario(0), driver=driver)
        w = World._configured(noisy, 2, driver=driver)
        assert (w.cam_occlusion, w.cam_pucks_occlude, w.cam_random, w.cam_falloff_on,
                w.cam_misclass_on, w.odo_noisy, w.grasp_any) == (2, 1, 1, 1, 1, 1, 0)
    wide = _scenario(0)
    wide.sensors.camera_fov_deg = 200.0
    assert key(wide) != key(_scenario(0))
    pillar = _scenario(0)
    pillar.arena.obstacles = [ObstacleConfig(kind="disc", x=1.0, y=1.0, radius=0.5)]
    assert key(pillar) != key(_scenario(0))
    three = _scenario(0)
    three.tasks.names = ["red", "green", "blue"]
    three.tasks.initial_puck_fractions = [0.4, 0.3, 0.3]
    three.robots.initial_fractions = [0.4, 0.3, 0.3]
    assert key(three) != key(_scenario(0))
    big = _scenario(0)
    big.robots.count = 70  # the next size class (64 -> 256)
    assert key(big) != key(_scenario(0))
    # 16 environment slots for up to 16 runs of a small swarm, then 64
    assert key(_scenario(0), envs=16) == key(_scenario(0))
    assert key(_scenario(0), envs=17) != key(_scenario(0))


# ------------------------------------------------------------------ the fold guard

def test_folding_two_float_parameters_in_a_kernel_is_refused(ti_runtime):
    """``R * R`` of two float parameters would be rounded in float32 in the kernel where the
    literal it replaces was folded in double: tracing it raises ParamFoldError; a parameter
    times a run-time value compiles and reads the host's value."""
    import taichi as ti

    from lmms.kernels import params

    @ti.data_oriented
    class Probe(params.ParamsMixin):
        R = params.Param(doc="m")
        n = params.Param(params.I32)

        def __init__(self):
            self.R = 0.1
            self.n = 3
            self._nbytes = 0
            fb = self._fb = ti.FieldsBuilder()
            self._alloc_params()
            self.out = ti.field(ti.f32)
            fb.dense(ti.i, 4).place(self.out)
            self._tree = fb.finalize()
            self._finish_params()

        def _field(self, dtype, dims, counted=True):
            x = ti.field(dtype)
            self._fb.dense(ti.i, dims).place(x)
            return x

        @ti.kernel
        def good(self, x: ti.f32):
            for i in range(self.n):
                self.out[i] = x * self.R

        @ti.kernel
        def bad(self):
            self.out[0] = self.R * self.R

    p = Probe()
    p.good(2.0)
    assert p.out.to_numpy()[:3].tolist() == [np.float32(2.0) * np.float32(0.1)] * 3
    assert p.out.to_numpy()[3] == 0.0  # the loop ran over n = 3, a run-time bound
    p.R = 0.5  # a new value is uploaded and read by the same compiled kernel
    p.good(2.0)
    assert p.out.to_numpy()[0] == 1.0
    with pytest.raises(Exception, match="ParamFoldError|compute the combination on the host"):
        p.bad()
    p._tree.destroy()


# ------------------------------------------------------------------ the ladder

def test_size_classes_put_nearby_sizes_together():
    from lmms.kernels.shapes import history_class, size_class

    assert size_class(20) == size_class(23) == 64
    assert size_class(50) == size_class(57) == 64
    assert size_class(2000) == size_class(2300) == 4096
    assert size_class(10**6) == 2**20  # above 65 536 the ladder doubles
    assert size_class(1, 1) == 1 and size_class(2, 1) == size_class(3, 1) == 4
    assert history_class(30) == history_class(40) == history_class(50) == 64
    assert history_class(10) == 16 and history_class(100) == 128
    for n in (1, 5, 17, 63, 64, 65, 1000, 65537, 10**6 + 1):
        assert size_class(n) >= n and history_class(n) >= n


def test_small_worlds_of_one_code_path_share_one_shape():
    """The ladder's floors (:mod:`lmms.kernels.shapes`): 1 to 16 runs of 3 to 60 robots with
    5 to 250 pucks, histories up to 64, runs up to 2 500 s and arenas of 30 to 1 000 m^2 get
    the same capacities (one engine); a large swarm's single run keeps one environment and
    16-entry histories."""
    from lmms.kernels.shapes import world_plan

    def cap(runs, robots, pucks, h, duration, area=315.0):
        sc = Scenario.paper(history=h)
        sc.robots.count, sc.pucks.count, sc.run.duration = robots, pucks, duration
        sc.arena.area = area
        return world_plan(sc, runs, h, h).cap

    small = {cap(*a) for a in ((1, 20, 50, 10, 300.0), (4, 60, 250, 64, 2500.0),
                               (2, 3, 5, 2, 10.0), (3, 23, 57, 40, 130.0),
                               (16, 30, 80, 30, 300.0, 30.0), (5, 20, 50, 30, 300.0, 1000.0))}
    assert len(small) == 1
    (c,) = small
    assert (c.E, c.N, c.P, c.HP, c.S, c.W, c.G, c.RG) == (16, 64, 256, 64, 256, 64, 32, 32)
    big = cap(1, 2000, 5000, 10, 20.0)
    assert (big.E, big.N, big.HP) == (1, 4096, 16)


# ------------------------------------------------------------------ field I/O

def test_field_io_kernels_equal_taichis_own_for_every_field(ti_runtime):
    """:meth:`World.store` / :meth:`World.logical` go through a few shared I/O kernels (one
    per group of fields of a dtype, the field picked at run time) instead of a kernel per
    field. For a field of every dtype and dimension (f32, i32, i8, i64; 1-, 2- and 3-D) and
    the first and last of every group, what they write is what Taichi's own ``to_numpy``
    reads and what Taichi's ``from_numpy`` wrote is what they read (Taichi's copies compile a
    kernel per field, so not for all); every field round-trips, spare slots included, and
    writing one field leaves the others as they were."""
    from lmms.kernels.world import World

    w = World(_scenario(0), 3, seed=1, driver="robot")
    rng = np.random.default_rng(5)
    fields = list(w._io_order)
    assert len(w._io_groups) <= 8 < len(fields)
    kinds = {(str(f.dtype), len(f.shape)) for f in fields}
    assert {d for d, _ in kinds} >= {"f32", "i32", "i8", "i64"}
    assert {n for _, n in kinds} == {1, 2, 3}
    probe, seen = set(), set()
    for f in fields:
        if (str(f.dtype), len(f.shape)) not in seen:
            seen.add((str(f.dtype), len(f.shape)))
            probe.add(id(f))
    for g in w._io_groups:
        probe.update((id(g[0]), id(g[-1])))
    written = {}
    for f in fields:
        dt = w._read_field(f).dtype
        a = (rng.standard_normal(f.shape) * 100).astype(dt)
        w._write_field(f, a)
        written[id(f)] = a
        if id(f) in probe:
            assert np.array_equal(f.to_numpy(), a), f
            b = (rng.standard_normal(f.shape) * 100).astype(dt)
            f.from_numpy(b)
            assert np.array_equal(w._read_field(f), b), f
            written[id(f)] = b
    for f in fields:
        a = written[id(f)]
        assert np.array_equal(w._read_field(f), a), f
        lo = w.logical(f)
        assert np.array_equal(lo, a[tuple(slice(0, n) for n in lo.shape)])
    w.destroy()


# ------------------------------------------------------------------ specialised worlds

def test_specialised_world_equals_shared_world_and_is_not_pooled(ti_runtime):
    """A specialised world (its numbers and exact sizes compiled in, what long runs get) gives
    the shared world's results bit for bit; it shares no engine, so closing it frees it."""
    from lmms.kernels import runtime
    from lmms.kernels.world import World

    sc = _scenario(1)
    outs = {}
    for spec in (False, True):
        w = World(sc, 2, seed=9, specialize=spec)
        assert (w.engine_key() is None) == spec
        outs[spec] = _outputs(w, 300)
        pooled = runtime.pooled_worlds()
        w.close()
        assert runtime.pooled_worlds() == pooled + (0 if spec else 1)
    _assert_same(outs[False], outs[True], "shared vs specialised")


def test_the_command_line_parser_imports_neither_matplotlib_nor_taichi():
    """``lmms --help`` and ``lmms run --help`` load only what parsing needs (start-up time:
    benchmarks/README.md, "Compile cost")."""
    import subprocess
    import sys

    code = ("import sys, lmms.cli; lmms.cli.build_parser(); "
            "print(sorted(m for m in ('matplotlib', 'taichi') if m in sys.modules))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == "[]"

"""Taichi runtime management (lmms.kernels.runtime): a fresh program only when no world is
alive, so that a world's kernels load from the offline cache without killing live fields."""

import numpy as np
import taichi as ti
from taichi.lang import impl

from lmms.scenario import Scenario


def small() -> Scenario:
    sc = Scenario.paper(history=5)
    sc.robots.count = 6
    sc.pucks.count = 10
    sc.run.duration = 20.0
    sc.schedule.events = []
    return sc


def test_fresh_program_for_a_new_engine_only_when_no_world_is_alive(ti_runtime):
    """A closed world goes to the pool and serves the next world of its engine in the same
    program; a world of a new engine starts a fresh Taichi program (its kernels' cache keys
    are then a new process's) only when no world is alive."""
    from lmms.kernels import runtime
    from lmms.kernels.world import World

    runtime.ensure_init("cpu", 2)
    w = World(small(), 1, seed=3)
    w.reset()
    assert runtime.live_worlds() >= 1
    before = impl.get_runtime()
    other = small()
    other.robots.count = 70  # the next robot size class: another engine
    v = World(other, 1, seed=3)  # w is alive: the program stays
    assert impl.get_runtime() is before
    w.advance(20)  # its fields still work
    assert int(w.logical(w.tick)[0]) == 20
    v.close()
    w.close()
    assert runtime.live_worlds() == 0 and runtime.pooled_worlds() >= 2
    u = World(small(), 1, seed=4)  # w's engine, from the pool, in the same program
    assert u is w and impl.get_runtime() is before
    u.close()
    third = small()
    third.pucks.count = 300  # yet another engine, nothing alive: a new program
    x = World(third, 1, seed=3)
    assert impl.get_runtime() is not before and runtime.pooled_worlds() == 0
    assert runtime.current() == ("cpu", 2)
    x.close()
    after = impl.get_runtime()
    runtime.ensure_init("cpu", 2, fresh=True)  # kept: fresh programs start with worlds
    assert impl.get_runtime() is after


def test_fresh_programs_switch_keeps_the_program(ti_runtime, monkeypatch):
    """A script that keeps Taichi fields of its own turns fresh programs off; its fields then
    survive the runner's inits."""
    from lmms import runner
    from lmms.kernels import runtime

    monkeypatch.setattr(runtime, "fresh_programs", False)
    runtime.ensure_init("cpu", 2)
    mine = ti.field(ti.i32, shape=4)
    mine.fill(7)
    res = runner.simulate(small(), runs=1, seed=1, threads=2, progress=False)
    assert res.robot_fraction.size > 0
    assert mine.to_numpy().tolist() == [7, 7, 7, 7]


def test_runner_results_do_not_depend_on_fresh_programs(ti_runtime, monkeypatch):
    from lmms import runner
    from lmms.kernels import runtime

    a = runner.simulate(small(), runs=2, seed=4, threads=2, progress=False)
    monkeypatch.setattr(runtime, "fresh_programs", False)
    b = runner.simulate(small(), runs=2, seed=4, threads=2, progress=False)
    for name in ("robot_fraction", "switches", "observations", "collected"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


_CACHE_CHILD = """
import sys
from lmms.kernels import runtime
import taichi as ti
runtime.ensure_init("cpu", 1)
print(ti.lang.impl.current_cfg().offline_cache_max_size_of_files, file=sys.stderr)
"""


def test_offline_cache_limit_is_raised_unless_the_user_sets_it(run_children, monkeypatch,
                                                               tmp_path):
    """Taichi's 100 MB offline-cache limit evicts kernels lmms compiles again (module
    docstring of lmms.kernels.runtime): lmms asks for CACHE_MAX_BYTES, and Taichi's own
    environment variable still overrides it."""
    from lmms.kernels import runtime

    assert runtime.CACHE_MAX_BYTES >= 1 << 30
    # the children get a cache of their own: one with a small limit, ending, would evict a
    # quarter of the shared cache that the rest of the suite reads
    monkeypatch.setenv("TI_OFFLINE_CACHE_FILE_PATH", str(tmp_path / "ticache"))
    monkeypatch.delenv("TI_OFFLINE_CACHE_MAX_SIZE_OF_FILES", raising=False)
    err = run_children(_CACHE_CHILD, {"default": []}, timeout=300)
    assert err["default"].split()[-1] == str(runtime.CACHE_MAX_BYTES)
    monkeypatch.setenv("TI_OFFLINE_CACHE_MAX_SIZE_OF_FILES", "123456789")
    err = run_children(_CACHE_CHILD, {"user": []}, timeout=300)
    assert err["user"].split()[-1] == "123456789"


_TRACE_CHILD = """
import os, sys
os.environ["TI_OFFLINE_CACHE_FILE_PATH"] = sys.argv[1]
import taichi as ti
from lmms.kernels import runtime, trace_memo
runtime.ensure_init("cpu", 1)
assert trace_memo._installed == (os.environ.get("LMMS_TAICHI_TRACE_MEMO") != "0")

@ti.func
def bump(v, k):
    # a function traced at several call sites: its source and positions are looked up once
    w = v * 2.0 + k
    if w > 3.0:
        w -= 1.0
    return w

x = ti.field(ti.f32, 8)

@ti.kernel
def fill(a: ti.f32):
    for i in x:
        x[i] = bump(bump(a, i), 1) + bump(a * 0.5, 2)

@ti.kernel
def broken(a: ti.f32):
    for i in x:
        x[i] = bump(a, i) + ti.Vector([1.0, 2.0]) @ 3

fill(1.5)
print(x.to_numpy().tolist())
try:
    broken(1.0)
except Exception as err:
    print(type(err).__name__, str(err))
runtime.reset()
"""


def test_trace_memo_keeps_kernels_cache_keys_and_error_messages(tmp_path, run_children,
                                                                monkeypatch):
    """lmms.kernels.trace_memo (on unless LMMS_TAICHI_TRACE_MEMO=0) changes nothing Taichi
    makes: a kernel calling a function at three sites compiles to the same offline-cache
    entries with and without it (same keys: same IR), computes the same values, and a kernel
    that does not compile fails with the same message, position text included."""
    import subprocess
    import sys

    script = tmp_path / "trace_child.py"  # a file: Taichi reads a kernel's source
    script.write_text(_TRACE_CHILD)
    out = {}
    for memo in ("0", "1"):
        monkeypatch.setenv("LMMS_TAICHI_TRACE_MEMO", memo)
        cache = tmp_path / f"cache{memo}"
        p = subprocess.run([sys.executable, str(script), str(cache)],
                           capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, p.stderr[-3000:]
        out[memo] = (p.stdout, sorted(f.name for f in cache.glob("*.tic")))
    (text0, keys0), (text1, keys1) = out["0"], out["1"]
    assert keys0 and keys0 == keys1
    assert text0 == text1
    assert 'trace_child.py", line' in text0 and "bump(a, i) + ti.Vector" in text0

"""Taichi runtime management: initialise once, on demand, never at import; and the pool of
closed worlds whose compiled kernels the next world of the same engine reuses.

``ti.init`` is process-wide; re-initialising destroys every existing field. Library code calls
:func:`ensure_init` right before it builds a world, and it only re-initialises when the backend
or thread count asked for differs from the current one, or, with ``fresh=True``, when no world
is alive (:func:`track`): then a new Taichi program starts, so that the kernels of the next
world are found in Taichi's offline cache.

Why ``fresh``: Taichi keys a compiled kernel by its code *and the ids of the fields it
touches*, which a program hands out in creation order. The second world of a process gets
new ids, misses the on-disk cache and compiles its kernels again (measured: a 2 000-robot
robot-parallel run, 100 s simulated, took 15 s in a process that had built a world before,
10 s of it compiling; 3.5 s with a fresh program, whose ids repeat those of every earlier
process). The runner asks for it before each world it builds.

The pool: a world's kernels are compiled for its engine (its code switches and capacities,
:meth:`lmms.kernels.world.World.engine_key`), and Taichi binds them to the world object. A
closed world therefore goes to this process's pool (:func:`pool_put`) instead of freeing its
fields, and the next world with the same engine key takes it over (:func:`pool_take`): no
compilation, no loading from the cache, no new SNode tree. A world whose engine is not in the
pool calls :func:`before_new_engine` first, which starts a fresh program (dropping the pool)
when no world is alive, so that its kernels' cache keys are those of a new process and every
process that needs the engine finds it in the offline cache.

The offline cache's size limit: Taichi's default is 100 MB, past which it deletes the least
recently used quarter of the cache when a program ends. lmms compiles a kernel set per
scenario shape (its sizes and options are compile-time constants), ~0.1 MB a kernel and tens
of kernels a world, so a test suite or a few studies overflow 100 MB and then recompile what
was evicted, again and again. :data:`CACHE_MAX_BYTES` raises the limit;
``TI_OFFLINE_CACHE_MAX_SIZE_OF_FILES`` (bytes, Taichi's own variable) overrides it.
"""

import contextlib
import os
import weakref

import taichi as ti

from lmms.kernels import trace_memo

_current: tuple | None = None

#: Taichi offline-cache size limit in bytes (module docstring)
CACHE_MAX_BYTES = 1 << 30  # (Taichi holds it in a 32-bit int: at most 2 GiB - 1)

#: ``fresh=True`` inits happen only while this is True. A fresh program also frees Taichi
#: fields that are not a world's (a script's own ``ti.field``s): a script that keeps such
#: fields across ``lmms.simulate`` calls sets this to False (its kernels then compile anew for
#: each world, as before).
fresh_programs = True

#: the worlds whose Taichi fields are alive (a world leaves at ``close()`` or when it is
#: garbage-collected, after which nothing can touch its fields)
_live: "weakref.WeakSet" = weakref.WeakSet()


def track(world) -> None:
    """Record that ``world`` holds live Taichi fields (``fresh`` inits wait for it)."""
    _live.add(world)


def untrack(world) -> None:
    """``world``'s fields are gone (it was closed)."""
    _live.discard(world)


def live_worlds() -> int:
    """How many worlds hold live Taichi fields in this process."""
    return len(_live)


#: closed worlds, by engine key, oldest first
_pool: "dict[tuple, list]" = {}
#: the pool keeps at most this many worlds ...
POOL_MAX_WORLDS = 16
#: ... and at most this many bytes of Taichi fields (a larger world is freed when closed)
POOL_MAX_BYTES = 1 << 30


def pool_put(world) -> None:
    """A closed world: keep it for the next world of its engine, or free it (its fields'
    SNode tree) when it alone exceeds :data:`POOL_MAX_BYTES`; the oldest pooled worlds are
    freed to keep the pool within both limits."""
    if world._key is None or world.nbytes() > POOL_MAX_BYTES:
        world.destroy()  # a specialised world (its numbers are compiled in), or too large
        return
    _pool.setdefault(world._key, []).append(world)
    while True:
        worlds = [w for ws in _pool.values() for w in ws]
        if len(worlds) <= POOL_MAX_WORLDS and sum(w.nbytes() for w in worlds) <= POOL_MAX_BYTES:
            return
        oldest = min(_pool, key=lambda k: _pool[k][0]._pooled_at)
        _pool[oldest].pop(0).destroy()
        if not _pool[oldest]:
            del _pool[oldest]


def pool_take(key):
    """A pooled world of engine ``key`` (removed from the pool), or None."""
    ws = _pool.get(key) if key is not None else None
    if not ws:
        return None
    w = ws.pop()
    if not ws:
        del _pool[key]
    return w


def pooled_count(key) -> int:
    """How many closed worlds of engine ``key`` the pool holds."""
    return len(_pool.get(key, ()))


def pooled_worlds() -> int:
    """How many closed worlds the pool holds."""
    return sum(len(ws) for ws in _pool.values())


def clear_pool() -> None:
    """Free every pooled world's fields now (their memory; the next world of those engines
    compiles or loads its kernels again)."""
    for ws in _pool.values():
        for w in ws:
            w.destroy()
    _pool.clear()


def _drop_pool() -> None:
    """Forget the pool (its fields die with the program that is about to be reset)."""
    _pool.clear()


def before_new_engine() -> None:
    """A world whose engine is not pooled is about to allocate its fields: start a fresh
    Taichi program first (dropping the pool) if worlds were built in this one, none is alive
    and fresh programs are allowed (module docstring). Its kernels' cache keys then repeat a
    new process's, so every process, worker and test that needs this engine finds it in the
    offline cache; a pooled engine is worth less than that (reloading it costs seconds,
    compiling it under other field ids tens of seconds, in every process)."""
    global _current
    if _current is None or _live or not _used or not fresh_programs:
        return
    want = _current
    _drop_pool()
    ti.reset()
    _current = None
    ensure_init(want[0], want[1], profile=len(want) > 2)


#: has a world been allocated in the current program?
_used = False


def mark_used() -> None:
    """A world allocated fields in the current program."""
    global _used
    _used = True


class BackendUnavailable(RuntimeError):
    """The requested Taichi backend cannot be used on this machine."""


def ensure_init(backend: str = "cpu", threads: int = 0, *, profile: bool = False,
                fresh: bool = False) -> None:
    """Initialise Taichi for ``backend`` ("cpu" or "gpu") with ``threads`` CPU threads
    (0: all cores), unless it already is. ``profile`` turns on Taichi's kernel profiler
    (per-loop times, for benchmarks; it slows every launch). ``fresh``: kept for callers;
    the fresh program it used to ask for now starts only when a world needs an engine the
    pool does not hold (:func:`before_new_engine`).
    Raises :class:`BackendUnavailable` when CUDA is asked for and absent."""
    global _current, _used
    os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
    if backend not in ("cpu", "gpu"):
        raise ValueError(f"unknown backend {backend!r}; allowed: 'cpu', 'gpu'")
    n = int(threads) if threads and threads > 0 else (os.cpu_count() or 1)
    want = (backend, n) if not profile else (backend, n, "profile")
    # ``fresh`` (module docstring) is now taken care of when it matters, before a world
    # allocates fields for an engine the pool does not hold (:func:`before_new_engine`); a
    # fresh program here would only throw the pool away
    if _current == want:
        return
    trace_memo.install()  # Taichi's tracing, its repeated look-ups done once (that module)
    if _current is not None:
        _drop_pool()
        ti.reset()
    _used = False
    common = dict(log_level=ti.WARN, random_seed=0, offline_cache=True, fast_math=False,
                  kernel_profiler=bool(profile))
    if not os.environ.get("TI_OFFLINE_CACHE_MAX_SIZE_OF_FILES"):
        common["offline_cache_max_size_of_files"] = CACHE_MAX_BYTES
    # ti.init prints "[Taichi] Starting on arch=..." to stdout, which is for results; the
    # backend is recorded in every result's meta.json instead.
    with open(os.devnull, "w") as devnull, contextlib.redirect_stdout(devnull):
        if backend == "cpu":
            ti.init(arch=ti.cpu, cpu_max_num_threads=n, **common)
        elif backend == "gpu":
            ti.init(arch=ti.cuda, **common)
    if backend == "gpu":
        if ti.lang.impl.current_cfg().arch != ti.cuda:
            ti.reset()
            _current = None
            raise BackendUnavailable(
                "run.backend = 'gpu' needs Taichi's CUDA backend, which is not available here "
                "(no NVIDIA GPU or driver); use run.backend = 'cpu'")
    _current = want


def current() -> tuple[str, int] | None:
    """(backend, threads) of the live Taichi runtime, or None before the first init."""
    return None if _current is None else (_current[0], _current[1])


def reset() -> None:
    """Shut the Taichi runtime down (every field dies); the next :func:`ensure_init` starts
    afresh. For test fixtures."""
    global _current
    if _current is not None:
        _drop_pool()
        ti.reset()
        _current = None

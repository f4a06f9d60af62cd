"""Taichi runtime management: initialise once, on demand, never at import.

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


class BackendUnavailable(RuntimeError):
    """The requested Taichi backend cannot be used on this machine."""


def ensure_init(backend: str = "cpu", threads: int = 0, *, profile: bool = False,
                fresh: bool = False) -> None:
    """Initialise Taichi for ``backend`` ("cpu" or "gpu") with ``threads`` CPU threads
    (0: all cores), unless it already is. ``profile`` turns on Taichi's kernel profiler
    (per-loop times, for benchmarks; it slows every launch). ``fresh``: start a new Taichi
    program even if the current one fits, provided no world is alive (module docstring:
    the next world's kernels then load from the offline cache instead of compiling).
    Raises :class:`BackendUnavailable` when CUDA is asked for and absent."""
    global _current
    os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
    if backend not in ("cpu", "gpu"):
        raise ValueError(f"unknown backend {backend!r}; allowed: 'cpu', 'gpu'")
    n = int(threads) if threads and threads > 0 else (os.cpu_count() or 1)
    want = (backend, n) if not profile else (backend, n, "profile")
    if _current == want and not (fresh and fresh_programs and not _live):
        return
    if _current is not None:
        ti.reset()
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
        ti.reset()
        _current = None

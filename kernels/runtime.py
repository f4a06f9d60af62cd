"""Taichi runtime management: initialise once, on demand, never at import.

``ti.init`` is process-wide; re-initialising destroys every existing field. Library code calls
:func:`ensure_init` right before it builds a world, and it only re-initialises when the backend
or thread count asked for differs from the current one.
"""

import contextlib
import os

import taichi as ti

_current: tuple | None = None


class BackendUnavailable(RuntimeError):
    """The requested Taichi backend cannot be used on this machine."""


def ensure_init(backend: str = "cpu", threads: int = 0, *, profile: bool = False) -> None:
    """Initialise Taichi for ``backend`` ("cpu" or "gpu") with ``threads`` CPU threads
    (0: all cores), unless it already is. ``profile`` turns on Taichi's kernel profiler
    (per-loop times, for benchmarks; it slows every launch). Raises
    :class:`BackendUnavailable` when CUDA is asked for and absent."""
    global _current
    os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
    if backend not in ("cpu", "gpu"):
        raise ValueError(f"unknown backend {backend!r}; allowed: 'cpu', 'gpu'")
    n = int(threads) if threads and threads > 0 else (os.cpu_count() or 1)
    want = (backend, n) if not profile else (backend, n, "profile")
    if _current == want:
        return
    if _current is not None:
        ti.reset()
    common = dict(log_level=ti.WARN, random_seed=0, offline_cache=True, fast_math=False,
                  kernel_profiler=bool(profile))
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

"""Shared fixtures: the Taichi CPU runtime (initialised per test session, reset after)."""

import os

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def ti_runtime():
    """Taichi on the CPU with 2 threads for the whole session; ``ti.reset`` afterwards."""
    from lmms.kernels import runtime

    runtime.ensure_init("cpu", 2)
    yield
    runtime.reset()


@pytest.fixture
def drivers_side_by_side(ti_runtime):
    """``build(sc, n_envs, **kw)``: one world of each driver ("env", "robot") on one scenario,
    open together, as ``{driver: world}`` (``World.side_by_side``: the pair comes from the
    pool, or is built in order in a fresh program, so its kernels are found in Taichi's cache
    however many tests build such a pair). The caller closes them."""
    from lmms.kernels.world import World

    def build(sc, n_envs: int, **kw) -> dict:
        drivers = ("env", "robot")
        worlds = World.side_by_side(*(dict(sc=sc, n_envs=n_envs, driver=d, **kw)
                                      for d in drivers))
        return dict(zip(drivers, worlds, strict=True))

    return build


@pytest.fixture
def run_children():
    """Run Python child processes side by side: ``run(code, {key: [args]})`` starts one
    ``python -c code args`` per key (Taichi's version check and banner off), waits for all
    and returns ``{key: stderr}``; a child that fails (a crash, or a kill for memory: a
    negative return code) fails the test with its stderr, and on a timeout or any error every
    child still running is killed, so none outlives the test."""
    import os
    import subprocess
    import sys

    def run(code: str, args: dict, timeout: float = 900.0) -> dict:
        env = dict(os.environ, TI_SKIP_VERSION_CHECK="ON", ENABLE_TAICHI_HEADER_PRINT="False")
        procs = {}
        try:
            for k, a in args.items():
                procs[k] = subprocess.Popen([sys.executable, "-c", code, *map(str, a)], env=env,
                                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                            text=True)
            errs = {}
            for k, p in procs.items():
                _, errs[k] = p.communicate(timeout=timeout)
                assert p.returncode == 0, (k, f"return code {p.returncode}", errs[k][-3000:])
            return errs
        finally:
            for p in procs.values():
                if p.poll() is None:
                    p.kill()
                    p.wait()

    return run

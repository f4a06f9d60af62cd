"""The engines most tests step, compiled once, before the tests that need them start.

Why: Taichi writes the kernels a process compiled to its offline cache only when that
process's program ends (``ti.reset()`` or exit), not as it compiles them. In a ``pytest -n 2``
run the two workers live for the whole suite, so the engine that most tests use (the small
worlds' env-parallel and robot-parallel kernels, :func:`lmms.kernels.shapes` size classes) was
compiled by both workers, and again by every child process (the CLI tests, the thread-count
tests) that started before a worker happened to reset its program: a robot-parallel engine
costs ~90 CPU-s to compile on the 2-core dev machine, a cache load of it ~13.

``python tests/shared_engines.py DRIVER THREADS DONE_FILE`` builds and steps such worlds
(:func:`_build`), so that their stepping kernels, the state I/O and the clear kernels are
compiled, ends its Taichi program (which writes them to the cache) and then creates
``DONE_FILE``. ``tests/conftest.py`` starts one child per entry of :data:`ENGINES` as the run
begins and lets tests that use Taichi wait for them (:func:`wait`), while the tests that do
not use it run.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

#: seconds a test waits for the children before it goes on (and compiles what it needs itself)
WAIT_S = 900.0


def _build(driver: str, threads: int) -> None:
    """Compile ``driver``'s small-world engine at ``threads`` Taichi threads (part of a
    kernel's cache key): the paper's swarm in 2 environments (the robot driver's
    grid-serial kernel) and, for the robot driver at 2 threads, in 1 (its per-tick parallel
    kernel) and side by side with the env driver's world (``World.side_by_side``: the env
    world's ids follow the robot world's), the size classes of every small test world."""
    from lmms.kernels import runtime
    from lmms.kernels.world import World
    from lmms.scenario import Scenario

    runtime.ensure_init("cpu", threads)
    sc = Scenario.paper(history=30)
    sc.run.duration = 100.0

    def step(w):
        w.reset()
        w.advance(20)
        w.state()
        w.metrics()
        w.close()

    pair = driver == "robot" and threads > 1
    for envs in ((2, 1) if pair else (2,)):
        step(World(sc, envs, seed=1, driver=driver))
    if pair:
        for w in World.side_by_side(*(dict(sc=sc, n_envs=2, seed=1, driver=d)
                                      for d in ("env", "robot"))):
            step(w)


def start(tmp: Path) -> list:
    """Start one child per driver; returns their ``(process, done_file)`` pairs."""
    import subprocess

    env = dict(os.environ, TI_SKIP_VERSION_CHECK="ON", ENABLE_TAICHI_HEADER_PRINT="False")
    out = []
    for driver, threads in ENGINES:
        name = f"{driver}-{threads}"
        done = tmp / f"{name}.done"
        with open(tmp / f"{name}.log", "w") as log:
            p = subprocess.Popen([sys.executable, __file__, driver, str(threads), str(done)],
                                 env=env, stdout=log, stderr=subprocess.STDOUT)
        out.append((p, done))
    return out


def wait(done_files: list[str]) -> None:
    """Block until every child has finished (its done file exists) or :data:`WAIT_S` has
    passed; a child that failed is only slower for the tests: they compile what they need."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline and not all(os.path.exists(f) for f in done_files):
        time.sleep(0.2)


#: (driver, Taichi threads) of the small-world engines compiled ahead: 2 threads for the
#: suite's own worlds (conftest), 1 for the spawned single-threaded workers of the runner
#: and for ``simulate(..., threads=1)``
ENGINES = (("robot", 2), ("robot", 1), ("env", 2), ("env", 1))

if __name__ == "__main__":
    try:
        _build(sys.argv[1], int(sys.argv[2]))
    finally:
        # the cache is written when the program ends: end it before saying we are done
        from lmms.kernels import runtime

        runtime.reset()
        Path(sys.argv[3]).touch()

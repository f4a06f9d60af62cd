"""Shared fixtures: the Taichi CPU runtime (initialised per test session, reset after).

World fixtures are per test, never per module: a closed world goes to the pool and the next
test of its engine takes it over at no cost, while a world held open across tests would make
every world another test builds meanwhile get other field ids, so its kernels would miss
Taichi's cache and compile again (``World.side_by_side``)."""

import os
import sys

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")

import pytest  # noqa: E402

#: test files that use no Taichi, in their own process or in a child: in a ``pytest -n N`` run
#: they go first, while the shared engines compile (tests/shared_engines.py). A file listed
#: here that did use Taichi would only be slower (it might compile an engine the children
#: are compiling), never wrong.
NO_TAICHI = frozenset({
    "test_architecture.py", "test_des.py", "test_docs_reference.py",
    "test_fuzz.py", "test_levels_events.py", "test_metrics.py", "test_ode.py",
    "test_ode_modal.py", "test_ode_tasks.py", "test_plots.py", "test_result.py",
    "test_result_frames.py", "test_scenario.py", "test_tasks.py",
})
#: the children's done files (os.pathsep-separated), set by the controller of an xdist run
#: for its workers, which inherit the environment
_SHARED = "LMMS_TEST_SHARED_ENGINES"


def pytest_configure(config):
    """The controller of a ``pytest -n N`` run (N >= 1) starts compiling the shared engines
    (tests/shared_engines.py) before its workers start; ``LMMS_TEST_PRECOMPILE=0`` skips it."""
    if hasattr(config, "workerinput") or os.environ.get("LMMS_TEST_PRECOMPILE") == "0":
        return
    try:
        n = config.getoption("numprocesses")
    except ValueError:  # no pytest-xdist
        return
    if not n or n in ("0", 0):
        return
    import tempfile
    from pathlib import Path

    import shared_engines

    tmp = Path(tempfile.mkdtemp(prefix="lmms-shared-engines-"))
    config._lmms_shared = (tmp, shared_engines.start(tmp))
    os.environ[_SHARED] = os.pathsep.join(str(d) for _, d in config._lmms_shared[1])


def pytest_unconfigure(config):
    """The controller: no child outlives the run, and its folder goes."""
    shared = getattr(config, "_lmms_shared", None)
    if shared is None:
        return
    import shutil

    for p, _ in shared[1]:
        if p.poll() is None:
            p.kill()
        p.wait()
    shutil.rmtree(shared[0], ignore_errors=True)


def pytest_collection_modifyitems(config, items):
    """While the shared engines compile, run the tests that use no Taichi first (a stable
    sort: the same order in every worker, as pytest-xdist requires)."""
    if os.environ.get(_SHARED):
        items.sort(key=lambda item: item.path.name not in NO_TAICHI)


_shared_done = False


@pytest.fixture(autouse=True)
def _shared_engines_compiled(request):
    """A test that may use Taichi waits for the shared engines' children (if this run
    started them), so that it loads those engines from the cache instead of compiling them
    a second time."""
    global _shared_done
    files = os.environ.get(_SHARED)
    if files and not _shared_done and request.node.path.name not in NO_TAICHI:
        import shared_engines

        shared_engines.wait(files.split(os.pathsep))
        _shared_done = True


@pytest.fixture(scope="session")
def ti_runtime():
    """Taichi on the CPU with 2 threads for the whole session; ``ti.reset`` afterwards."""
    from lmms.kernels import runtime

    runtime.ensure_init("cpu", 2)
    yield
    runtime.reset()


@pytest.fixture(autouse=True)
def _suite_thread_count():
    """After a test that ran Taichi at another thread count (a ``simulate(..., threads=1)``
    in this process), Taichi is back at the suite's 2 threads: the tests after it build
    their worlds on the current program, and would otherwise run (and compile) at 1."""
    yield
    rt = sys.modules.get("lmms.kernels.runtime")
    if rt is not None and rt.current() not in (None, ("cpu", 2)):
        rt.ensure_init("cpu", 2)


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
    child still running is killed, so none outlives the test. ``exclusive="name"``: the
    children run while no other test's children of that name do (a lock file shared by the
    run's workers): tests whose children compile the same engines compile them once, not
    at the same time in two workers."""
    import contextlib
    import fcntl
    import subprocess
    import tempfile

    @contextlib.contextmanager
    def lock(name):
        if name is None:
            yield
            return
        path = os.path.join(tempfile.gettempdir(), f"lmms-tests-{os.getuid()}-{name}.lock")
        with open(path, "w") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    def run(code: str, args: dict, timeout: float = 900.0, exclusive: str | None = None
            ) -> dict:
        with lock(exclusive):
            return _run(code, args, timeout)

    def _run(code: str, args: dict, timeout: float) -> dict:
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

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

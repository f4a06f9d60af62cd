"""Process-wide settings of an lmms process, in one place.

Library code never changes process-wide state at import; the ``lmms`` command and every
worker process it spawns call :func:`set_taichi_environment` first thing, before anything
imports Taichi."""

import os


def set_taichi_environment() -> None:
    """Set, unless already set, the environment Taichi reads when it is imported: no version
    check over the network, no banner on stdout (stdout is for results). The one place it is
    set: the ``lmms`` command calls it first thing, and so does every worker process."""
    os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")  # no network call at init
    os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")  # stdout is for results

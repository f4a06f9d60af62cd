"""Writing files: atomic replacement, strict JSON text, and the finiteness rule for numbers
written to JSON and CSV. Every module that writes an output file goes through here, so the
same data always gives the same bytes.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import secrets
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np


def atomic_write(path: str | os.PathLike[str], data: str | bytes) -> Path:
    """Write ``data`` to ``path`` via a temp file in the same directory and ``os.replace``.

    Text is encoded as UTF-8 and written with '\n' newlines as given (no platform
    translation), so identical data gives identical bytes. A reader never sees a half-written
    file, and a crash leaves the old file in place. Returns the path.
    """
    raw = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    return atomic_write_with(path, lambda f: f.write(raw))


def atomic_write_with(path: str | os.PathLike[str], write: Callable[[BinaryIO], Any]) -> Path:
    """Like :func:`atomic_write`, but ``write(f)`` streams the content into the open binary
    temp file ``f`` (for large arrays: no copy of them in memory). Flushed to disk, then
    renamed over ``path``; on any error the temp file is removed. Returns the path."""
    path = Path(path)
    tmp = path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"
    # os.open with 0o666 (not mkstemp's 0o600): the file gets the usual umask permissions.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    return path


def json_default(x: Any) -> Any:
    """``json.dumps`` fallback: numpy arrays to lists, numpy scalars to Python numbers, paths
    to strings; anything else raises ``TypeError``."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, os.PathLike):
        return os.fspath(x)
    raise TypeError(f"meta value {x!r} of type {type(x).__name__} is not JSON-serialisable")


def json_text(obj: Any) -> str:
    """The text of a JSON file: two-space indent, :func:`json_default` for numpy values and
    paths, one trailing newline."""
    return json.dumps(obj, indent=2, default=json_default) + "\n"


def jsonable(x: Any) -> Any:
    """Plain JSON values: numpy scalars to Python numbers, non-finite floats to None."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return [jsonable(v) for v in x.tolist()]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def finite(x: Any) -> float | None:
    """``x`` as a float, or ``None`` when it is ``None``, NaN or infinite (an empty cell in a
    CSV, ``null`` in JSON)."""
    return None if x is None or not math.isfinite(float(x)) else float(x)

"""Checkpoints: the complete state of a batched simulation, on disk, to resume from.

A checkpoint directory holds

- ``manifest.json``: format version, the tick reached, how many schedule events were applied,
  how many worker processes the environments were split over, the scenario (as TOML text),
  the (puck, robot) history pairs of the batch, the checkpoint interval, and free-form
  ``extra`` data of the caller (a study's arguments, say);
- ``share-<worker>-<tick>.npz``: every Taichi field of that worker's world at that tick
  (:meth:`lmms.kernels.world.World.snapshot`), as plain NumPy arrays.

Nothing here is pickled or evaluated: the manifest is JSON, the shares are ``.npz`` files read
with ``allow_pickle=False``, and a checkpoint is only ever read from the directory being
resumed. Every file is written to a temporary name, flushed to disk and renamed, and the
manifest is written last, after every share it names: a process killed at any moment leaves
either the previous checkpoint or the new one, never a mix. The random streams are
counter-based hashes of (seed, run, entity, tick, purpose), so the fields are the whole state
and a resumed simulation ends with exactly the bytes of an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lmms.io import atomic_write, atomic_write_with, json_text
from lmms.scenario import ScenarioError
from lmms.version import __version__

#: Version of the on-disk layout; a checkpoint of another version is refused.
FORMAT = 1
MANIFEST = "manifest.json"
#: A study's arguments, beside the checkpoints of its pieces (``batch-<i>/``).
STUDY = "study.json"
#: The checkpoint folder inside a command's output directory (hidden: not part of a result).
CHECKPOINT_DIR = ".checkpoint"
_SHARE = re.compile(r"^share-(\d+)-(\d+)\.npz$")


@dataclass
class Checkpointing:
    """Where a simulation keeps its checkpoints and how often it writes one.

    ``directory``: the checkpoint directory (created when needed; if it holds a manifest,
    the simulation resumes from it). ``every``: simulated seconds between checkpoints, a
    whole multiple of ``run.dt``. ``extra``: JSON-serialisable data stored in the manifest
    (a command's arguments, to resume it).
    """

    directory: Path
    every: float
    extra: dict[str, Any] | None = None


def share_name(worker: int, tick: int) -> str:
    """File name of worker ``worker``'s world at ``tick``."""
    return f"share-{int(worker)}-{int(tick)}.npz"


def write_share(directory: Path, worker: int, tick: int, snap: dict[str, np.ndarray]) -> Path:
    """Write one world snapshot atomically (temp file, fsync, rename); returns its path."""
    return atomic_write_with(Path(directory) / share_name(worker, tick),
                             lambda f: np.savez(f, **snap))


def read_share(directory: Path, worker: int, tick: int) -> dict[str, np.ndarray]:
    """Read worker ``worker``'s snapshot at ``tick`` (no pickles)."""
    path = Path(directory) / share_name(worker, tick)
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError) as err:
        raise ScenarioError(f"{path}: cannot read checkpoint share: {err}") from None


def write_manifest(directory: Path, info: dict[str, Any]) -> Path:
    """Write the manifest atomically (after the shares it names)."""
    return atomic_write(Path(directory) / MANIFEST, json_text(
        {"format": FORMAT, "lmms": __version__, **info}))


def read_manifest(directory: Path) -> dict[str, Any] | None:
    """The manifest of ``directory``, or None when there is none. A manifest that is not
    valid JSON or of another format raises :class:`ScenarioError` (one line)."""
    path = Path(directory) / MANIFEST
    if not path.is_file():
        return None
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise ScenarioError(f"{path}: not a readable checkpoint manifest: {err}") from None
    need = ("format", "tick", "next_event", "workers", "scenario", "histories", "every")
    if not isinstance(info, dict) or any(k not in info for k in need):
        raise ScenarioError(f"{path}: not an lmms checkpoint manifest")
    if info["format"] != FORMAT:
        raise ScenarioError(f"{path}: checkpoint format {info['format']!r}, this lmms reads "
                            f"format {FORMAT}")
    return info


def write_study(directory: Path, info: dict[str, Any]) -> Path:
    """Write a study's arguments (``info``, with its ``command``) atomically."""
    Path(directory).mkdir(parents=True, exist_ok=True)
    return atomic_write(Path(directory) / STUDY, json_text({"format": FORMAT, **info}))


def read_json(path: Path) -> dict[str, Any] | None:
    """A checkpoint JSON file (manifest or study) as a dict, None when absent; unreadable or
    of another format: :class:`ScenarioError`."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise ScenarioError(f"{path}: not a readable checkpoint file: {err}") from None
    if not isinstance(info, dict) or info.get("format") != FORMAT:
        raise ScenarioError(f"{path}: not an lmms checkpoint of format {FORMAT}")
    return info


def prune(directory: Path, keep_tick: int) -> None:
    """Delete the shares of the ticks before ``keep_tick`` (once its manifest is written;
    workers that ran ahead may already have written later ones, which stay)."""
    for p in Path(directory).iterdir():
        m = _SHARE.match(p.name)
        if m and int(m.group(2)) < int(keep_tick):
            with contextlib.suppress(OSError):
                p.unlink()


def remove(directory: Path) -> None:
    """Delete a checkpoint directory and what it holds (after the result it was for is
    saved, or to start over)."""
    d = Path(directory)
    if not d.is_dir():
        return
    for p in d.iterdir():
        if p.is_dir() and not p.is_symlink():
            remove(p)
        else:
            with contextlib.suppress(OSError):
                p.unlink()
    with contextlib.suppress(OSError):
        d.rmdir()

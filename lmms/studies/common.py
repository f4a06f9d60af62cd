"""What the studies share: the paper's study settings and its schedule rule for any run
length, command-line integer lists, the memory bound of one batched world and the per-phase
switching rate of the embodied studies, the names of result directories inside a study's
output, and the checks and series the three-level studies have in common.

Shortened studies: a ``duration`` below the paper's 30 000 s keeps three phases, with the two
proportion changes moved to ``duration / 3`` and ``2 * duration / 3`` (rounded to the nearest
multiple of ``run.switch_window``, 50 s, so that samples and switch windows line up with the
phases); a longer ``duration`` keeps the changes at 10 000 s and 20 000 s and lengthens the
last phase (:func:`study_events`; used by ``lmms reproduce``, ``lmms scale`` and
``lmms compare``).
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from lmms import metrics
from lmms.resources import footprint, physical_memory
from lmms.result import Result
from lmms.scenario import ProportionChange, Scenario, ScenarioError, validate

#: The paper's history lengths (MAX-PUCK-HISTORY = MAX-ROBOT-HISTORY).
PAPER_HISTORIES: tuple[int, ...] = (10, 30, 50, 100)
#: The paper's number of runs per history length.
PAPER_RUNS: int = 30
#: The paper's run length, seconds.
PAPER_DURATION: float = 30000.0


# --------------------------------------------------------------------------------------------
# Input and the study's scenario
# --------------------------------------------------------------------------------------------


def parse_int_list(text: str, option: str, example: str, noun: str, too_small: str) -> list[int]:
    """Distinct positive integers from a comma-separated command-line list, sorted ascending.

    ``option`` (e.g. "--histories"), ``example`` ("10,30,50,100"), ``noun`` ("history
    lengths") and ``too_small`` (what a value below 1 violates) word the one-line
    :class:`ScenarioError` raised for an empty item, a non-integer (``_`` digit separators are
    allowed: ``2_000_000``), a value below 1 or a value given twice (result directories named
    after the values would collide).
    """
    items = [s.strip() for s in str(text).split(",")]
    if not items or any(s == "" for s in items):
        raise ScenarioError(
            f"{option} must be a comma-separated list of positive integers, e.g. "
            f"{example}; got {text!r}")
    out = []
    for s in items:
        if not re.fullmatch(r"[+]?\d+(_\d+)*", s):
            raise ScenarioError(
                f"{option}: {s!r} is not a positive integer (in {text!r}); {noun} are "
                f"whole numbers >= 1, e.g. {example}")
        v = int(s)
        if v < 1:
            raise ScenarioError(f"{option}: {too_small}, got {v} in {text!r}")
        out.append(v)
    dup = sorted({v for v in out if out.count(v) > 1})
    if dup:
        raise ScenarioError(
            f"{option}: {', '.join(map(str, dup))} given more than once in {text!r}")
    return sorted(out)


def study_events(duration: float, switch_window: float = 50.0) -> list[ProportionChange]:
    """The paper's puck-proportion changes for a run of ``duration`` seconds.

    The paper changes red pucks to 80 % at 10 000 s and to 50 % at 20 000 s of a 30 000-s run.
    For ``duration < 30000`` the changes are moved to ``duration / 3`` and
    ``2 * duration / 3``, each rounded to the nearest multiple of ``switch_window`` seconds (so
    that switch windows do not straddle a change); otherwise they stay at 10 000 and 20 000 s.
    Raises :class:`ScenarioError` when ``duration`` is too short for three phases of at least
    one switch window each.
    """
    d = float(duration)
    w = float(switch_window)
    if not math.isfinite(d) or d < 3 * w:
        raise ScenarioError(
            f"--duration (run.duration) must be >= {3 * w:g} s (three phases of at least one "
            f"{w:g}-s switch window), got {duration!r}")
    if d >= PAPER_DURATION:
        times = [10000.0, 20000.0]
    else:
        times = [round(d / 3 / w) * w, round(2 * d / 3 / w) * w]
    return [ProportionChange(float(times[0]), [0.8, 0.2]),
            ProportionChange(float(times[1]), [0.5, 0.5])]


def study_scenario(histories: Sequence[int] = PAPER_HISTORIES, runs: int = PAPER_RUNS,
                   duration: float = PAPER_DURATION, seed: int = 0, threads: int = 0,
                   backend: str = "cpu") -> Scenario:
    """The validated scenario of the history-length study (the paper preset, with ``runs``,
    ``duration`` (s), ``seed``, ``threads`` and the events of :func:`study_events`).

    Its ``controller`` histories are set to the first of ``histories``; the batch overrides
    them per environment. Raises :class:`ScenarioError` on bad input, before any simulation.
    """
    if not histories:
        raise ScenarioError("--histories must name at least one history length")
    for h in histories:
        if isinstance(h, bool) or not isinstance(h, (int, np.integer)) or h < 1:
            raise ScenarioError(f"history lengths must be integers >= 1, got {h!r}")
    sc = Scenario.paper(int(histories[0]))
    sc.run.runs = runs
    sc.run.seed = seed
    sc.run.threads = threads
    sc.run.backend = backend
    sc.run.duration = float(duration) if isinstance(duration, (int, float)) else duration
    # Check the run section (duration's sign and grid, runs, seed) before deriving events.
    sc.schedule.events = []
    validate(sc)
    sc.schedule.events = study_events(sc.run.duration, sc.run.switch_window)
    return validate(sc)


# --------------------------------------------------------------------------------------------
# Batched worlds and a measure the embodied studies share
# --------------------------------------------------------------------------------------------


#: Upper bound on the memory one batched world (and its Result arrays) may take, bytes. A
#: study that needs more is split into several batches of whole history lengths (the default
#: study needs about 30 MB). The bound is also kept below half the physical memory.
MAX_BATCH_BYTES: int = 4 * 2**30


def batch_bytes(sc: Scenario, histories: Sequence[int]) -> int:
    """Memory of one batched world over ``histories`` (puck = robot history lengths) plus its
    host arrays, bytes: :func:`lmms.resources.footprint`, the guard's own count, for the driver
    :func:`lmms.runner.simulate_batch` will pick."""
    from lmms.runner import choose_driver

    pairs = [(int(h), int(h)) for h in histories]
    return footprint(sc, pairs, choose_driver(sc, len(pairs) * sc.run.runs)).total


def memory_limit() -> int:
    """Bytes one batched world may take here: :data:`MAX_BATCH_BYTES`, or half the physical
    memory if that is less."""
    phys = physical_memory()
    return min(MAX_BATCH_BYTES, phys // 2) if phys > 0 else MAX_BATCH_BYTES


def phase_switch_rates(result: Result) -> list[float | None]:
    """Foraging-state changes per alive robot per hour within each phase, mean over runs.

    Per run and phase: the switches counted in the 50-s windows that lie inside the phase
    (``start <= window_start`` and ``window_start + window <= end``), divided by the mean alive
    robots over the phase's samples times the windows' total length in hours. ``None`` for a
    phase with no whole window. Why: the paper's Fig. 2 cost of adaptation, per phase, so that
    the switching after each change can be compared between history lengths.
    """
    sc = result.scenario
    w = float(sc.run.switch_window)
    ws = np.asarray(result.window_starts, dtype=np.float64)
    sw = np.asarray(result.switches, dtype=np.float64)
    t = np.asarray(result.times, dtype=np.float64)
    alive = np.asarray(result.alive, dtype=np.float64)
    out: list[float | None] = []
    for start, end, _ in metrics.phases(sc):
        inw = (ws >= start - 1e-9) & (ws + w <= end + 1e-9)
        ins = (t >= start) & (t <= end)
        hours = inw.sum() * w / 3600.0
        rates = []
        if hours > 0 and ins.any():
            for r in range(sw.shape[0]):
                robot_hours = alive[r, ins].mean() * hours
                if robot_hours > 0:
                    rates.append(sw[r, inw].sum() / robot_hours)
        out.append(float(np.mean(rates)) if rates else None)
    return out


# --------------------------------------------------------------------------------------------
# Result directories inside a study's output
# --------------------------------------------------------------------------------------------


def history_dir_name(history: int) -> str:
    """Name of the result directory of one history length inside a reproduce output."""
    return f"H{int(history)}"


def swarm_dir_name(n: int) -> str:
    """Name of the result directory of one swarm size inside a scale output."""
    return f"N{int(n)}"


_H_DIR = re.compile(r"H(\d+)")


def find_result_dirs(paths: Sequence[str | os.PathLike[str]]) -> list[Path]:
    """Result directories named by ``paths``: each path is either a result directory (holds
    ``scenario.toml``) or a reproduce output holding ``H<h>/`` result directories (taken in
    ascending ``h``). Raises :class:`ScenarioError` for a path that is neither."""
    found: list[Path] = []
    for raw in paths:
        p = Path(raw)
        if not p.is_dir():
            raise ScenarioError(f"{p}: no such directory")
        if (p / "scenario.toml").is_file():
            found.append(p)
            continue
        subs = [(int(m.group(1)), d) for d in p.iterdir()
                if d.is_dir() and (m := _H_DIR.fullmatch(d.name))
                and (d / "scenario.toml").is_file()]
        if not subs:
            raise ScenarioError(
                f"{p}: neither a result directory (no scenario.toml) nor a reproduce output "
                f"(no H<history>/ result directories)")
        found.extend(d for _, d in sorted(subs))
    return found


# --------------------------------------------------------------------------------------------
# Shared by compare and tradeoff
# --------------------------------------------------------------------------------------------


def notify(say: Callable[[str], None] | None, msg: str) -> None:
    """Pass ``msg`` to ``say`` (a progress-message callable) unless it is ``None``."""
    if say is not None:
        say(msg)


def mean_red_share(res: Result) -> np.ndarray:
    """The across-run mean of the red (task 0) robot share at each sample, shape (S,)."""
    return np.asarray(res.robot_fraction, dtype=np.float64)[:, :, 0].mean(axis=0)


def check_well_mixed(sc: Scenario, will_calibrate: bool = False) -> None:
    """Fail (ScenarioError) unless the well-mixed models (DES, ODE) can run ``sc``: before
    anything runs, so that a study does not die at its last level. ``will_calibrate``: the
    caller calibrates the observation model before running them (an arena other than the
    paper's circle needs it measured there)."""
    from lmms.models.ode import check_ode_scenario

    try:
        check_ode_scenario(sc, will_calibrate)  # the DES's needs and the ODE's
    except ValueError as err:
        raise ScenarioError(str(err)) from None

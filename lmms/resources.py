"""The one resource guard: will a batched world of a scenario fit on this machine?

Every path that builds an embodied world (:func:`lmms.runner.simulate_batch`, hence
:func:`lmms.runner.simulate`, every CLI command and study) asks :func:`check_fits` first,
before any Taichi field exists, so an impossible request is refused with one line that names
the fields to reduce and by how much, instead of dying in a Taichi allocation (or the OOM
killer) hours into a study.

What is counted (bytes):

- **Taichi fields**, exactly: :func:`world_fields` lists every field the world allocates
  (robots ``(E, N)``, pucks ``(E, P)``, histories ``(E, N, H)``, grids, scratch, metric
  buffers ``(E, S, 3K+1)`` and ``(E, W)``) at the capacities of its size classes, from the
  world's own field layout and shape plan (:mod:`lmms.kernels.layout`,
  :mod:`lmms.kernels.shapes`, plain Python); a test pins the sum to :meth:`World.nbytes`
  for both drivers and for capacities beyond the initial counts.
- **Host arrays**, an upper estimate: the metric read-out (three copies when the batch is
  split over worker processes: each worker's, the pickled one, the joined one), every
  :class:`~lmms.result.Result`'s arrays, the state copies a reset or an event makes, and the
  text of the largest ``timeseries.csv`` while it is written.

Taichi indexes a field with 32-bit integers, so no field may hold more than
:data:`TAICHI_MAX_ELEMENTS` elements, whatever the memory; the kernels count ticks in 32-bit
integers too, so a run has at most that many ticks (``run.duration / run.dt``).

This module is plain arithmetic (no Taichi import): the studies plan with it too.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from lmms import rule as rules
from lmms.kernels import layout, shapes
from lmms.scenario import Scenario, ScenarioError, puck_capacity, robot_capacity

#: A simulation may use at most this share of the machine's memory (the rest: the Python
#: process, Taichi's runtime and compiled kernels, the operating system).
MEMORY_SHARE: float = 0.8
#: Taichi indexes fields with 32-bit signed integers: elements per field at most this.
TAICHI_MAX_ELEMENTS: int = 2**31 - 1

#: Per-robot fields of a state copy (:meth:`World.state`: 7 float and 7 int fields, 4 bytes
#: each), and how many copies of it a reset or an event holds at once (packed arrays, the
#: dict's copies, the arrays handed to :meth:`World.load_state`, with slack).
_STATE_ROBOT_BYTES = 14 * 4
_STATE_PUCK_BYTES = 3 * 4
_STATE_COPIES = 4
#: Peak Python memory per ``timeseries.csv`` row while :meth:`Result.save` writes it: seven
#: token lists of ``str`` objects (about 55 bytes each) plus the joined text and its UTF-8
#: copy (about 70 bytes each); measured at about 500 bytes with full-precision
#: fractions, counted with headroom.
CSV_BYTES_PER_ROW = 600


@dataclass(frozen=True)
class FieldSize:
    """One Taichi field of a world: its attribute name, shape and bytes per element."""

    name: str
    shape: tuple[int, ...]
    itemsize: int

    @property
    def elements(self) -> int:
        """Number of elements (the product of the shape)."""
        return math.prod(self.shape)

    @property
    def nbytes(self) -> int:
        """Bytes of the field."""
        return self.elements * self.itemsize


def world_fields(sc: Scenario, n_envs: int, puck_history: int, robot_history: int,
                 driver: str, robot_capacity: int | None = None,
                 puck_capacity: int | None = None) -> list[FieldSize]:
    """Every Taichi field :class:`lmms.kernels.world.World` allocates for ``n_envs``
    environments of ``sc`` with the longest histories ``puck_history`` / ``robot_history``
    (the ring buffers are sized to the longest of the batch), driver ``"env"`` or
    ``"robot"``, and ``robot_capacity`` / ``puck_capacity`` slots (default and minimum: the
    scenario's counts), in allocation order, at the capacities of the world's size classes:
    the world's own layout (:data:`lmms.kernels.layout.FIELDS`) and shape plan
    (:func:`lmms.kernels.shapes.world_plan`), so the two cannot drift apart. The tabulated
    rule's table (:meth:`World._prepare_rule`) and the parameter fields (a few hundred bytes)
    are left out."""
    if driver not in ("env", "robot"):
        raise ValueError(f"driver must be 'env' or 'robot', got {driver!r}")
    plan = shapes.world_plan(sc, int(n_envs), int(puck_history), int(robot_history),
                             robot_capacity, puck_capacity)
    named = layout.dims(plan, driver, len(sc.tasks.names))
    return [FieldSize(name, layout.resolve(named, dims)[0], layout.ITEMSIZE[kind])
            for name, kind, dims in layout.FIELDS]


def samples_per_run(sc: Scenario) -> int:
    """Samples a run of ``sc`` records (t = 0 included)."""
    run = sc.run
    return shapes.series_lengths(float(run.duration), float(run.dt), float(run.sample_interval),
                                 float(run.switch_window))[2]


def world_bytes(sc: Scenario, n_envs: int, puck_history: int, robot_history: int,
                driver: str, robot_capacity: int | None = None,
                puck_capacity: int | None = None) -> int:
    """Bytes of Taichi field memory of that world: exactly :meth:`World.nbytes` (see
    :func:`world_fields` for the arguments)."""
    return sum(x.nbytes for x in world_fields(sc, n_envs, puck_history, robot_history, driver,
                                              robot_capacity, puck_capacity))


def host_bytes(sc: Scenario, n_envs: int, runs: int | None = None) -> int:
    """An upper estimate of the NumPy and Python memory a batch of ``n_envs`` environments
    holds at its peak besides the Taichi fields, bytes: the metric read-out (three copies),
    the :class:`~lmms.result.Result` arrays of every environment (float64 / int64 fractions,
    alive counts, collections, switch counts and their intermediate copies), the state
    copies a reset or an event makes, and the text of one result's ``timeseries.csv``
    (``runs`` runs, default ``sc.run.runs``) while it is written."""
    E = int(n_envs)
    R = int(sc.run.runs if runs is None else runs)
    N, P, K = robot_capacity(sc), puck_capacity(sc), len(sc.tasks.names)
    run = sc.run
    _, _, S, W = shapes.series_lengths(float(run.duration), float(run.dt),
                                       float(run.sample_interval), float(run.switch_window))
    readout = 3 * (S * (3 * K + 1) * 4 + W * 4)
    # Result: robots, pucks (float64 casts), robot and puck fractions, collected (S, K);
    # alive, the puck total (S); switches and their cast (W)
    result = S * (5 * K * 8 + 2 * 8) + W * 2 * 8
    state = _STATE_COPIES * (N * _STATE_ROBOT_BYTES + P * _STATE_PUCK_BYTES)
    csv = R * S * K * CSV_BYTES_PER_ROW
    return E * (readout + result + state) + csv


def _driver_bytes(sc: Scenario, n_envs: int, hp: int, hr: int, driver: str | None) -> tuple:
    """(fields, bytes) of the world for ``driver``; ``None`` or ``"auto"``: the larger of
    the two drivers' worlds."""
    if driver in (None, "auto"):
        options = [world_fields(sc, n_envs, hp, hr, d, robot_capacity(sc), puck_capacity(sc))
                   for d in ("env", "robot")]
        fields = max(options, key=lambda fs: sum(x.nbytes for x in fs))
    else:
        fields = world_fields(sc, n_envs, hp, hr, driver, robot_capacity(sc),
                              puck_capacity(sc))
    return fields, sum(x.nbytes for x in fields)


@dataclass(frozen=True)
class Footprint:
    """What one batched world of a scenario needs: its Taichi fields (exact) and the host
    arrays around it (:func:`host_bytes`), bytes, and the ticks of a run (the kernels count
    them in 32-bit integers)."""

    fields: tuple[FieldSize, ...]
    world: int
    host: int
    ticks: int = 0

    @property
    def total(self) -> int:
        """Bytes in all: fields plus host arrays."""
        return self.world + self.host

    def oversized(self) -> list[FieldSize]:
        """Fields beyond Taichi's 32-bit index range (:data:`TAICHI_MAX_ELEMENTS`)."""
        return [x for x in self.fields if x.elements > TAICHI_MAX_ELEMENTS]

    def fits(self, limit: int) -> bool:
        """Within ``limit`` bytes (0: memory unknown, not checked), the index range and the
        tick counter's range."""
        return ((limit <= 0 or self.total <= limit) and not self.oversized()
                and self.ticks <= TAICHI_MAX_ELEMENTS)


def _pairs(sc: Scenario, histories: Sequence[tuple[int, int]] | None) -> list[tuple[int, int]]:
    if histories is None:
        return [(int(sc.controller.puck_history), int(sc.controller.robot_history))]
    return [(int(h[0]), int(h[1])) for h in histories]


def footprint(sc: Scenario, histories: Sequence[tuple[int, int]] | None = None,
              driver: str | None = None) -> Footprint:
    """The :class:`Footprint` of :func:`lmms.runner.simulate_batch` for ``sc`` (validated)
    and ``histories`` (puck, robot) pairs (default: the scenario's own pair): ``len(histories)
    x sc.run.runs`` environments with robot and puck slots for the whole schedule
    (:func:`~lmms.scenario.robot_capacity`, :func:`~lmms.scenario.puck_capacity`).
    ``driver``: "env" or "robot"; ``None`` / "auto": the larger of the two."""
    pairs = _pairs(sc, histories)
    if not pairs:
        raise ValueError("histories must name at least one (puck, robot) pair")
    E = len(pairs) * int(sc.run.runs)
    hp = max(p[0] for p in pairs)
    hr = max(p[1] for p in pairs)
    fields, world = _driver_bytes(sc, E, hp, hr, driver)
    ticks = int(round(sc.run.duration / sc.run.dt))
    return Footprint(tuple(fields), world, host_bytes(sc, E), ticks)


# --------------------------------------------------------------------------------------------
# Memory of this machine
# --------------------------------------------------------------------------------------------


def _cgroup_limit() -> int:
    """The memory limit of this process's cgroup (v2 ``memory.max`` or v1
    ``memory.limit_in_bytes``), bytes; 0 when there is none or it cannot be read."""
    for path in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            with open(path, encoding="ascii") as fh:
                text = fh.read().strip()
        except OSError:
            continue
        if text.isdigit() and 0 < int(text) < 2**60:  # "max" or a huge number: no limit
            return int(text)
    return 0


def physical_memory() -> int:
    """Bytes of memory this process can have: the machine's physical memory, or its
    container's (cgroup) limit where that is smaller; 0 where neither can be read."""
    try:
        phys = int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        phys = 0
    cg = _cgroup_limit()
    if phys > 0 and cg > 0:
        return min(phys, cg)
    return phys or cg


def memory_limit() -> int:
    """Bytes one simulation may use here: :data:`MEMORY_SHARE` of :func:`physical_memory`
    (0: unknown, then only the index range is checked)."""
    return int(MEMORY_SHARE * physical_memory())


# --------------------------------------------------------------------------------------------
# The guard
# --------------------------------------------------------------------------------------------


def _gib(n: float) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**27 else f"{n / 2**20:.1f} MiB"


def _largest_fit(current: int, low: int, fits: Callable[[int], bool]) -> int | None:
    """The largest v in [low, current) with ``fits(v)`` (monotone: fits for small v), or
    ``None`` when not even ``low`` fits."""
    if current <= low or not fits(low):
        return None
    lo, hi = low, current  # fits(lo), not fits(hi)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if fits(mid):
            lo = mid
        else:
            hi = mid
    return lo


def _remedies(sc: Scenario, pairs: list[tuple[int, int]], driver: str | None,
              limit: int) -> list[str]:
    """One "FIELD to at most VALUE" per scenario field that, reduced on its own, makes the
    batch fit: history lengths, runs, robots, pucks, duration."""
    out = []

    def ok(s: Scenario, ps: list[tuple[int, int]]) -> bool:
        return footprint(s, ps, driver).fits(limit)

    hp, hr = max(p[0] for p in pairs), max(p[1] for p in pairs)
    v = _largest_fit(max(hp, hr), 1,
                     lambda h: ok(sc, [(min(a, h), min(b, h)) for a, b in pairs]))
    if v is not None:
        which = [n for n, h in (("controller.puck_history", hp), ("controller.robot_history", hr))
                 if h > v]
        out.append(f"{' and '.join(which)} to at most {v}")

    def with_(section: str, key: str, value) -> Scenario:
        s = sc.copy()
        setattr(getattr(s, section), key, value)
        return s

    for section, key in (("run", "runs"), ("robots", "count"), ("pucks", "count")):
        cur = int(getattr(getattr(sc, section), key))
        v = _largest_fit(cur, 1, lambda n, s=section, k=key: ok(with_(s, k, n), pairs))
        if v is not None:
            out.append(f"{section}.{key} to at most {v}")
    si = float(sc.run.sample_interval)
    k_now = int(round(sc.run.duration / si))
    v = _largest_fit(k_now, 1, lambda k: ok(with_("run", "duration", k * si), pairs))
    if v is not None:
        out.append(f"run.duration to at most {v * si:g} s")
    return out


#: Relative spacing of 32-bit floats (2**-23): the kernels hold positions in f32, so a
#: position at distance r from the centre is resolved to about r * F32_EPS metres.
F32_EPS: float = 2.0**-23
#: A robot's step per tick (cruise speed x dt) must span at least this many f32 spacings at
#: the wall, or motion near the wall is rounded away.
STEP_RESOLUTION: int = 10


def check_precision(sc: Scenario) -> None:
    """Refuse an arena so large that the kernels' 32-bit positions cannot resolve a robot's
    step per tick (``robots.cruise_speed * run.dt`` metres) at the wall to within
    1/:data:`STEP_RESOLUTION` (paper: a 0.03-m step against 1.2e-6 m of resolution at a
    10-m radius; the bound is a radius of about 25 km, 2e9 m^2)."""
    step = float(sc.robots.cruise_speed) * float(sc.run.dt)
    r_max = step / STEP_RESOLUTION / F32_EPS
    if sc.arena.radius > r_max:
        area_max = math.pi * r_max * r_max
        raise ScenarioError(
            f"arena.area={sc.arena.area!r} m^2 is too large for the kernels' 32-bit positions:"
            f" at its radius ({sc.arena.radius:.4g} m) they resolve "
            f"{sc.arena.radius * F32_EPS:.3g} m, more than 1/{STEP_RESOLUTION} of a robot's "
            f"step per tick (robots.cruise_speed x run.dt = {step:.3g} m): reduce arena.area "
            f"to at most {area_max:.4g} m^2 or increase the step")


def check_kernel_rule(sc: Scenario) -> None:
    """Refuse, before anything runs, a decision rule the kernels cannot compile: a tabulated
    (non-default) ``controller.rule`` with unequal ``tasks.weights`` and more than two tasks
    (:func:`lmms.rule.kernel_refusal`, the check the kernels make when they compile)."""
    refusal = rules.kernel_refusal(sc.controller.rule, sc.tasks.task_weights(), sc.n_tasks)
    if refusal is not None:
        raise ScenarioError(refusal)


def check_fits(sc: Scenario, histories: Sequence[tuple[int, int]] | None = None,
               driver: str | None = None, *, limit: int | None = None) -> Footprint:
    """Refuse, before anything is allocated, a batch that cannot run here; return its
    :class:`Footprint` when it can.

    ``sc``: a validated scenario; ``histories``: the (puck, robot) history pairs of the batch
    (default: the scenario's); ``driver``: "env" / "robot" (``None``: the larger); ``limit``:
    bytes allowed (default :func:`memory_limit`; 0: memory not checked). Raises
    :class:`~lmms.scenario.ScenarioError` with one line: what the batch needs, what is
    allowed, and each scenario field that, reduced alone to the value given, makes it fit.
    An arena too large for 32-bit positions (:func:`check_precision`) and a rule the kernels
    cannot compile (:func:`check_kernel_rule`) are refused first.
    """
    check_precision(sc)
    check_kernel_rule(sc)
    pairs = _pairs(sc, histories)
    fp = footprint(sc, pairs, driver)
    machine = limit is None
    limit = memory_limit() if machine else int(limit)
    if fp.fits(limit):
        return fp
    E = len(pairs) * sc.run.runs
    envs = f"{sc.run.runs} runs" if len(pairs) == 1 else (
        f"{E} runs ({len(pairs)} history pairs x {sc.run.runs})")
    h = max(max(p) for p in pairs)
    samples = samples_per_run(sc)
    what = (f"{envs} x {robot_capacity(sc)} robots x history {h}, {puck_capacity(sc)} pucks, "
            f"{samples} samples")
    problems = []
    if limit > 0 and fp.total > limit:
        top = sorted(fp.fields, key=lambda x: -x.nbytes)[:2]
        problems.append(
            f"needs {_gib(fp.total)} (Taichi fields {_gib(fp.world)}, most in "
            + " and ".join(f"{x.name} {_gib(x.nbytes)}" for x in top)
            + f"; host arrays {_gib(fp.host)}) for {what}; "
            + (f"this machine allows {_gib(limit)} ({MEMORY_SHARE:.0%} of "
               f"{_gib(physical_memory())})" if machine else f"the limit is {_gib(limit)}"))
    big = fp.oversized()
    if big:
        names = ", ".join(f"{x.name} {'x'.join(map(str, x.shape))} = {x.elements:.3g}"
                          for x in big)
        lead = "" if problems else f"for {what}, "
        problems.append(f"{lead}Taichi field(s) {names} elements exceed the 32-bit index "
                        f"limit of {TAICHI_MAX_ELEMENTS}")
    if fp.ticks > TAICHI_MAX_ELEMENTS:
        problems.append(f"run.duration / run.dt = {fp.ticks} ticks exceed the kernels' 32-bit "
                        f"tick counter ({TAICHI_MAX_ELEMENTS})")
    fixes = _remedies(sc, pairs, driver, limit)
    fix = ("reduce " + " or ".join(fixes)) if fixes else (
        "no one of controller.puck_history, run.runs, robots.count, pucks.count and "
        "run.duration alone is enough: reduce several")
    raise ScenarioError("; ".join(problems) + ": " + fix)

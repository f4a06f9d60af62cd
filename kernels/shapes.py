"""The shape plan of a world: its logical sizes and the capacities its fields are built with.

Taichi's offline cache keys a kernel also by the shapes of the fields it touches, so fields
sized by a scenario's exact counts would make every swarm size, duration or history length a
new set of kernels to compile. A world's fields are therefore sized by *size classes*
(:func:`size_class`): the robots, pucks and environments, the history buffers, the sample and
switch series and the grids' cells each get the smallest capacity of a fixed ladder that holds
them. The logical sizes (what the kernels loop over) are run-time parameters
(:mod:`lmms.kernels.params`), so the spare slots are never visited: a padded world computes
exactly what an unpadded one would, bit for bit, at the same cost per tick.

The ladder: powers of 4 up to 65 536 (so that nearby sizes share a class: 20 and 23 robots,
2 000 and 2 300), then powers of 2 (a large swarm wastes at most half its memory). History
buffers: 16 slots, then multiples of 64. :func:`plan` computes everything once per world.

The ladder starts high (:data:`MIN_ROBOTS`, :data:`MIN_PUCKS`, :data:`MIN_SAMPLES`, ...), and
a small world gets room for up to :data:`MAX_ENV_FLOOR` environments and grids of at least
:data:`MIN_GRID` cells a side: every small world of one code path (the paper's scenario with
1 to 16 runs, 3 to 60 robots, 5 to 250 pucks, histories up to 64, runs up to ~2 500 s at the
default cadences, arenas up to ~1 000 m^2) then runs on one engine, for about a megabyte of
fields. Why: each distinct engine costs seconds to load from the cache and tens of seconds
to compile, in every process that needs it (a test suite, a sweep's workers).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: above this capacity the ladder doubles instead of quadrupling
QUAD_MAX = 1 << 16

#: the smallest capacities (module docstring): robot slots, puck slots, history width (of a
#: small world), samples and switch windows
MIN_ROBOTS = 64
MIN_PUCKS = 256
MIN_HISTORY = 64
MIN_SAMPLES = 256
MIN_WINDOWS = 64
#: a small swarm (at most SMALL_WORLD / MIN_ENVS = 1 024 robot slots) gets MIN_HISTORY-entry
#: histories, and room for more environments than it asks for while the environments' robot
#: slots stay within SMALL_WORLD (at most MAX_ENV_FLOOR: 16 for up to 256 robot slots, 4 for
#: up to 1 024)
MIN_ENVS = 4
SMALL_WORLD = 4096
MAX_ENV_FLOOR = 16
#: grids (puck, overflow and robot grid) have at least this many cells a side
MIN_GRID = 32
#: the overflow list holds at least this many pucks (its logical length, ``OL``, may be
#: shorter: a world asked for a shorter list, as tests do, runs on the same engine)
MIN_OVERFLOW = 64


def size_class(n: int, minimum: int = 16) -> int:
    """The capacity of ``n`` slots: the smallest of ``minimum`` * 4^k (up to
    :data:`QUAD_MAX`, then doubling) that is at least ``n``."""
    n = max(int(n), 1)
    c = max(int(minimum), 1)
    while c < n:
        c *= 4 if c < QUAD_MAX else 2
    return c


def history_class(h: int, minimum: int = 16) -> int:
    """Ring-buffer width for histories of up to ``h`` entries: ``minimum`` (16, or
    :data:`MIN_HISTORY` for a small swarm), then multiples of 64."""
    h = max(int(h), 1)
    return int(minimum) if h <= minimum else 64 * math.ceil(h / 64)


def env_class(n_envs: int, robot_capacity: int) -> int:
    """Capacity for ``n_envs`` environments of ``robot_capacity`` robot slots each: the
    ladder from 1, raised (by the ladder's steps, up to :data:`MAX_ENV_FLOOR`) while the
    environments' robot slots stay within :data:`SMALL_WORLD`: 16 for a swarm of up to 256
    slots, 4 for up to 1 024; a large swarm's single run keeps one."""
    c = size_class(n_envs, 1)
    while c < MAX_ENV_FLOOR and 4 * c * int(robot_capacity) <= SMALL_WORLD:
        c *= 4
    return c


def grid_class(g: int) -> int:
    """Cells along a grid's side: a power of two, at least :data:`MIN_GRID`."""
    c = MIN_GRID
    while c < g:
        c *= 2
    return c


@dataclass(frozen=True)
class Sizes:
    """Logical sizes (what the kernels loop over) or capacities (what fields hold) of a
    world: environments ``E``, robot slots ``N``, puck slots ``P``, history widths ``HP`` and
    ``HR``, samples ``S``, switch windows ``W``, puck-grid side ``G``, robot-grid side ``RG``,
    overflow-grid side ``OG``, overflow list ``OL`` and claims list ``CL``; the wall grid
    (:mod:`lmms.arena`): capsules ``WC``, binned entries ``WL``, cells along a side ``WG``
    (all 1 for the paper's empty circle, which has none); puck sources: source slots
    ``SRC`` and polygon edges ``SE`` (1 each without walls or sources), and the region
    buckets of the per-region robot counts ``REG`` (the source slots and one for robots in
    no source's region; 1 without walls)."""

    E: int
    N: int
    P: int
    HP: int
    HR: int
    S: int
    W: int
    G: int
    RG: int
    OG: int
    OL: int
    CL: int
    WC: int = 1
    WL: int = 1
    WG: int = 1
    SRC: int = 1
    SE: int = 1
    REG: int = 1


@dataclass(frozen=True)
class ShapePlan:
    """The logical sizes of one world (``size``), the capacities of its fields (``cap``),
    and the grids' cell sizes in metres (run-time numbers, from the logical counts)."""

    size: Sizes
    cap: Sizes
    cell: float
    rcell: float
    #: the wall grid's cell size, m (1 without walls)
    wcell: float = 1.0

    @property
    def padded(self) -> bool:
        """Does any field hold more slots than the world uses?"""
        return self.size != self.cap


#: puck cells per overflow-grid cell, along each axis (:mod:`lmms.kernels.grids`)
OVERFLOW_FACTOR = 4
#: robot-grid sides are multiples of this (tiles of the spatial sort)
TILE = 8


def puck_cell(camera_range: float, area: float, pucks: int) -> float:
    """Puck-grid cell size, m: about one puck per cell, never finer than a quarter of the
    camera range."""
    return float(max(camera_range / 4.0, math.sqrt(area / max(pucks, 1))))


def robot_cell(nb_r: float, radius: float, area: float, robots: int) -> float:
    """Robot-grid cell size, m: at least twice the neighbour reach (plus a rounding margin),
    so the 2 x 2 cells of a point's quadrant hold every robot within reach."""
    return float(max(2.0 * (nb_r + 0.005 + 1e-5 * radius), math.sqrt(area / (4.0 * max(robots,
                                                                                       1)))))


def _grid_sides(radius, cell, rcell):
    G = int(math.ceil(2.0 * radius / cell))
    RG = int(math.ceil(2.0 * radius / rcell / TILE)) * TILE
    return G, RG, (G + OVERFLOW_FACTOR - 1) // OVERFLOW_FACTOR


def plan(*, n_envs: int, robots: int, pucks: int, puck_history: int, robot_history: int,
         samples: int, windows: int, radius: float, area: float, camera_range: float,
         nb_r: float, overflow_min: int, exact: bool = False,
         walls: tuple[int, int, int, float] = (1, 1, 1, 1.0),
         sources: tuple[int, int] | None = None) -> ShapePlan:
    """The shape plan of a world of ``n_envs`` environments with ``robots`` robot slots and
    ``pucks`` puck slots (capacities for perturbations included), the largest history
    lengths, ``samples`` samples and ``windows`` switch windows, in a circular arena of
    ``radius`` m and ``area`` m^2, camera range and neighbour reach ``nb_r`` in m.
    ``exact``: capacities equal to the logical sizes (no padding; the tests compare a padded
    world with it). ``walls``: (capsules, binned entries, wall-grid side, its cell size m)
    (:func:`wall_sizes`). ``sources``: (puck sources, their polygon edges) of a world
    with walls (:func:`source_sizes`), None without: every world with walls gets
    :data:`lmms.arena.MAX_SOURCES` source slots and at least 64 edge slots, so that adding
    sources to an arena compiles nothing new."""
    from lmms.arena import MAX_SOURCES

    E, N, P = int(n_envs), int(robots), int(pucks)
    WC, WL, WG, wcell = walls
    cell = puck_cell(camera_range, area, P)
    rcell = robot_cell(nb_r, radius, area, N)
    G, RG, OG = _grid_sides(radius, cell, rcell)
    size = Sizes(E=E, N=N, P=P, HP=int(puck_history), HR=int(robot_history), S=int(samples),
                 W=int(windows), G=G, RG=RG, OG=OG, OL=max(int(overflow_min), P // 32),
                 CL=max(1, min(N, P)), WC=WC, WL=WL, WG=WG,
                 SRC=max(1, sources[0]) if sources else 1,
                 SE=max(1, sources[1]) if sources else 1,
                 REG=max(1, sources[0]) + 1 if sources else 1)
    if exact:
        return ShapePlan(size=size, cap=size, cell=cell, rcell=rcell, wcell=wcell)
    Nc, Pc = size_class(N, MIN_ROBOTS), size_class(P, MIN_PUCKS)
    # the grids' capacities follow the robot and puck classes (the cells a class's smallest
    # cell size needs), so that nearby counts share them too; they hold the logical grids
    # because finer cells (more pucks or robots) never mean fewer of them
    Gc, RGc, _ = _grid_sides(radius, puck_cell(camera_range, area, Pc),
                             robot_cell(nb_r, radius, area, Nc))
    Gc = grid_class(max(Gc, G))
    RGc = grid_class(max(RGc, RG))
    Ec = env_class(E, Nc)
    # a large swarm keeps 16-entry buffers for short histories (2 x 48 bytes a robot less)
    hmin = MIN_HISTORY if MIN_ENVS * Nc <= SMALL_WORLD else 16
    cap = Sizes(E=Ec, N=Nc, P=Pc, HP=history_class(size.HP, hmin),
                HR=history_class(size.HR, hmin), S=size_class(size.S, MIN_SAMPLES),
                W=size_class(size.W, MIN_WINDOWS),
                G=Gc, RG=RGc, OG=(Gc + OVERFLOW_FACTOR - 1) // OVERFLOW_FACTOR,
                OL=max(MIN_OVERFLOW, int(overflow_min), Pc // 32), CL=max(1, min(Nc, Pc)),
                WC=size_class(WC, 1), WL=size_class(WL, 1), WG=grid_class(WG) if WG > 1 else 1,
                SRC=MAX_SOURCES if sources else 1,
                SE=size_class(size.SE, 64) if sources else 1,
                REG=MAX_SOURCES + 1 if sources else 1)
    return ShapePlan(size=size, cap=cap, cell=cell, rcell=rcell, wcell=wcell)


def neighbour_reach(sonar_range: float, robot_radius: float, max_speed: float,
                    dt: float) -> float:
    """Neighbour-list and robot-grid reach, m: the sonar's reach, or the farthest two bodies
    can close in one tick, plus a millimetre."""
    return max(sonar_range + 2 * robot_radius, 2 * robot_radius + 2 * max_speed * dt) + 1e-3


def series_lengths(duration: float, dt: float, sample_interval: float,
                   switch_window: float) -> tuple[int, int, int, int]:
    """(ticks per sample, ticks per switch window, samples including t = 0, switch windows)
    of a run."""
    per_sample = int(round(sample_interval / dt))
    per_window = int(round(switch_window / dt))
    ticks = int(round(duration / dt))
    return per_sample, per_window, ticks // per_sample + 1, max(1, ticks // per_window)


def wall_reach(sc) -> float:
    """The farthest from a query point (m) at which a wall or obstacle surface can matter
    to a point query of the kernels: a sonar echo (sonar range from the body surface), a
    collision (a body radius plus a step), a respawned puck's clearance; plus a centimetre
    for rounding. Capsules are binned into every wall-grid cell within this of them."""
    rr = 0.5 * float(sc.robots.diameter)
    return max(float(sc.sensors.sonar_range) + rr, rr + float(sc.robots.max_speed)
               * float(sc.run.dt), max(0.5 * float(sc.pucks.diameter),
                                       float(sc.pucks.wall_clearance))) + 0.01


def wall_grid(sc):
    """The arena's capsules binned for the kernels (:func:`lmms.arena.bin_walls`), or None
    for the paper's empty circle."""
    from lmms import arena

    if not has_walls(sc):
        return None
    return arena.walls_grid(sc.arena, wall_reach(sc))


def has_walls(sc) -> bool:
    """Does the world compile the wall code (the kernels' ``walls_on``): anything but the
    paper's empty circle with uniform respawn (obstacles, another outline, puck sources)?"""
    return not sc.arena.is_default or bool(sc.pucks.sources)


def source_sizes(sc) -> tuple[int, int] | None:
    """(puck sources, their polygon edges) of a world with walls, None without."""
    if not has_walls(sc):
        return None
    from lmms import arena

    edges = sum(len(arena.source_region(src, sc.arena).edges) for src in sc.pucks.sources)
    return (len(sc.pucks.sources), edges)


def wall_sizes(sc) -> tuple[int, int, int, float]:
    """(capsules, binned entries, wall-grid side, cell size m) of the scenario's arena:
    (1, 1, 1, 1.0) for the paper's empty circle."""
    wg = wall_grid(sc)
    if wg is None:
        return (1, 1, 1, 1.0)
    return (max(1, int(wg.n_caps)), max(1, len(wg.idx)), wg.G, wg.cell)


def world_plan(sc, n_envs: int, puck_history: int, robot_history: int,
               robot_capacity: int | None = None, puck_capacity: int | None = None, *,
               overflow_min: int = 64, exact: bool = False) -> ShapePlan:
    """The shape plan of a world of ``n_envs`` environments of scenario ``sc`` with these
    longest histories and robot / puck slots (default and minimum: the scenario's counts):
    what :class:`lmms.kernels.world.World` builds, and what the memory guard counts."""
    run, rb = sc.run, sc.robots
    rr = 0.5 * float(rb.diameter)
    nb_r = neighbour_reach(float(sc.sensors.sonar_range), rr, float(rb.max_speed),
                           float(run.dt))
    _, _, samples, windows = series_lengths(float(run.duration), float(run.dt),
                                            float(run.sample_interval),
                                            float(run.switch_window))
    return plan(n_envs=n_envs, robots=max(int(rb.count), int(robot_capacity or 0)),
                pucks=max(int(sc.pucks.count), int(puck_capacity or 0)),
                puck_history=puck_history, robot_history=robot_history, samples=samples,
                windows=windows, radius=float(sc.arena.radius),
                area=float(sc.arena.floor_area), camera_range=float(sc.sensors.camera_range),
                nb_r=nb_r, overflow_min=overflow_min, exact=exact, walls=wall_sizes(sc),
                sources=source_sizes(sc))

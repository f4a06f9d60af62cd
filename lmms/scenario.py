"""The scenario: every parameter of one experiment, as plain dataclasses.

A :class:`Scenario` is the single specification that all three levels of model (embodied
Taichi kernels, SimPy stochastic model, scipy rate equations) read. Every number the paper
(Jones & Mataric, IROS 2003) gives is a default here; every choice the paper leaves open is a
field, listed in the documentation's assumptions table (docs/explanation/assumptions.md).

The optional ``[model]`` section (:class:`ModelConfig`) holds the observation model of the
two well-mixed levels as measured by ``lmms calibrate``; unset fields (all, by default) are
derived from the geometry and are not written to TOML.

Units: metres, seconds. Angles are given in degrees at this surface (fields ending in
``_deg``) because that is how people write them in TOML; the kernels convert to radians.
"""

from __future__ import annotations

import difflib
import functools
import math
import numbers
import os
import re
import types
import typing
from collections.abc import Mapping
from copy import deepcopy
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass
from typing import Any

from lmms import arena as arena_geometry
from lmms import rule as rule_registry
from lmms.io import atomic_write

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    import tomli as tomllib


@dataclass
class ObstacleConfig:
    """One ``[[arena.obstacles]]`` table: a disc, a rectangle or a wall segment (m, degrees).

    A disc (``kind = "disc"``): centre ``x``, ``y`` and ``radius``. A rectangle: centre
    ``x``, ``y``, ``width`` (along x before rotation), ``height`` and ``angle_deg``
    (counter-clockwise). A wall: from ``start`` to ``end`` ([x, y] each), ``thickness``
    across (its ends are rounded: a capsule). Obstacles are solid: no robot or puck enters
    them, sonar echoes from them and they block the camera's line of sight."""

    #: "disc", "rectangle" or "wall".
    kind: str = "disc"
    #: Centre of a disc or rectangle, m.
    x: float = 0.0
    y: float = 0.0
    #: Disc radius, m.
    radius: float = 0.5
    #: Rectangle sides, m, and its rotation, degrees counter-clockwise.
    width: float = 1.0
    height: float = 1.0
    angle_deg: float = 0.0
    #: Wall end points [x, y], m, and its thickness, m (0: an ideal thin wall).
    start: list[float] = field(default_factory=lambda: [0.0, 0.0])
    end: list[float] = field(default_factory=lambda: [1.0, 0.0])
    thickness: float = 0.1


@dataclass
class ArenaConfig:
    """The arena (paper: "circular", area about 315 m^2): its outline and its obstacles.

    ``shape = "circle"`` (default, the paper's: centred on the origin, of ``area``),
    ``"rectangle"`` (``width`` x ``height``, centred on the origin), ``"polygon"``
    (``vertices``, a simple polygon, in order) or ``"map"`` (a floor plan image, ``map``, of
    ``map_resolution`` m a pixel: a Stage-style bitmap whose dark pixels are walls).
    ``obstacles``: discs, rectangles and walls inside it (:class:`ObstacleConfig`).
    Geometry is data the kernels read (:mod:`lmms.arena`), so a new arena compiles nothing
    new."""

    #: Floor area of the circle in m^2; the radius follows from it (315 m^2 -> 10.01 m).
    area: float = 315.0
    #: "circle", "rectangle", "polygon" or "map".
    shape: str = "circle"
    #: Rectangle arena sides (x, y), m.
    width: float = 20.0
    height: float = 15.75
    #: Polygon arena corners [[x, y], ...], m, in order (either sense), no edges crossing.
    vertices: list[list[float]] = field(default_factory=list)
    #: Floor plan image (PNG; with ``shape = "map"``): dark pixels are walls, light ones
    #: floor; the image, centred on the origin, is the arena's outline. A relative path is
    #: relative to the scenario file (made absolute when the file is read).
    map: str = ""
    #: Size of a floor plan's pixel, m (with ``shape = "map"``).
    map_resolution: float = 0.05
    #: Obstacles inside the arena (``[[arena.obstacles]]`` tables).
    obstacles: list[ObstacleConfig] = field(default_factory=list)

    @property
    def radius(self) -> float:
        """Radius of the circular arena in metres; for a rectangle or polygon, the radius of
        the smallest disc around the origin that holds it (the grids' extent)."""
        if self.shape == "circle":
            return math.sqrt(self.area / math.pi)
        return arena_geometry.build(self).bound

    @property
    def is_default(self) -> bool:
        """The paper's empty circle (the kernels compile no wall code for it)?"""
        return self.shape == "circle" and not self.obstacles

    @property
    def floor_area(self) -> float:
        """Floor area in m^2: the shape's, less the obstacles'."""
        if self.is_default:
            return self.area
        return arena_geometry.build(self).area


@dataclass
class SourceConfig:
    """One ``[[pucks.sources]]`` table: a region of the floor where ``count`` pucks lie and
    respawn, with its own puck-type shares (m, degrees).

    ``shape = "rectangle"``: centre ``x``, ``y``, ``width`` (along x before rotation), ``height``,
    ``angle_deg`` (counter-clockwise); ``"disc"``: centre ``x``, ``y`` and ``radius``;
    ``"polygon"``: ``vertices`` (a simple polygon, in order); ``"colour"``: the pixels of the floor
    plan (``arena.map``) of ``colour`` (coloured pixels are floor). Only the region's free floor
    counts: its pucks are placed, and respawn, inside it where every wall and obstacle is at least
    the pucks' clearance away (and inside the circle's wall clearance in the paper's arena). Why:
    patchy worlds (red pucks in one room, green in another) test whether the robots' local histories
    still track the global shares."""

    #: The source's name (distinct, non-empty): what ``source`` of a ``puck_fractions``
    #: event and the results call it.
    name: str = ""
    #: "rectangle", "disc", "polygon" or "colour".
    shape: str = "rectangle"
    #: Centre of a rectangle or disc, m.
    x: float = 0.0
    y: float = 0.0
    #: Rectangle sides, m, and its rotation, degrees counter-clockwise.
    width: float = 1.0
    height: float = 1.0
    angle_deg: float = 0.0
    #: Disc radius, m.
    radius: float = 1.0
    #: Polygon corners [[x, y], ...], m, in order, no edges crossing.
    vertices: list[list[float]] = field(default_factory=list)
    #: ``shape = "colour"``: the floor plan's (``arena.map``) pixels of this colour
    #: ("#rrggbb" or a colour name, compared at 8 bits a channel) form the region.
    colour: str = ""
    #: Pucks of this source (>= 1); the sources' counts add up to ``pucks.count``.
    count: int = 1
    #: Share of this source's pucks of each type at t = 0 (one per task). Empty (default):
    #: ``tasks.initial_puck_fractions``.
    fractions: list[float] = field(default_factory=list)


@dataclass
class RobotsConfig:
    """The robots: Pioneer 2DX-like differential-drive bodies."""

    #: Number of robots (paper: 20).
    count: int = 20
    #: Body diameter in metres (paper: "approximately 30 cm").
    diameter: float = 0.30
    #: Forward speed when wandering or servoing, m/s (assumption: the paper gives none).
    cruise_speed: float = 0.3
    #: Upper bound on forward speed, m/s (Stage's Pioneer bound).
    max_speed: float = 0.5
    #: Upper bound on turn rate, degrees/s (Stage's Pioneer bound).
    max_turn_rate_deg: float = 90.0
    #: Share of robots that start foraging the first task (assumption: the paper does not say;
    #: an even split). The count is rounded to the nearest integer.
    initial_fractions: list[float] = field(default_factory=lambda: [0.5, 0.5])


@dataclass
class PucksConfig:
    """The pucks to forage."""

    #: Number of pucks, all types together (paper: 50); constant through a run.
    count: int = 50
    #: Puck diameter in metres (paper: 8 cm).
    diameter: float = 0.08
    #: Pucks are placed (at the start and at every respawn) at least this far from the wall,
    #: metres (assumption; paper: "a random location", with the aim of a constant puck
    #: density). Robots avoid walls within ``sensors.sonar_range`` and Avoiding outranks
    #: Grasping, so a puck closer to the wall than about sonar range + robot radius is never
    #: taken: with 0 nearly all pucks end up there within ~1 000 s and foraging stops. The
    #: default, sonar range + robot diameter (1.3 m), keeps every puck reachable.
    wall_clearance: float = 1.3
    #: Puck sources by region (``[[pucks.sources]]`` tables, :class:`SourceConfig`): each
    #: holds its own pucks, which respawn inside it. Empty (default): the paper's uniform
    #: respawn anywhere on the free floor.
    sources: list[SourceConfig] = field(default_factory=list)


@dataclass
class TasksConfig:
    """The concurrent tasks: one puck type (colour) per task."""

    #: Task / puck-type names, in index order: K >= 2 of them (paper: two, red and green). The
    #: transition rule generalises Eq. 1-2 to K tasks (:mod:`lmms.rule`).
    names: list[str] = field(default_factory=lambda: ["red", "green"])
    #: Share of pucks of each type at t = 0 (paper: 30 % red).
    initial_puck_fractions: list[float] = field(default_factory=lambda: [0.3, 0.7])
    #: Weight (reward or cost) of foraging each type, K positive numbers; the rule aims at the
    #: target division T_i = w_i P_i / sum_k w_k P_k of the puck shares P (lmms.rule). Empty
    #: (default): all 1, T = P, the paper's rule.
    weights: list[float] = field(default_factory=list)
    #: Colour of each task in figures (matplotlib colour names or "#rrggbb"). Empty
    #: (default): :data:`DEFAULT_TASK_COLOURS` in order.
    colours: list[str] = field(default_factory=list)

    def task_weights(self) -> list[float]:
        """The K weights in force (all 1.0 when ``weights`` is empty)."""
        return [float(w) for w in self.weights] if self.weights else [1.0] * len(self.names)

    def task_colours(self) -> list[str]:
        """The K figure colours in force (``colours``, else the defaults, cycled)."""
        if self.colours:
            return list(self.colours)
        return [DEFAULT_TASK_COLOURS[i % len(DEFAULT_TASK_COLOURS)]
                for i in range(len(self.names))]


#: Figure colours of tasks 0, 1, 2, ... when ``tasks.colours`` is empty (cycled past the last).
DEFAULT_TASK_COLOURS: tuple[str, ...] = ("tab:red", "tab:green", "tab:blue", "tab:orange",
                                         "tab:purple", "tab:brown", "tab:pink", "tab:olive")


@dataclass
class SensorsConfig:
    """Sonar ring, colour camera and gripper break-beam."""

    #: Number of sonar transducers (paper: 8, evenly spaced over the front 180 degrees).
    sonar_count: int = 8
    #: Angular span covered by the sonar ring, degrees (paper: front 180).
    sonar_fov_deg: float = 180.0
    #: Obstacle-detection distance, metres from the robot's body surface (paper: 1 m).
    sonar_range: float = 1.0
    #: Camera field of view, degrees, centred on the heading (paper: 60, i.e. +-30).
    camera_fov_deg: float = 60.0
    #: Camera range, metres from the robot's centre to the object's centre (paper: ~5 m).
    camera_range: float = 5.0
    #: Depth of the gripper's jaws in front of the body, metres (assumption).
    gripper_depth: float = 0.10
    #: Width between the gripper's jaws, metres (assumption: twice the puck diameter).
    gripper_width: float = 0.16
    # -- noisy sensing (paper: perfect sensors; the defaults reproduce them exactly). The
    # camera fields below act on the *observations* (what goes into the histories every
    # ``controller.observation_distance``), not on visual servoing, which keeps the ideal cone.
    #: Probability that an object (puck or robot beacon) inside the camera cone is recorded at
    #: all at an observation, independently per object and observation (paper: 1).
    camera_detect_probability: float = 1.0
    #: Probability that a recorded object's colour is reported as another type: uniformly one
    #: of the other K - 1 types (K = 2: the other one), independently per object and
    #: observation (paper: 0).
    camera_misclassify_probability: float = 0.0
    #: Multiplicative odometry noise s (paper: 0). At each observation the robot draws
    #: z ~ U(-sqrt 3, sqrt 3) (mean 0, variance 1); until its next observation its odometer
    #: counts every metre moved as 1 + s*z metres, so the next observation comes after a true
    #: distance of observation_distance / (1 + s*z). One draw per interval, not per tick:
    #: independent per-tick errors would average out over a 2-m interval and depend on
    #: run.dt. Must be < 1/sqrt(3) (0.577) so the odometer never runs backwards.
    odometry_noise: float = 0.0
    #: Occlusion at observations by robot bodies (discs of robots.diameter, moving or
    #: stopped): "none" (paper's ideal camera: it sees through robots); "centre": an object is
    #: not recorded when a body covers the line of sight from the observer's centre to the
    #: object's centre (for one body: when it covers at least half the object's apparent
    #: width); "full": only when bodies cover all three lines of sight, to its centre and to
    #: the two ends of its apparent width (the points one object radius to either side,
    #: across the line of sight), so that an object showing at its centre or either end is
    #: recorded, as a ray-traced blob finder (Stage's) records any object one ray reaches.
    camera_occlusion: str = "none"
    #: With occlusion on: pucks, too, hide the pucks behind them (8-cm pucks on the floor
    #: never hide a robot's beacon). False: only robot bodies occlude.
    camera_pucks_occlude: bool = False
    #: Range falloff at observations: an object's detection probability is 1 up to
    #: camera_near_range metres (centre to centre) and falls to camera_far_detect_probability
    #: at camera_range, as camera_falloff says; it multiplies camera_detect_probability.
    #: With camera_far_detect_probability = 1 (default) there is no falloff.
    camera_near_range: float = 2.0
    #: Detection probability of an object at camera_range (paper: 1, no falloff).
    camera_far_detect_probability: float = 1.0
    #: Shape of the falloff between camera_near_range (n) and camera_range (R) at distance d:
    #: "linear" in d, or "apparent_size": linear in the object's apparent size 1/d, i.e. the
    #: fraction (1 - n/d) / (1 - n/R) of the way from 1 to the far probability.
    camera_falloff: str = "linear"


@dataclass
class ControllerConfig:
    """The behaviour-based controller and the division-of-labour mechanism."""

    #: Length of the puck history, MAX-PUCK-HISTORY (paper: 10, 30, 50, 100).
    puck_history: int = 10
    #: Length of the robot history, MAX-ROBOT-HISTORY (paper: equal to the puck history).
    robot_history: int = 10
    #: Odometry distance between observations, metres (paper: 2 m).
    observation_distance: float = 2.0
    #: Wandering: the straight stretch lasts U(min, max) seconds (assumption).
    wander_straight_min: float = 2.0
    wander_straight_max: float = 10.0
    #: Wandering: the arc lasts U(min, max) seconds (assumption).
    wander_turn_min: float = 1.0
    wander_turn_max: float = 3.0
    #: Wandering: the arc's turn rate magnitude is U(min, max) degrees/s, left or right with
    #: equal probability (assumption).
    wander_turn_rate_min_deg: float = 20.0
    wander_turn_rate_max_deg: float = 60.0
    #: Visual servoing: turn rate = gain * bearing to the puck (1/s), clamped to the bound.
    servo_gain: float = 2.0
    #: Avoiding: turn-in-place rate, degrees/s, away from the side of the nearest echo.
    avoid_turn_rate_deg: float = 90.0
    #: Grasping takes any puck in the jaws, whatever its colour (paper Table I: the
    #: break-beam alone activates Grasping). False: wrong-colour pucks are ignored.
    grasp_any_type: bool = True
    #: Decision function of the transition rule, a name in the registry of :mod:`lmms.rule`:
    #: "jones2003" (paper Eq. 1-2), "linear", "threshold", or one added with
    #: ``lmms.rule.register_rule``.
    rule: str = "jones2003"


@dataclass
class ProportionChange:
    """At ``time`` seconds the puck-type shares become ``puck_fractions``.

    The fewest pucks needed to reach the new counts are recoloured, chosen uniformly at
    random among the pucks of the types in surplus (assumption: the paper does not say how).
    With puck sources (``pucks.sources``), ``source`` names the one source whose shares
    change; unset, every source's shares become ``puck_fractions``.
    """

    time: float
    puck_fractions: list[float]
    source: str | None = None


#: ``FailRobots.mode`` values: the robot halts where it is (its beacon dark, still a sonar echo
#: and an obstacle), or leaves the arena.
FAIL_MODES = ("stop", "remove")
#: ``AddRobots.task`` value meaning: each new robot's task drawn uniformly among the tasks.
RANDOM_TASK = "random"


@dataclass
class FailRobots:
    """At ``time`` seconds some alive robots fail (the paper's "individual robot failure").

    Exactly one of ``fraction`` (of the alive robots, in (0, 1], rounded half up to a whole
    number of robots) and ``count`` is set. The robots are drawn uniformly at random among
    the alive ones, or among those foraging ``task`` (a name in ``tasks.names``) when given;
    when fewer are on that task than ``count``, all of them fail. ``mode``: "stop" (halts
    where it is, beacon dark so no camera sees it, still a sonar echo and an obstacle) or
    "remove" (leaves the arena).
    """

    time: float
    fraction: float | None = None
    count: int | None = None
    task: str | None = None
    mode: str = "stop"

    def how_many(self, eligible: int) -> int:
        """Robots that fail when ``eligible`` robots can (alive, on ``task`` if set)."""
        if self.count is not None:
            return min(int(self.count), eligible)
        return min(eligible, math.floor(float(self.fraction) * eligible + 0.5))


@dataclass
class AddRobots:
    """At ``time`` seconds ``count`` new robots join at uniformly random free spots, with
    empty histories and a uniform heading, foraging ``task`` (a name in ``tasks.names``) or,
    with ``"random"``, a task drawn uniformly for each."""

    time: float
    count: int
    task: str = RANDOM_TASK


@dataclass
class SetPuckCount:
    """At ``time`` seconds the number of pucks (all types) becomes ``count``: the type counts
    nearest to the puck shares in force (largest remainder); surplus pucks of a type are removed
    at random, missing ones placed at random free spots.

    With puck sources (``pucks.sources``): ``source`` names the one source whose count
    becomes ``count`` (inside its region, at its shares in force); unset, ``count`` is the new
    total, split over the sources in proportion to their counts in force (largest remainder:
    :func:`source_counts_in_force`)."""

    time: float
    count: int
    source: str | None = None


#: One schedule event: a change of puck shares, a failure, new robots or a new puck count.
Event = ProportionChange | FailRobots | AddRobots | SetPuckCount
#: The TOML key of each event's action (``[[schedule.events]]`` holds ``time`` and one of them).
EVENT_ACTIONS: dict[type, str] = {ProportionChange: "puck_fractions", FailRobots: "fail",
                                  AddRobots: "add", SetPuckCount: "pucks"}


@dataclass
class ScheduleConfig:
    """Perturbations over a run (paper: 30 % -> 80 % -> 50 % red), in time order: changes of
    the puck shares, robot failures and additions, and changes of the puck count."""

    events: list[Event] = field(
        default_factory=lambda: [
            ProportionChange(10000.0, [0.8, 0.2]),
            ProportionChange(20000.0, [0.5, 0.5]),
        ]
    )


@dataclass
class RunConfig:
    """How long and how finely to simulate, and on what."""

    #: Simulated seconds per run (paper: 30 000).
    duration: float = 30000.0
    #: Physics tick, seconds (Stage's default 100 ms).
    dt: float = 0.1
    #: Metrics are sampled every this many seconds.
    sample_interval: float = 10.0
    #: State switches are summed over windows of this length, seconds (paper Fig. 2: 50 s).
    switch_window: float = 50.0
    #: Independent runs (paper: 30).
    runs: int = 30
    #: Master seed; every random draw is a hash of (seed, run, entity, tick, purpose).
    seed: int = 0
    #: Taichi backend: "cpu" or "gpu".
    backend: str = "cpu"
    #: Kernel driver: "env" (environments in parallel, many ticks per launch) or "auto".
    driver: str = "auto"
    #: CPU threads for Taichi; 0 means all cores.
    threads: int = 0


@dataclass
class ModelConfig:
    """What one observation of one robot looks like on average, for the two well-mixed levels
    (the stochastic ``models/des.py`` and the macroscopic ``models/ode.py``); the embodied
    level ignores it (it has real cameras).

    Every field is optional: ``None`` (left out of the TOML) means "derive from the geometry"
    (:meth:`lmms.models.common.ObservationModel.from_scenario`: the 2-m odometry trigger at
    cruise speed, the camera cone's mean area inside the arena times the puck and robot
    densities; ``interval_cv`` :data:`~lmms.models.common.DEFAULT_INTERVAL_CV`).
    ``lmms calibrate`` (:func:`lmms.studies.calibrate.calibrate`) fills the measured ones from a
    short embodied simulation.
    """

    #: Mean time between two observations of one robot, seconds (> 0).
    interval_mean: float | None = None
    #: Coefficient of variation (std / mean) of that time (>= 0; 0 = periodic).
    interval_cv: float | None = None
    #: Mean number of pucks seen per observation (>= 0).
    pucks_mean: float | None = None
    #: Mean number of other robots seen per observation (>= 0).
    robots_mean: float | None = None
    #: Task-conditional sightings (``lmms calibrate``; the three together or none, which
    #: leaves the plain well-mixed model): pucks of a type the observer does not forage seen
    #: per observation, per unit share of that type (>= 0) ...
    pucks_other_rate: float | None = None
    #: ... the extra pucks of its own type it sees, beta in ``alpha q + beta (1 - exp(-alpha
    #: q))`` own-type pucks per observation at own-type share q (>= 0; servoing) ...
    pucks_own_extra: float | None = None
    #: ... and how much likelier a robot on the observer's own task is seen than one on
    #: another task, per robot (> 0; 1 = no bias).
    robots_own_bias: float | None = None
    #: With them, optional: the correlation of two successive puck (robot) history entries
    #: (the same object seen in successive observations, patches of one colour), in [0, 1);
    #: unset = 0 ...
    pucks_repeat: float | None = None
    robots_repeat: float | None = None
    #: ... and how that correlation decays: entries k apart are correlated repeat * decay^(k-1)
    #: (in [0, 1); unset: decay = repeat, each entry repeating the one before w.p. repeat).
    pucks_repeat_decay: float | None = None
    robots_repeat_decay: float | None = None

    def is_empty(self) -> bool:
        """True when every field is ``None`` (nothing calibrated: all from geometry)."""
        return all(getattr(self, f.name) is None for f in fields(self))


@dataclass
class Scenario:
    """One experiment: world, robots, controller, schedule and run settings, and (optional)
    the calibrated observation model of the well-mixed levels."""

    arena: ArenaConfig = field(default_factory=ArenaConfig)
    robots: RobotsConfig = field(default_factory=RobotsConfig)
    pucks: PucksConfig = field(default_factory=PucksConfig)
    tasks: TasksConfig = field(default_factory=TasksConfig)
    sensors: SensorsConfig = field(default_factory=SensorsConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    run: RunConfig = field(default_factory=RunConfig)
    model: ModelConfig = field(default_factory=ModelConfig)

    @classmethod
    def paper(cls, history: int = 10) -> Scenario:
        """The Jones & Mataric (2003) concurrent-foraging experiment.

        ``history`` sets both MAX-PUCK-HISTORY and MAX-ROBOT-HISTORY (the paper uses 10, 30,
        50 and 100, always equal).
        """
        sc = cls()
        sc.controller.puck_history = history
        sc.controller.robot_history = history
        return sc

    @property
    def n_tasks(self) -> int:
        """Number of task types K."""
        return len(self.tasks.names)

    def copy(self) -> Scenario:
        """A deep copy: changing the copy (its lists included) never changes this scenario."""
        return deepcopy(self)

    def with_run(self, runs: int | None = None, seed: int | None = None,
                 threads: int | None = None) -> Scenario:
        """A copy with ``run.runs``, ``run.seed`` and ``run.threads`` set where given (None:
        keep the scenario's), unchecked: :func:`validate` the result."""
        sc = self.copy()
        if runs is not None:
            sc.run.runs = runs
        if seed is not None:
            sc.run.seed = seed
        if threads is not None:
            sc.run.threads = threads
        return sc


# --------------------------------------------------------------------------------------------
# Errors, dict conversion and type checking
# --------------------------------------------------------------------------------------------


def one_line(text: object) -> str:
    """``str(text)`` with every character that is not printable escaped the way ``repr``
    escapes it (``\\n``, ``\\r``, ``\\x1c``, ``\\u2028``, ...), so that it prints as
    exactly one line whatever a user put into a key, a value or a file name."""
    return "".join(ch if ch.isprintable() else repr(ch)[1:-1] for ch in str(text))


class ScenarioError(ValueError):
    """Bad scenario input (a file, a dict, an override or a value out of range).

    The message is one line meant for users: it names the field (or file and line), the value
    and what is allowed. Line breaks and other unprintable characters that come from the input
    itself (a TOML key, a file name) are escaped (:func:`one_line`), so it stays one line.
    """

    def __init__(self, message: object = "") -> None:
        super().__init__(one_line(message))


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    """Resolved field types of a dataclass (annotations are strings under PEP 563)."""
    return typing.get_type_hints(cls)


def _sections() -> dict[str, type]:
    """Section name -> config dataclass, in the order of :class:`Scenario`'s fields."""
    return {f.name: _hints(Scenario)[f.name] for f in fields(Scenario)}


def _suggest(word: str, candidates: list[str]) -> str:
    """`` (did you mean 'x'?)`` for the closest candidate, or ``""`` when none is close."""
    close = difflib.get_close_matches(word, candidates, n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _unknown_section(name: str) -> ScenarioError:
    known = list(_sections())
    hint = _suggest(name, known) or f" (sections: {', '.join(known)})"
    return ScenarioError(f"unknown section {name!r}{hint}")


def _show(value: Any) -> str:
    """A value as the user wrote it: TOML spelling for booleans, else ``repr``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    return repr(value)


#: keys of issue 29 that are not built yet: refused with what to do instead
NOT_BUILT: dict[str, str] = {}


def _unknown_key(prefix: str, key: str, known: list[str]) -> ScenarioError:
    """Unknown ``prefix.key``; suggests a close key of the same table, else the same key in
    another section (``robots.puck_history`` -> ``controller.puck_history``). A key of
    :data:`NOT_BUILT` says so."""
    if f"{prefix}.{key}" in NOT_BUILT:
        return ScenarioError(NOT_BUILT[f"{prefix}.{key}"])
    close = difflib.get_close_matches(key, known, n=1)
    hint = f" (did you mean '{prefix}.{close[0]}'?)" if close else ""
    if not close and "." not in prefix and "[" not in prefix:
        for section, cls in _sections().items():
            if section != prefix and key in {f.name for f in fields(cls)}:
                hint = f" (did you mean '{section}.{key}'?)"
                break
    return ScenarioError(f"unknown key '{prefix}.{key}'{hint}")


def _scalar(value: Any, tp: type, name: str) -> Any:
    """Check one scalar against its field type; return it in canonical form (int -> float for
    float fields). Bools are never numbers; floats are never integers."""
    if tp is bool:
        if not isinstance(value, bool):
            raise ScenarioError(f"{name} must be true or false, got {_show(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, numbers.Integral):
            raise ScenarioError(f"{name} must be an integer, got {_show(value)}")
        return int(value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ScenarioError(f"{name} must be a number, got {_show(value)}")
        try:
            out = float(value)
        except OverflowError:
            out = math.inf
        if not math.isfinite(out):
            raise ScenarioError(f"{name} must be a finite number, got {_show(value)}")
        return out
    if tp is str:
        if not isinstance(value, str):
            raise ScenarioError(f"{name} must be a string, got {_show(value)}")
        return value
    raise TypeError(f"unsupported scenario field type {tp!r} for {name}")  # programming error


_KIND = {bool: "true/false values", int: "integers", float: "numbers", str: "strings"}


def _optional(tp: Any) -> Any:
    """``X`` for ``X | None`` (or ``Optional[X]``), else ``None``."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(tp)) == 2:
            return args[0]
    return None


def _value(value: Any, tp: Any, name: str) -> Any:
    """Check (and canonicalise) a scalar or a list of scalars from plain data. A field typed
    ``X | None`` also takes ``None`` (unset)."""
    inner = _optional(tp)
    if inner is not None:
        return None if value is None else _value(value, inner, name)
    if typing.get_origin(tp) is list:
        (item,) = typing.get_args(tp)
        if not isinstance(value, list):
            what = _KIND.get(item, "tables")
            raise ScenarioError(f"{name} must be a list of {what}, got {_show(value)}")
        if item == Event:
            return [_event(v, f"{name}[{i}]") for i, v in enumerate(value)]
        if is_dataclass(item):
            # each table starts from the record's defaults (an obstacle names what it needs)
            return [v if isinstance(v, item) else _record(v, item, f"{name}[{i}]", item())
                    for i, v in enumerate(value)]
        if typing.get_origin(item) is list:
            return [_value(v, item, f"{name}[{i}]") for i, v in enumerate(value)]
        return [_scalar(v, item, f"{name}[{i}]") for i, v in enumerate(value)]
    return _scalar(value, tp, name)


def _record(d: Any, cls: type, name: str, base: Any = None) -> Any:
    """Build a ``cls`` instance from a mapping; fields missing from ``d`` come from ``base``
    (a section's defaults) or, without one, must all be present."""
    if not isinstance(d, Mapping):
        raise ScenarioError(f"{name} must be a table, got {d!r}")
    hints = _hints(cls)
    names = [f.name for f in fields(cls)]
    for key in d:
        if key not in hints:
            raise _unknown_key(name, str(key), names)
    kwargs = {}
    for key in names:
        if key in d:
            kwargs[key] = _value(d[key], hints[key], f"{name}.{key}")
        elif base is not None:
            kwargs[key] = deepcopy(getattr(base, key))
        else:
            raise ScenarioError(f"{name} is missing the required key {key!r}")
    return cls(**kwargs)


def _event(d: Any, name: str) -> Event:
    """One ``[[schedule.events]]`` table: ``time`` and exactly one action key (TOML names in
    :data:`EVENT_ACTIONS`); ``puck_fractions`` is a list, the others are tables of the event
    class's fields other than ``time``."""
    if not isinstance(d, Mapping):
        raise ScenarioError(f"{name} must be a table, got {d!r}")
    actions = {key: cls for cls, key in EVENT_ACTIONS.items()}
    for key in d:
        if key not in ("time", "source") and key not in actions:
            raise _unknown_key(name, str(key), ["time", *actions, "source"])
    if "time" not in d:
        raise ScenarioError(f"{name} is missing the required key 'time'")
    time = _scalar(d["time"], float, f"{name}.time")
    try:
        return _event_action(d, name, time, actions)
    except ScenarioError as err:
        raise ScenarioError(f"{err} (event at t = {time!r} s)") from None


def _event_action(d: Mapping, name: str, time: float, actions: dict[str, type]) -> Event:
    """The event of :func:`_event` once its time is known."""
    given = [key for key in actions if key in d]
    if len(given) != 1:
        what = "no action" if not given else f"{len(given)} actions ({', '.join(given)})"
        raise ScenarioError(f"{name} has {what}: give exactly one of {', '.join(actions)}")
    key = given[0]
    cls = actions[key]
    source = _value(d.get("source"), str | None, f"{name}.source")
    if cls is ProportionChange:
        return ProportionChange(time, _value(d[key], list[float], f"{name}.{key}"), source)
    if source is not None and cls is not SetPuckCount:
        raise ScenarioError(f"{name}.source belongs to puck_fractions and pucks events (which "
                            f"source's shares or count change), not to {key} events")
    table, where = d[key], f"{name}.{key}"
    if not isinstance(table, Mapping):
        raise ScenarioError(f"{where} must be a table, e.g. {{ count = 5 }}, got {_show(table)}")
    hints = _hints(cls)
    names = [f.name for f in fields(cls) if f.name not in ("time", "source")]
    for k in table:
        if k not in names:
            raise _unknown_key(where, str(k), names)
    kwargs = {k: _value(table[k], hints[k], f"{where}.{k}") for k in names if k in table}
    for f in fields(cls):
        if f.name != "time" and f.name not in kwargs and f.default is MISSING:
            raise ScenarioError(f"{where} is missing the required key {f.name!r}")
    if cls is SetPuckCount:
        kwargs["source"] = source
    return cls(time=time, **kwargs)


def _event_dict(ev: Event) -> dict[str, Any]:
    """One event as plain data, the way a ``[[schedule.events]]`` table holds it (unset
    optional fields left out)."""
    key = EVENT_ACTIONS[type(ev)]
    if isinstance(ev, ProportionChange):
        out = {"time": ev.time, key: list(ev.puck_fractions)}
        if ev.source is not None:
            out["source"] = ev.source
        return out
    body = {f.name: getattr(ev, f.name) for f in fields(ev)
            if f.name not in ("time", "source") and getattr(ev, f.name) is not None}
    out = {"time": ev.time, key: body}
    if isinstance(ev, SetPuckCount) and ev.source is not None:
        out["source"] = ev.source
    return out


def _check_types(sc: Scenario) -> None:
    """Check that every field of a :class:`Scenario` object holds a value of its type."""
    if not isinstance(sc, Scenario):
        raise ScenarioError(f"expected a Scenario, got {type(sc).__name__}")
    for section, cls in _sections().items():
        obj = getattr(sc, section)
        if not isinstance(obj, cls):
            raise ScenarioError(f"{section} must be a {cls.__name__}, got {obj!r}")
        for key, tp in _hints(cls).items():
            value = getattr(obj, key)
            if tp == list[Event]:
                if not isinstance(value, list):
                    raise ScenarioError(f"{section}.{key} must be a list of events, got {value!r}")
                for i, ev in enumerate(value):
                    n = f"{section}.{key}[{i}]"
                    if type(ev) not in EVENT_ACTIONS:
                        kinds = ", ".join(c.__name__ for c in EVENT_ACTIONS)
                        raise ScenarioError(f"{n} must be one of {kinds}, got {ev!r}")
                    hints = _hints(type(ev))
                    for f in fields(ev):
                        _value(getattr(ev, f.name), hints[f.name], f"{n}.{f.name}")
            elif typing.get_origin(tp) is list and is_dataclass(typing.get_args(tp)[0]):
                item = typing.get_args(tp)[0]
                if not isinstance(value, list):
                    raise ScenarioError(f"{section}.{key} must be a list of tables, got {value!r}")
                for i, rec in enumerate(value):
                    n = f"{section}.{key}[{i}]"
                    if not isinstance(rec, item):
                        raise ScenarioError(f"{n} must be a {item.__name__}, got {rec!r}")
                    for f in fields(rec):
                        _value(getattr(rec, f.name), _hints(item)[f.name], f"{n}.{f.name}")
            else:
                _value(value, tp, f"{section}.{key}")


def to_dict(sc: Scenario) -> dict[str, Any]:
    """The scenario as plain nested dicts and lists, keyed by section name (a deep copy).

    ``schedule`` is ``{"events": [{"time": .., "puck_fractions": [..]}, ...]}``. ``model``
    holds only the fields that are set (not ``None``), and is left out altogether when none
    is (an uncalibrated scenario), exactly as :func:`dumps_toml` writes it; so is ``arena``
    (the fields its shape and its obstacles' kinds use, the others only where changed).
    """
    d = asdict(sc)
    d["schedule"]["events"] = [_event_dict(ev) for ev in sc.schedule.events]
    # the arena's and obstacles' fields their shape or kind leaves unused, at their defaults,
    # are left out, as dumps_toml leaves them out
    d["arena"] = {k: v for k, v in d["arena"].items() if _written(sc.arena, k)}
    if not sc.arena.obstacles:
        del d["arena"]["obstacles"]
    else:
        d["arena"]["obstacles"] = [{k: v for k, v in od.items() if _written(ob, k)}
                                   for ob, od in zip(sc.arena.obstacles,
                                                     d["arena"]["obstacles"], strict=True)]
    if not sc.pucks.sources:
        del d["pucks"]["sources"]
    else:
        d["pucks"]["sources"] = [{k: v for k, v in sd.items() if _written(src, k)}
                                 for src, sd in zip(sc.pucks.sources, d["pucks"]["sources"],
                                                    strict=True)]
    model = {k: v for k, v in d.pop("model").items() if v is not None}
    if model:
        d["model"] = model
    return d


def from_dict(d: Mapping[str, Any]) -> Scenario:
    """Build and :func:`validate` a scenario from nested dicts (as :func:`to_dict` writes).

    Starts from the defaults (``Scenario()``): a partial dict overrides only what it names;
    a ``schedule.events`` list replaces the whole schedule. Unknown sections or keys and
    values of the wrong type raise :class:`ScenarioError`.
    """
    if not isinstance(d, Mapping):
        raise ScenarioError(f"a scenario must be a table of sections, got {d!r}")
    sections = _sections()
    for key in d:
        if key not in sections:
            raise _unknown_section(str(key))
    default = Scenario()
    kwargs = {}
    for section, cls in sections.items():
        base = getattr(default, section)
        kwargs[section] = _record(d[section], cls, section, base) if section in d else base
    return validate(Scenario(**kwargs))


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ScenarioError(message)


def _positive(name: str, value: float) -> None:
    _require(value > 0, f"{name} must be > 0, got {value!r}")


def _at_least(name: str, value: int, low: int) -> None:
    _require(value >= low, f"{name} must be >= {low}, got {value!r}")


def _fractions(name: str, values: list[float], k: int) -> None:
    """A share per task: ``k`` entries, each in [0, 1], summing to 1 within 1e-9."""
    _require(
        len(values) == k,
        f"{name} must have {k} entries (one per task in tasks.names), got {len(values)}",
    )
    for i, x in enumerate(values):
        _require(0 <= x <= 1, f"{name}[{i}] must be in [0, 1], got {x!r}")
    total = math.fsum(values)
    _require(abs(total - 1.0) <= 1e-9, f"{name} must sum to 1, got {values!r} (sum {total!r})")


def _multiple(name: str, value: float, unit_name: str, unit: float) -> None:
    """``value`` is a positive whole multiple of ``unit`` (within 1e-9 relative)."""
    ratio = value / unit
    k = round(ratio) if math.isfinite(ratio) else 0  # 1e300 / 1e-300 overflows: no multiple
    _require(
        k >= 1 and abs(ratio - k) <= 1e-9 * k,
        f"{name} must be a whole multiple of {unit_name} ({unit!r}), got {value!r}",
    )


#: Clearance added to a body's radius when checking that the bodies fit in the arena, metres.
_FIT_CLEARANCE = 0.05


def _footprint(diameter: float) -> float:
    """Floor area, m^2, a body of ``diameter`` m takes with :data:`_FIT_CLEARANCE` around it
    (``inf`` rather than an OverflowError for absurd diameters)."""
    r = diameter / 2 + _FIT_CLEARANCE
    return math.pi * r * r
#: At most this share of the arena's floor may be taken by the bodies (with clearance).
_FIT_SHARE = 0.5

BACKENDS = ("cpu", "gpu")
#: Most CPU threads a run may ask for (Taichi starts a thread pool of that size; far more
#: threads than cores only slows a run down, and a huge pool fails to start).
MAX_THREADS = 1024
DRIVERS = ("auto", "env", "robot")


def validate(sc: Scenario) -> Scenario:
    """Check every field's type and range; return ``sc`` unchanged or raise
    :class:`ScenarioError` for the first problem found. Nothing is clamped.

    The checks run section by section in a fixed order (types, arena, robots, tasks, sensors,
    pucks, controller, run, schedule, model, then whether the bodies fit), so which problem
    is reported first is stable; a check that compares two fields runs with the later one.
    """
    _check_types(sc)
    _check_arena(sc.arena)
    _check_robots(sc.robots)
    _check_tasks(sc.tasks, sc.robots)
    _check_sensors(sc.sensors)
    _check_pucks(sc.pucks, sc.arena, sc.sensors)
    _check_controller(sc.controller, sc.robots)
    _check_run(sc.run)
    _check_schedule(sc)
    _check_model(sc.model)
    _check_bodies_fit(sc.arena, sc.robots, sc.pucks, sc.run.dt)
    _check_sources(sc)
    return sc


def _check_arena(a: ArenaConfig) -> None:
    """The outline (a positive circle area, rectangle sides, or a simple polygon) and every
    obstacle (its kind and sizes, inside the arena: :func:`lmms.arena.obstacle_problem`)."""
    _positive("arena.area", a.area)
    _require(a.shape in arena_geometry.SHAPES,
             f"arena.shape must be one of {', '.join(arena_geometry.SHAPES)}, got {a.shape!r}")
    if a.shape == "rectangle":
        _positive("arena.width", a.width)
        _positive("arena.height", a.height)
    if a.shape == "polygon":
        for i, v in enumerate(a.vertices):
            _require(len(v) == 2, f"arena.vertices[{i}] must be a point [x, y], got {v!r}")
        why = arena_geometry.polygon_problem(a.vertices)
        _require(why is None, f"arena.vertices {why}")
    elif a.vertices:
        raise ScenarioError(f"arena.vertices is set but arena.shape is {a.shape!r} "
                            "(vertices belong to shape = \"polygon\")")
    if a.shape == "map":
        _require(a.map != "", 'arena.map must name a floor plan image with shape = "map", '
                 "got ''")
        _positive("arena.map_resolution", a.map_resolution)
        try:
            wall = arena_geometry.read_map(a.map)
        except arena_geometry.MapError as err:
            raise ScenarioError(f"arena.map={a.map!r} {err}") from None
        _require(not wall.all(), f"arena.map={a.map!r} has no floor: every one of its "
                 f"{wall.size} pixels is dark (a wall)")
        n = len(arena_geometry.map_edges(wall, 1.0))
        _require(n <= arena_geometry.MAX_MAP_EDGES, f"arena.map={a.map!r} has {n} wall "
                 f"edges (pixel runs), more than {arena_geometry.MAX_MAP_EDGES}: use fewer, "
                 "larger pixels (a coarser image and arena.map_resolution)")
    elif a.map:
        raise ScenarioError(f"arena.map is set but arena.shape is {a.shape!r} (a floor plan "
                            "needs shape = \"map\")")
    outline = arena_geometry.outline_geometry(a) if a.obstacles else None
    for i, ob in enumerate(a.obstacles):
        n = f"arena.obstacles[{i}]"
        _require(ob.kind in arena_geometry.OBSTACLE_KINDS,
                 f"{n}.kind must be one of {', '.join(arena_geometry.OBSTACLE_KINDS)}, "
                 f"got {ob.kind!r}")
        if ob.kind == "disc":
            _positive(f"{n}.radius", ob.radius)
        elif ob.kind == "rectangle":
            _positive(f"{n}.width", ob.width)
            _positive(f"{n}.height", ob.height)
        else:
            for key in ("start", "end"):
                _require(len(getattr(ob, key)) == 2,
                         f"{n}.{key} must be a point [x, y], got {getattr(ob, key)!r}")
            _require(ob.thickness >= 0, f"{n}.thickness must be >= 0, got {ob.thickness!r}")
            _require(ob.start != ob.end, f"{n} has start == end (a wall needs a length; "
                     "use a disc)")
        why = arena_geometry.obstacle_problem(a, i, outline)
        _require(why is None, f"{n} ({ob.kind} at "
                 f"{(ob.x, ob.y) if ob.kind != 'wall' else (ob.start, ob.end)}) {why}")


def _check_robots(r: RobotsConfig) -> None:
    """Count, size and speed bounds (the initial shares are checked with the tasks, whose
    number they need)."""
    _at_least("robots.count", r.count, 1)
    _positive("robots.diameter", r.diameter)
    _positive("robots.max_speed", r.max_speed)
    _positive("robots.cruise_speed", r.cruise_speed)
    _require(
        r.cruise_speed <= r.max_speed,
        f"robots.cruise_speed must be <= robots.max_speed ({r.max_speed!r}), "
        f"got {r.cruise_speed!r}",
    )
    _positive("robots.max_turn_rate_deg", r.max_turn_rate_deg)


#: Most task types a scenario may have (the kernels unroll loops over the types).
MAX_TASKS = 16


def _check_tasks(t: TasksConfig, r: RobotsConfig) -> None:
    """2 to :data:`MAX_TASKS` distinct, non-empty task names; then one share per task for the
    robots (``robots.initial_fractions``) and for the pucks (``tasks.initial_puck_fractions``);
    ``weights`` and ``colours`` empty or one per task (weights positive and finite)."""
    _require(
        2 <= len(t.names) <= MAX_TASKS,
        f"tasks.names must have 2 to {MAX_TASKS} entries (one per task type), "
        f"got {len(t.names)}",
    )
    for i, task in enumerate(t.names):
        _require(task.strip() != "", f"tasks.names[{i}] must be a non-empty string, got {task!r}")
    _require(len(set(t.names)) == len(t.names), f"tasks.names must be distinct, got {t.names!r}")
    k = len(t.names)
    _fractions("robots.initial_fractions", r.initial_fractions, k)
    _fractions("tasks.initial_puck_fractions", t.initial_puck_fractions, k)
    if t.weights:
        _require(len(t.weights) == k, f"tasks.weights must be empty (all 1) or have {k} "
                 f"entries (one per task in tasks.names), got {len(t.weights)}")
        for i, w in enumerate(t.weights):
            _require(0 < w < math.inf, f"tasks.weights[{i}] must be > 0, got {w!r}")
    if t.colours:
        _require(len(t.colours) == k, f"tasks.colours must be empty (defaults) or have {k} "
                 f"entries (one per task in tasks.names), got {len(t.colours)}")
        for i, c in enumerate(t.colours):
            _require(c.strip() != "", f"tasks.colours[{i}] must be a non-empty string, "
                     f"got {c!r}")


#: ``sensors.camera_occlusion`` choices (see :class:`SensorsConfig`).
CAMERA_OCCLUSIONS = ("none", "centre", "full")
#: ``sensors.camera_falloff`` choices.
CAMERA_FALLOFFS = ("linear", "apparent_size")
#: ``sensors.odometry_noise`` must stay below 1/sqrt(3): the odometer's scale 1 + s*z with
#: z ~ U(-sqrt 3, sqrt 3) stays positive.
ODOMETRY_NOISE_LIMIT = 1.0 / math.sqrt(3.0)


def _check_sensors(s: SensorsConfig) -> None:
    """Sonar ring, camera cone (degrees; a full-circle camera is refused), gripper, and the
    noisy-sensing fields: probabilities in [0, 1], odometry noise in [0, 1/sqrt 3), the
    occlusion and falloff choices, a near range inside the camera range when it matters."""
    _at_least("sensors.sonar_count", s.sonar_count, 1)
    _require(
        0 < s.sonar_fov_deg <= 360,
        f"sensors.sonar_fov_deg must be in (0, 360], got {s.sonar_fov_deg!r}",
    )
    _positive("sensors.sonar_range", s.sonar_range)
    _require(
        0 < s.camera_fov_deg < 360,
        f"sensors.camera_fov_deg must be in (0, 360), got {s.camera_fov_deg!r}",
    )
    _positive("sensors.camera_range", s.camera_range)
    _positive("sensors.gripper_depth", s.gripper_depth)
    _positive("sensors.gripper_width", s.gripper_width)
    for key in ("camera_detect_probability", "camera_misclassify_probability",
                "camera_far_detect_probability"):
        v = getattr(s, key)
        _require(0.0 <= v <= 1.0, f"sensors.{key} must be in [0, 1], got {v!r}")
    _require(
        0.0 <= s.odometry_noise < ODOMETRY_NOISE_LIMIT,
        f"sensors.odometry_noise must be >= 0 and < 1/sqrt(3) ({ODOMETRY_NOISE_LIMIT:.4f}; "
        f"the odometer would run backwards), got {s.odometry_noise!r}",
    )
    _require(
        s.camera_occlusion in CAMERA_OCCLUSIONS,
        f"sensors.camera_occlusion must be one of "
        f"{', '.join(map(repr, CAMERA_OCCLUSIONS))}, got {s.camera_occlusion!r}",
    )
    _require(
        not s.camera_pucks_occlude or s.camera_occlusion != "none",
        "sensors.camera_pucks_occlude=true needs sensors.camera_occlusion 'centre' or "
        "'full', got 'none'",
    )
    _require(
        s.camera_falloff in CAMERA_FALLOFFS,
        f"sensors.camera_falloff must be one of {', '.join(map(repr, CAMERA_FALLOFFS))}, "
        f"got {s.camera_falloff!r}",
    )
    _positive("sensors.camera_near_range", s.camera_near_range)
    _require(
        s.camera_far_detect_probability == 1.0 or s.camera_near_range < s.camera_range,
        f"sensors.camera_near_range must be < sensors.camera_range ({s.camera_range!r}) when "
        f"sensors.camera_far_detect_probability < 1, got {s.camera_near_range!r}",
    )


def _check_pucks(p: PucksConfig, a: ArenaConfig, s: SensorsConfig) -> None:
    """Count and size; the wall clearance leaves room to place pucks (under half the arena's
    radius, metres), and a puck fits between the gripper's jaws."""
    _at_least("pucks.count", p.count, 1)
    _positive("pucks.diameter", p.diameter)
    _require(
        0.0 <= p.wall_clearance < 0.5 * a.radius,
        f"pucks.wall_clearance must be >= 0 and < half the arena radius "
        f"({0.5 * a.radius:.4g} m), got {p.wall_clearance!r}",
    )
    _require(
        p.diameter < s.gripper_width,
        f"pucks.diameter must be < sensors.gripper_width ({s.gripper_width!r}), got {p.diameter!r}",
    )


def _check_controller(c: ControllerConfig, r: RobotsConfig) -> None:
    """History lengths, observation distance, the wandering ranges (min <= max), and turn
    rates within the robots' bound (degrees/s)."""
    _at_least("controller.puck_history", c.puck_history, 1)
    _at_least("controller.robot_history", c.robot_history, 1)
    _positive("controller.observation_distance", c.observation_distance)
    for kind in ("straight", "turn"):
        low_name, high_name = f"wander_{kind}_min", f"wander_{kind}_max"
        low, high = getattr(c, low_name), getattr(c, high_name)
        _positive(f"controller.{low_name}", low)
        _require(
            low <= high,
            f"controller.{high_name} must be >= controller.{low_name} ({low!r}), got {high!r}",
        )
    lo, hi = c.wander_turn_rate_min_deg, c.wander_turn_rate_max_deg
    _require(lo >= 0, f"controller.wander_turn_rate_min_deg must be >= 0, got {lo!r}")
    _require(
        lo <= hi,
        "controller.wander_turn_rate_max_deg must be >= controller.wander_turn_rate_min_deg "
        f"({lo!r}), got {hi!r}",
    )
    _require(
        hi <= r.max_turn_rate_deg,
        "controller.wander_turn_rate_max_deg must be <= robots.max_turn_rate_deg "
        f"({r.max_turn_rate_deg!r}), got {hi!r}",
    )
    _require(c.rule in rule_registry.RULES,
             f"controller.rule must be one of {', '.join(map(repr, rule_registry.RULES))} "
             f"(lmms.rule.register_rule adds one), got {c.rule!r}"
             f"{_suggest(c.rule, list(rule_registry.RULES))}")
    _positive("controller.servo_gain", c.servo_gain)
    _positive("controller.avoid_turn_rate_deg", c.avoid_turn_rate_deg)
    _require(
        c.avoid_turn_rate_deg <= r.max_turn_rate_deg,
        "controller.avoid_turn_rate_deg must be <= robots.max_turn_rate_deg "
        f"({r.max_turn_rate_deg!r}), got {c.avoid_turn_rate_deg!r}",
    )


def _check_run(run: RunConfig) -> None:
    """Times (seconds) nest: the tick ``dt`` <= 1 s divides the sample interval and the switch
    window, the sample interval divides the duration and the switch window (so every sample
    and window edge falls on a tick, every window edge on a sample); then runs, seed and the
    backend choices."""
    _positive("run.duration", run.duration)
    _positive("run.dt", run.dt)
    _require(run.dt <= 1, f"run.dt must be <= 1 second, got {run.dt!r}")
    _positive("run.sample_interval", run.sample_interval)
    _multiple("run.sample_interval", run.sample_interval, "run.dt", run.dt)
    _positive("run.switch_window", run.switch_window)
    _multiple("run.switch_window", run.switch_window, "run.dt", run.dt)
    _multiple("run.duration", run.duration, "run.sample_interval", run.sample_interval)
    _multiple("run.switch_window", run.switch_window, "run.sample_interval", run.sample_interval)
    _at_least("run.runs", run.runs, 1)
    _require(0 <= run.seed < 2**32, f"run.seed must be in [0, 2**32), got {run.seed!r}")
    _require(
        run.backend in BACKENDS,
        f"run.backend must be one of {', '.join(map(repr, BACKENDS))}, got {run.backend!r}",
    )
    _require(
        run.driver in DRIVERS,
        f"run.driver must be one of {', '.join(map(repr, DRIVERS))}, got {run.driver!r}",
    )
    _require(0 <= run.threads <= MAX_THREADS,
             f"run.threads must be in [0, {MAX_THREADS}] (0: all cores), got {run.threads!r}")


def _check_schedule(sc: Scenario) -> None:
    """Each event inside the run (0 < time < duration, seconds), strictly after the one
    before it, with a valid action: one puck share per task; a failure with exactly one of a
    fraction in (0, 1] or a count no larger than the robots surely alive then, a known task
    and mode; an addition or a puck count that fits in the arena. A problem in an event's
    action is reported with the event's index, field and time."""
    names = list(sc.tasks.names)
    previous = None
    bounds = swarm_bounds(sc)
    for i, ev in enumerate(sc.schedule.events):
        name = f"schedule.events[{i}]"
        _require(
            0 < ev.time < sc.run.duration,
            f"{name}.time must be in (0, run.duration={sc.run.duration!r}), got {ev.time!r}",
        )
        _require(
            previous is None or ev.time > previous,
            f"{name}.time must be greater than schedule.events[{i - 1}].time ({previous!r}); "
            f"event times must be strictly increasing, got {ev.time!r}",
        )
        previous = ev.time
        alive_lo = bounds[i][0]
        try:
            _check_event(ev, f"{name}.{EVENT_ACTIONS[type(ev)]}", names, alive_lo, bounds[i + 1],
                         sc)
        except ScenarioError as err:
            raise ScenarioError(f"{err} (event at t = {ev.time!r} s)") from None


def _check_task_name(where: str, task: str, names: list[str], extra: tuple[str, ...] = ()) -> None:
    allowed = [*names, *extra]
    _require(task in allowed, f"{where} must be one of {', '.join(map(repr, allowed))}, got "
             f"{task!r}{_suggest(task, allowed)}")


def _check_event(ev: Event, where: str, names: list[str], alive_before: int,
                 after: tuple[int, int, int], sc: Scenario) -> None:
    """One event's action (``where``: its TOML path); ``alive_before``: the fewest robots
    that can be alive just before it; ``after``: :func:`swarm_bounds` just after it."""
    if isinstance(ev, (ProportionChange, SetPuckCount)) and ev.source is not None:
        known = [src.name for src in sc.pucks.sources]
        base = where.rsplit(".", 1)[0]
        _require(bool(known), f"{base}.source={ev.source!r} names a puck source, but "
                 "pucks.sources is empty")
        _require(ev.source in known, f"{base}.source must be one of "
                 f"{', '.join(map(repr, known))} (pucks.sources names), got "
                 f"{ev.source!r}{_suggest(ev.source, known)}")
    if isinstance(ev, ProportionChange):
        _fractions(where, ev.puck_fractions, len(names))
    elif isinstance(ev, FailRobots):
        _require((ev.fraction is None) != (ev.count is None),
                 f"{where} must give exactly one of fraction and count, got "
                 + ("both" if ev.fraction is not None else "neither"))
        if ev.fraction is not None:
            _require(0 < ev.fraction <= 1,
                     f"{where}.fraction must be in (0, 1], got {ev.fraction!r}")
        else:
            _at_least(f"{where}.count", ev.count, 1)
            _require(ev.count <= alive_before,
                     f"{where}.count must be <= the robots alive then ({alive_before}), "
                     f"got {ev.count!r}")
        if ev.task is not None:
            _check_task_name(f"{where}.task", ev.task, names)
        _require(ev.mode in FAIL_MODES, f"{where}.mode must be one of "
                 f"{', '.join(map(repr, FAIL_MODES))}, got {ev.mode!r}"
                 f"{_suggest(ev.mode, list(FAIL_MODES))}")
    elif isinstance(ev, AddRobots):
        _at_least(f"{where}.count", ev.count, 1)
        _check_task_name(f"{where}.task", ev.task, names, (RANDOM_TASK,))
        slots = after[2]
        free = _FIT_SHARE * _robot_floor(sc.arena, sc.robots)
        fp = _footprint(sc.robots.diameter)
        _require(slots * fp <= free,
                 f"{where}.count={ev.count} brings the robots in the arena to up to {slots}, "
                 f"which do not fit in an arena of area {sc.arena.area!r} m^2 (at most "
                 f"{_at_most(free, fp)})")
    else:
        _at_least(f"{where}.count", ev.count, 1)
        if sc.pucks.sources:
            return  # each source's counts: checked against its floor by _check_sources
        floor = _puck_floor(sc.arena, sc.pucks)
        free = _FIT_SHARE * floor
        fp = _footprint(sc.pucks.diameter)
        _require(ev.count * fp <= free,
                 f"{where}.count={ev.count} pucks of diameter {sc.pucks.diameter!r} do not fit "
                 f"in the {floor:.4g} m^2 of floor pucks may use (arena.area="
                 f"{sc.arena.area!r}, pucks.wall_clearance={sc.pucks.wall_clearance!r}; at most "
                 f"{_at_most(free, fp)})")


def swarm_bounds(sc: Scenario) -> list[tuple[int, int, int]]:
    """Bounds on the swarm through the schedule: ``(fewest alive, most alive, most robot
    slots in use)`` at the start and after each event (``len(events) + 1`` entries).

    Which robots fail can depend on chance (a failure restricted to one task takes from
    however many are on it then), so alive counts are bounded, not known: a failure of
    ``fraction`` f of all alive robots takes ``round(f * alive)`` (half up) exactly; of one
    task, between none and that many; a ``count`` at most ``count``. Stopped robots keep their
    slot (they stay in the arena), removed ones free it. Why: the kernels allocate
    ``robot_capacity`` slots before running, and validation must know whether a ``count`` can
    exceed the robots alive.
    """
    n = int(sc.robots.count)
    lo, hi, slots = n, n, n
    out = [(lo, hi, slots)]
    for ev in sc.schedule.events:
        if isinstance(ev, FailRobots) and (ev.fraction is None) != (ev.count is None):
            # alive - how_many(alive) grows with alive, so the bounds map to bounds
            surely = ev.how_many(lo) if ev.task is None else 0  # robots that surely fail
            hi = hi - ev.how_many(hi) if ev.task is None else hi
            lo = lo - ev.how_many(lo)
            if ev.mode == "remove":
                slots -= surely  # a removed robot frees its slot; a stopped one keeps it
        elif isinstance(ev, AddRobots):
            lo, hi, slots = lo + int(ev.count), hi + int(ev.count), slots + int(ev.count)
        out.append((lo, hi, slots))
    return out


def robot_capacity(sc: Scenario) -> int:
    """Robot slots the kernels need for ``sc``'s schedule: the most that can be in use at once
    (:func:`swarm_bounds`)."""
    return max(b[2] for b in swarm_bounds(sc))


def split_count(count: int, counts) -> list[int]:
    """``count`` pucks split over puck sources in proportion to their ``counts`` now
    (largest remainder; evenly where they are all 0): what a ``pucks`` event naming no
    source does with sources."""
    c = [float(v) for v in counts]
    total = sum(c)
    raw = [int(count) * (v / total if total > 0 else 1.0 / len(c)) for v in c]
    out = [math.floor(r + 1e-9) for r in raw]
    rem = int(count) - sum(out)
    for j in sorted(range(len(c)), key=lambda j: -(raw[j] - out[j]))[:max(rem, 0)]:
        out[j] += 1
    return out


def source_counts_in_force(sc: Scenario) -> list[list[int]]:
    """With puck sources: each source's puck count at the start and after each event
    (``len(events) + 1`` lists; empty lists without sources). A ``pucks`` event naming a
    source sets its count; one naming none splits its count over the sources
    (:func:`split_count`); other events keep them."""
    srcs = sc.pucks.sources
    now = [int(src.count) for src in srcs]
    out = [list(now)]
    for ev in sc.schedule.events:
        if srcs and isinstance(ev, SetPuckCount):
            if ev.source is None:
                now = split_count(ev.count, now)
            else:
                now[[src.name for src in srcs].index(ev.source)] = int(ev.count)
        out.append(list(now))
    return out


def source_slots(sc: Scenario) -> list[tuple[int, int]]:
    """(first, end) puck slot of each puck source, in order: the kernels keep a source's
    pucks in consecutive slots, as many as its largest count over the schedule, so a puck's
    slot says which region it respawns in."""
    caps = [max(col) for col in zip(*source_counts_in_force(sc), strict=True)]
    out, lo = [], 0
    for c in caps:
        out.append((lo, lo + int(c)))
        lo += int(c)
    return out


def puck_capacity(sc: Scenario) -> int:
    """Puck slots the kernels need: the largest puck count over the schedule (with puck
    sources: the sum of each source's largest, :func:`source_slots`)."""
    if sc.pucks.sources:
        return source_slots(sc)[-1][1]
    counts = [int(sc.pucks.count)]
    counts += [int(ev.count) for ev in sc.schedule.events if isinstance(ev, SetPuckCount)]
    return max(counts)


def _check_model(m: ModelConfig) -> None:
    """The calibrated observation model, where set: interval > 0 s, the rest >= 0."""
    if m.interval_mean is not None:
        _positive("model.interval_mean", m.interval_mean)
    for key in ("interval_cv", "pucks_mean", "robots_mean", "pucks_other_rate",
                "pucks_own_extra"):
        v = getattr(m, key)
        _require(v is None or v >= 0, f"model.{key} must be >= 0, got {v!r}")
    if m.robots_own_bias is not None:
        _positive("model.robots_own_bias", m.robots_own_bias)
    cond = {k: getattr(m, k) for k in ("pucks_other_rate", "pucks_own_extra",
                                       "robots_own_bias")}
    _require(all(v is None for v in cond.values()) or all(v is not None for v in cond.values()),
             "model.pucks_other_rate, pucks_own_extra and robots_own_bias (the task-conditional "
             f"sighting model) must be set together or not at all, got {cond!r}")
    for key in ("pucks_repeat", "robots_repeat", "pucks_repeat_decay", "robots_repeat_decay"):
        v = getattr(m, key)
        _require(v is None or 0 <= v < 1, f"model.{key} must be in [0, 1), got {v!r}")
        _require(v is None or m.pucks_other_rate is not None,
                 f"model.{key} needs the task-conditional fields (model.pucks_other_rate, "
                 "pucks_own_extra, robots_own_bias)")


def _at_most(free: float, footprint: float) -> int | str:
    """How many bodies of ``footprint`` m^2 fit in ``free`` m^2, for a message (the text
    "any number" where the quotient overflows, e.g. for an arena of 1e308 m^2)."""
    q = free / footprint
    return math.floor(q) if math.isfinite(q) else "any number"


def _check_bodies_fit(a: ArenaConfig, r: RobotsConfig, p: PucksConfig,
                      dt: float = 0.1) -> None:
    """The robots, and separately the pucks, each with :data:`_FIT_CLEARANCE` around them,
    cover at most :data:`_FIT_SHARE` of the floor they are placed on (m^2: the arena for the
    robots, the disc inside the wall clearance for the pucks), so that placing them at
    random can succeed."""
    floor = _robot_floor(a, r)
    free = _FIT_SHARE * floor
    robot_fp = _footprint(r.diameter)
    if not a.is_default:
        # a step shorter than the body radius: no move can jump a thin wall
        _require(r.max_speed * dt < r.diameter / 2,
                 f"run.dt={dt!r} s lets a robot at robots.max_speed={r.max_speed!r} m/s move "
                 f"{r.max_speed * dt:.4g} m a tick, not less than its radius "
                 f"({r.diameter / 2!r} m): it could pass through a thin wall of the "
                 f"{a.shape} arena")
    where = (f"an arena of area {a.area!r} m^2" if a.is_default else
             f"the {floor:.4g} m^2 of free floor of the {a.shape} arena with "
             f"{len(a.obstacles)} obstacles")
    _require(
        r.count * robot_fp <= free,
        f"robots.count={r.count} robots of diameter {r.diameter!r} do not fit in {where} "
        f"(at most {_at_most(free, robot_fp)})",
    )
    # The pucks get the same test on their own (the robots' share is not tightly packed), on
    # the floor they may use: inside the wall clearance.
    floor = _puck_floor(a, p)
    free = _FIT_SHARE * floor
    puck_fp = _footprint(p.diameter)
    _require(
        p.count * puck_fp <= free,
        f"pucks.count={p.count} pucks of diameter {p.diameter!r} do not fit in the "
        f"{floor:.4g} m^2 of floor pucks may use (arena.area={a.area!r}, "
        f"pucks.wall_clearance={p.wall_clearance!r}; at most {_at_most(free, puck_fp)})",
    )


def _check_sources(sc: Scenario) -> None:
    """Puck sources (``pucks.sources``): at most :data:`lmms.arena.MAX_SOURCES`, distinct
    non-empty names, a known shape with positive sizes (a simple polygon; a colour of the
    floor plan that some of its pixels have), counts adding up to ``pucks.count``, shares
    (if given) one per task; each region has free floor at the pucks' clearance (with
    respawn fallback cells on it: :func:`lmms.arena.fallback`), and room for its pucks."""
    srcs = sc.pucks.sources
    if not srcs:
        return
    _require(len(srcs) <= arena_geometry.MAX_SOURCES,
             f"pucks.sources must have at most {arena_geometry.MAX_SOURCES} entries, got "
             f"{len(srcs)}")
    names = [src.name for src in srcs]
    for i, src in enumerate(srcs):
        _check_source_shape(sc, i, src, names)
    geom = arena_geometry.build(sc.arena)
    clear = max(sc.pucks.diameter / 2, sc.pucks.wall_clearance)
    fp = _footprint(sc.pucks.diameter)
    lim = geom.circle - clear if geom.circle is not None else None
    fbs = arena_geometry.fallbacks(sc.arena, srcs, clear, lim)
    counts = source_counts_in_force(sc)
    for i, src in enumerate(srcs):
        n = f"pucks.sources[{i}]"
        region = arena_geometry.source_region(src, sc.arena)
        free, share = arena_geometry.source_free(geom, region, clear)
        where = {"polygon": f"{n} ({src.name!r}, a polygon) has ",
                 "colour": f"{n} ({src.name!r}, the colour {src.colour!r} of arena.map) has "
                 }.get(src.shape, f"{n} ({src.name!r}, a {src.shape} at ({src.x!r}, "
                                  f"{src.y!r})) has ")
        _require(share > 0 and len(fbs[i].centres) > 0, where + "no free floor at the "
                 f"pucks' clearance (pucks.wall_clearance={sc.pucks.wall_clearance!r} m from "
                 "every wall and obstacle): it lies outside the arena, inside obstacles or "
                 "too near walls")
        _require(src.count * fp <= _FIT_SHARE * free,
                 f"{n}.count={src.count} pucks of diameter {sc.pucks.diameter!r} do not fit "
                 f"in the {free:.4g} m^2 of free floor of source {src.name!r} (at most "
                 f"{_at_most(_FIT_SHARE * free, fp)})")
        most = max(c[i] for c in counts)
        if most > src.count:
            k = next(j for j, c in enumerate(counts) if c[i] == most) - 1
            _require(most * fp <= _FIT_SHARE * free,
                     f"schedule.events[{k}].pucks brings source {src.name!r} "
                     f"({n}) to {most} pucks, which do not fit in its {free:.4g} m^2 of free "
                     f"floor (at most {_at_most(_FIT_SHARE * free, fp)}) (event at t = "
                     f"{sc.schedule.events[k].time!r} s)")
    total = sum(int(src.count) for src in srcs)
    _require(total == sc.pucks.count, f"pucks.sources counts add up to {total}, not to "
             f"pucks.count={sc.pucks.count}: every puck belongs to one source")


def _check_source_shape(sc: Scenario, i: int, src: SourceConfig, names: list[str]) -> None:
    """``pucks.sources[i]``'s name, shape and its sizes, count and shares."""
    n = f"pucks.sources[{i}]"
    _require(src.name.strip() != "", f"{n}.name must be a non-empty string, got "
             f"{src.name!r}")
    _require(names.index(src.name) == i, f"{n}.name={src.name!r} is not distinct "
             f"(pucks.sources[{names.index(src.name)}] has it too)")
    _require(src.shape in arena_geometry.SOURCE_SHAPES,
             f"{n}.shape must be one of {', '.join(arena_geometry.SOURCE_SHAPES)}, got "
             f"{src.shape!r}")
    if src.shape == "rectangle":
        _positive(f"{n}.width", src.width)
        _positive(f"{n}.height", src.height)
    elif src.shape == "disc":
        _positive(f"{n}.radius", src.radius)
    elif src.shape == "colour":
        _require(sc.arena.shape == "map", f"{n}.shape='colour' takes a colour of the floor "
                 f"plan, but arena.shape is {sc.arena.shape!r} (a colour needs "
                 "arena.shape = 'map')")
        try:
            rgb = arena_geometry.colour_rgb(src.colour)
        except ValueError:
            raise ScenarioError(f"{n}.colour must be a colour ('#rrggbb' or a colour name), "
                                f"got {src.colour!r}") from None
        if not arena_geometry.map_colour_mask(sc.arena.map, rgb).any():
            have = arena_geometry.map_colours(sc.arena.map)
            raise ScenarioError(
                f"{n}.colour={src.colour!r}: no pixel of arena.map={sc.arena.map!r} has this "
                "colour (" + (f"its coloured pixels are {', '.join(have[:6])}"
                              + (", ..." if len(have) > 6 else "") if have else
                              "it has no coloured pixel") + ")")
    else:
        for k, v in enumerate(src.vertices):
            _require(len(v) == 2, f"{n}.vertices[{k}] must be a point [x, y], got {v!r}")
        why = arena_geometry.polygon_problem(src.vertices)
        _require(why is None, f"{n}.vertices {why}")
    _at_least(f"{n}.count", src.count, 1)
    if src.fractions:
        _fractions(f"{n}.fractions", src.fractions, sc.n_tasks)


def _puck_floor(a: ArenaConfig, p: PucksConfig) -> float:
    """Floor area pucks are placed on, m^2: the disc inside ``pucks.wall_clearance`` (and at
    least a puck radius) of the wall, as the kernels place them."""
    clear = max(p.diameter / 2, p.wall_clearance)
    if not a.is_default:
        return arena_geometry.free_area(arena_geometry.build(a), clear)
    r = a.radius - clear
    return math.pi * r * r if r > 0 else 0.0


def _robot_floor(a: ArenaConfig, r: RobotsConfig) -> float:
    """Floor area robots are placed on, m^2: the arena's (the paper's circle), or where a
    body clears every wall and obstacle."""
    if a.is_default:
        return a.area
    return arena_geometry.free_area(arena_geometry.build(a), r.diameter / 2)


# --------------------------------------------------------------------------------------------
# TOML
# --------------------------------------------------------------------------------------------

_TOML_ESCAPES = {
    '"': '\\"',
    "\\": "\\\\",
    "\b": "\\b",
    "\t": "\\t",
    "\n": "\\n",
    "\f": "\\f",
    "\r": "\\r",
}


def _toml_string(s: str) -> str:
    out = []
    for ch in s:
        if ch in _TOML_ESCAPES:
            out.append(_TOML_ESCAPES[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_value(value: Any, tp: Any) -> str:
    """One value in TOML syntax; floats via ``repr`` so they round-trip exactly."""
    if typing.get_origin(tp) is list:
        (item,) = typing.get_args(tp)
        return "[" + ", ".join(_toml_value(v, item) for v in value) + "]"
    if tp is bool:
        return "true" if value else "false"
    if tp is int:
        return str(int(value))
    if tp is float:
        return repr(float(value))
    return _toml_string(value)


#: fields written only for some arena shapes / obstacle kinds (or when not at their defaults)
_SHAPE_FIELDS = {"area": ("circle",), "width": ("rectangle",), "height": ("rectangle",),
                 "vertices": ("polygon",), "map": ("map",), "map_resolution": ("map",)}
_KIND_FIELDS = {"x": ("disc", "rectangle"), "y": ("disc", "rectangle"), "radius": ("disc",),
                "width": ("rectangle",), "height": ("rectangle",), "angle_deg": ("rectangle",),
                "start": ("wall",), "end": ("wall",), "thickness": ("wall",)}


_SOURCE_FIELDS = {"x": ("rectangle", "disc"), "y": ("rectangle", "disc"),
                  "width": ("rectangle",), "height": ("rectangle",),
                  "angle_deg": ("rectangle",), "radius": ("disc",), "vertices": ("polygon",),
                  "colour": ("colour",)}


def _written(obj: Any, name: str) -> bool:
    """Does :func:`dumps_toml` write field ``name`` of ``obj``? Every field, except an
    arena's, obstacle's or puck source's fields that its shape or kind does not use and that
    hold their defaults (so the paper's arena is written as before: ``area`` alone)."""
    if isinstance(obj, SourceConfig):
        if name in _SOURCE_FIELDS and obj.shape not in _SOURCE_FIELDS[name]:
            return getattr(obj, name) != getattr(SourceConfig(), name)
        return True
    if isinstance(obj, ArenaConfig):
        uses, what = _SHAPE_FIELDS, obj.shape
    elif isinstance(obj, ObstacleConfig):
        uses, what = _KIND_FIELDS, obj.kind
    else:
        return True
    if name not in uses or what in uses[name]:
        return name != "shape" or obj.shape != "circle"
    return getattr(obj, name) != getattr(type(obj)(), name)


def dumps_toml(sc: Scenario) -> str:
    """The scenario as TOML text: one table per section, schedule events as an array of
    tables ``[[schedule.events]]``, and a ``[model]`` table with the fields that are set (none
    at all for an uncalibrated scenario). ``loads_toml(dumps_toml(sc)) == sc`` for a valid
    ``sc``.

    Only the field types are checked here (not the ranges), so any well-typed scenario can be
    written, e.g. to inspect a bad one.
    """
    _check_types(sc)
    lines = ["# lmms scenario (units: metres, seconds; angles in degrees)"]
    for section, cls in _sections().items():
        obj = getattr(sc, section)
        if cls is ScheduleConfig:
            if not obj.events:
                lines += ["", f"[{section}]", "events = []"]
            for ev in obj.events:
                lines += ["", f"[[{section}.events]]", f"time = {_toml_value(ev.time, float)}"]
                key, hints = EVENT_ACTIONS[type(ev)], _hints(type(ev))
                if isinstance(ev, ProportionChange):
                    lines.append(f"{key} = {_toml_value(ev.puck_fractions, list[float])}")
                    if ev.source is not None:
                        lines.append(f"source = {_toml_string(ev.source)}")
                    continue
                set_fields = [f.name for f in fields(ev) if f.name not in ("time", "source")
                              and getattr(ev, f.name) is not None]
                body = ", ".join(
                    f"{k} = {_toml_value(getattr(ev, k), _optional(hints[k]) or hints[k])}"
                    for k in set_fields)
                lines.append(f"{key} = {{ {body} }}")
                if isinstance(ev, SetPuckCount) and ev.source is not None:
                    lines.append(f"source = {_toml_string(ev.source)}")
            continue
        hints = _hints(cls)
        if cls is ModelConfig:
            # Optional fields: only those set are written; no table at all when none is.
            if obj.is_empty():
                continue
            lines += ["", f"[{section}]"]
            for f in fields(cls):
                v = getattr(obj, f.name)
                if v is not None:
                    lines.append(f"{f.name} = {_toml_value(v, _optional(hints[f.name]))}")
            continue
        lines += ["", f"[{section}]"]
        tables = []
        for f in fields(cls):
            tp = hints[f.name]
            if typing.get_origin(tp) is list and is_dataclass(typing.get_args(tp)[0]):
                tables.append((f.name, typing.get_args(tp)[0], getattr(obj, f.name)))
                continue
            if _written(obj, f.name):
                lines.append(f"{f.name} = {_toml_value(getattr(obj, f.name), tp)}")
        for name, item, records in tables:  # arrays of tables come after the plain keys
            for rec in records:
                lines += ["", f"[[{section}.{name}]]"]
                lines += [f"{g.name} = {_toml_value(getattr(rec, g.name), _hints(item)[g.name])}"
                          for g in fields(item) if _written(rec, g.name)]
    return "\n".join(lines) + "\n"


_TOML_POS = re.compile(r"^(?P<msg>.*) \(at line (?P<line>\d+), column (?P<col>\d+)\)$", re.S)
_TOML_END = re.compile(r"^(?P<msg>.*) \(at end of document\)$", re.S)


def _toml_error(err: Exception, text: str, source: str) -> ScenarioError:
    """Reword a TOMLDecodeError so that the file and line come first."""
    message = str(err)
    m = _TOML_POS.match(message)
    if m:
        where = f"line {m['line']}, column {m['col']}"
        message = m["msg"]
    else:
        m = _TOML_END.match(message)
        where = f"line {text.count(chr(10)) + 1}, at end of file"
        if m:
            message = m["msg"]
    message = " ".join(message.split())
    return ScenarioError(f"{source}: {where}: {message}")


def loads_toml(text: str, source: str = "<string>", base: str | None = None) -> Scenario:
    """Parse and :func:`validate` a scenario from TOML text. Every error raised is a
    :class:`ScenarioError` whose message starts with ``source`` (a file name, say).
    ``base``: the folder a relative ``arena.map`` path is relative to (made absolute; None:
    left as it is, relative to the working directory)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise _toml_error(err, text, source) from err
    a = data.get("arena")
    if base is not None and isinstance(a, dict) and isinstance(a.get("map"), str) and a["map"]:
        a["map"] = os.path.abspath(os.path.join(base, os.path.expanduser(a["map"])))
    try:
        return from_dict(data)
    except ScenarioError as err:
        raise ScenarioError(f"{source}: {err}") from err


def load_scenario(path: str | os.PathLike[str]) -> Scenario:
    """Read and :func:`validate` a scenario TOML file (UTF-8)."""
    name = os.fspath(path)
    try:
        with open(name, "rb") as f:
            raw = f.read()
    except OSError as err:
        raise ScenarioError(f"{name}: cannot read scenario file: {err.strerror or err}") from err
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise ScenarioError(f"{name}: not UTF-8 text ({err.reason} at byte {err.start})") from err
    return loads_toml(text, source=name, base=os.path.dirname(os.path.abspath(name)))


def save_scenario(sc: Scenario, path: str | os.PathLike[str]) -> None:
    """Write ``sc`` as TOML to ``path`` atomically (:func:`lmms.io.atomic_write`), so readers
    never see a half-written file."""
    atomic_write(path, dumps_toml(sc))


# --------------------------------------------------------------------------------------------
# Command-line overrides
# --------------------------------------------------------------------------------------------


def _parse_override_value(text: str) -> Any:
    """A TOML value (``40``, ``0.5``, ``false``, ``["a", "b"]``, ``"x"``); text that is not a
    single valid TOML value is taken as a plain string (``gpu``)."""
    try:
        parsed = tomllib.loads(f"v = {text}")
    except tomllib.TOMLDecodeError:
        return text
    if set(parsed) != {"v"}:
        return text
    return parsed["v"]


def apply_overrides(sc: Scenario, items: list[str]) -> Scenario:
    """A validated deep copy of ``sc`` with each ``section.key=value`` item applied in order.

    The value is parsed as TOML (``robots.count=40``, ``tasks.names=["a","b"]``,
    ``controller.grasp_any_type=false``); a bare word that is not valid TOML is a string
    (``run.backend=gpu``). ``sc`` itself is never changed.
    """
    d = to_dict(sc)
    sections = _sections()
    for item in items:
        if "=" not in item:
            raise ScenarioError(
                f"override {item!r} must have the form section.key=value, e.g. robots.count=40"
            )
        key, _, text = item.partition("=")
        key, text = key.strip(), text.strip()
        section, dot, name = key.partition(".")
        if not dot or not section or not name:
            raise ScenarioError(
                f"override {item!r} must have the form section.key=value, e.g. robots.count=40"
            )
        if section not in sections:
            raise _unknown_section(section)
        known = [f.name for f in fields(sections[section])]
        if name not in known:
            raise _unknown_key(section, name, known)
        d.setdefault(section, {})[name] = _parse_override_value(text)
    return from_dict(d)

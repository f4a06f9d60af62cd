"""MkDocs build hook: the reference pages generated from the code, every scenario field and
every command-line flag.

MkDocs loads this file (``hooks:`` in ``mkdocs.yml``) and calls :func:`on_page_markdown` on
every page; a page holding ``<!-- lmms:scenario-fields -->`` or ``<!-- lmms:cli -->`` gets the
generated text in its place, at every build, so these pages cannot drift from the code:

- :func:`scenario_reference`: one table per scenario section, read from the dataclasses of
  :mod:`lmms.scenario` (name, type and default from the dataclass; the meaning from the ``#:``
  comment above the field) and from :data:`FIELDS` here (unit and allowed values, written to
  match the checks of :func:`lmms.scenario.validate`; ``tests/test_docs_reference.py`` tries
  each documented allowed and refused value against the validation, and fails for a field
  that has no entry here or no meaning);
- :func:`cli_reference`: every subcommand's usage and flags, read from the argument parsers
  (:func:`lmms.cli.build_parser`).

``python docs/hooks.py scenario|cli`` prints either page's generated Markdown. The module
lives beside the pages, not in the ``lmms`` package: it documents the package, and nothing in
the package needs it.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import os
import re
import sys
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")  # nothing here imports Taichi

from lmms import rule as rule_registry  # noqa: E402
from lmms import scenario as S  # noqa: E402


@dataclass(frozen=True)
class FieldDoc:
    """What the dataclass cannot say about one scenario field.

    ``allowed``: the values validation accepts, in words (or a callable returning them, for
    lists kept in the code such as the registered rules). ``ok`` and ``bad``: sample values
    that validation must accept and refuse (the test tries each on the paper scenario, with
    ``context`` set first). ``meaning``: for fields without a ``#:`` comment in
    :mod:`lmms.scenario` (schedule events).
    """

    unit: str = ""
    allowed: str | Callable[[], str] = ""
    ok: tuple[Any, ...] = ()
    bad: tuple[Any, ...] = ()
    meaning: str = ""
    context: dict[str, Any] = field(default_factory=dict)


def _choices(values: Sequence[str]) -> Callable[[], str]:
    return lambda: "one of " + ", ".join(f'`"{v}"`' for v in values)


_K = "one per task (K = len(tasks.names) entries)"
_SHARES = f"{_K}, each in [0, 1], summing to 1"
_CONDITIONAL = {"model.pucks_other_rate": 2.0, "model.pucks_own_extra": 0.7,
                "model.robots_own_bias": 1.0}

#: Unit, allowed values and test samples of every scenario field, keyed ``section.field``
#: (events: ``schedule.events.<action>.field``).
FIELDS: dict[str, FieldDoc] = {
    "arena.area": FieldDoc("m²", "> 0; the robots and the pucks must fit (below)", bad=(0.0,)),
    "arena.shape": FieldDoc("", _choices(("circle", "rectangle", "polygon", "map")),
                            ok=("rectangle",), bad=("square",)),
    "arena.width": FieldDoc("m", '> 0 (used with `shape = "rectangle"`)', bad=(0.0,),
                            context={"arena.shape": "rectangle"}),
    "arena.height": FieldDoc("m", '> 0 (used with `shape = "rectangle"`)', bad=(-1.0,),
                             context={"arena.shape": "rectangle"}),
    "arena.vertices": FieldDoc(
        "m", 'with `shape = "polygon"` only: at least 3 points `[x, y]`, a simple polygon (no '
        "two edges cross) enclosing some area; the robots and pucks must fit on its floor",
        ok=([[-10.0, -10.0], [10.0, -10.0], [10.0, 10.0], [-10.0, 10.0]],),
        bad=([[0.0, 0.0], [9.0, 9.0], [9.0, 0.0], [0.0, 9.0]], [[0.0, 0.0], [9.0, 0.0]]),
        context={"arena.shape": "polygon"}),
    "arena.map": FieldDoc(
        "path", 'with `shape = "map"` only: a readable image file (PNG), relative to the '
        "scenario file, with some light (floor) pixels and at most 50 000 wall edges (merged "
        "pixel runs); the robots and pucks must fit on its floor",
        bad=("no-such-plan.png",), context={"arena.shape": "map"}),
    "arena.map_resolution": FieldDoc(
        "m/pixel", '> 0 (used with `shape = "map"`)', ok=(0.1,), bad=(0.0,),
        context={"arena.shape": "map", "arena.map": str(Path(__file__).resolve().parents[1]
                                                        / "examples" / "two_rooms.png")}),
    "arena.obstacles": FieldDoc(
        "", '`[[arena.obstacles]]` tables: `kind = "disc"` (`x`, `y`, `radius` > 0), '
        '`"rectangle"` (`x`, `y`, `width`, `height` > 0, `angle_deg`) or `"wall"` (`start`, '
        "`end` = [x, y], `thickness` >= 0). A disc's centre and a wall's ends must be on the "
        "floor (a wall may end on the outer wall), a rectangle wholly inside the arena and "
        "apart from every other rectangle",
        ok=([S.ObstacleConfig(kind="disc", x=3.0, y=0.0, radius=0.5)],),
        bad=([S.ObstacleConfig(kind="disc", x=20.0, y=0.0)],
             [S.ObstacleConfig(kind="rectangle", width=0.0)],
             [S.ObstacleConfig(kind="cube")])),
    "robots.count": FieldDoc("robots", ">= 1; the robots, 5 cm of clearance around each, "
                             "cover at most half the floor", ok=(1,), bad=(0, 100000)),
    "robots.diameter": FieldDoc("m", "> 0", bad=(0.0,)),
    "robots.cruise_speed": FieldDoc("m/s", "> 0 and <= `robots.max_speed`", ok=(0.5,),
                                    bad=(0.0, 0.6)),
    "robots.max_speed": FieldDoc("m/s", "> 0 and >= `robots.cruise_speed`", bad=(0.2,)),
    "robots.max_turn_rate_deg": FieldDoc("°/s", "> 0 and >= the controller's turn rates",
                                         bad=(0.0, 50.0)),
    "robots.initial_fractions": FieldDoc("share", _SHARES, ok=([1.0, 0.0],),
                                         bad=([0.5, 0.6], [1.0])),
    "pucks.count": FieldDoc("pucks", ">= 1; the pucks, 5 cm of clearance around each, cover "
                            "at most half the floor inside the wall clearance", bad=(0,)),
    "pucks.diameter": FieldDoc("m", "> 0 and < `sensors.gripper_width`", bad=(0.0, 0.2)),
    "pucks.wall_clearance": FieldDoc("m", ">= 0 and < half the arena's radius", ok=(0.0,),
                                     bad=(-0.1, 6.0)),
    "pucks.sources": FieldDoc(
        "", f"at most {16} `[[pucks.sources]]` tables, each a `name` (distinct, non-empty), a "
        '`shape`: `"rectangle"` (`x`, `y`, `width`, `height` > 0, `angle_deg`), `"disc"` '
        '(`x`, `y`, `radius` > 0), `"polygon"` (`vertices`, a simple polygon) or `"colour"` '
        '(`colour`: `"#rrggbb"` or a colour name that some pixels of `arena.map` have; '
        '`arena.shape = "map"`), a `count` >= 1 (the counts add up to `pucks.count`) and '
        "`fractions` (empty: `tasks.initial_puck_fractions`; else one share per task). The "
        "region must have free floor at the pucks' clearance, holding its pucks (5 cm of "
        "clearance around each on at most half of it) at every count the schedule's `pucks` "
        "events give it",
        ok=([S.SourceConfig(name="a", shape="disc", x=0.0, y=0.0, radius=3.0, count=50)],),
        bad=([S.SourceConfig(name="a", shape="disc", x=20.0, y=0.0, radius=3.0, count=50)],
             [S.SourceConfig(name="a", shape="disc", radius=3.0, count=49)],
             [S.SourceConfig(name="", shape="disc", radius=3.0, count=50)])),
    "tasks.names": FieldDoc("", f"2 to {S.MAX_TASKS} distinct non-empty names",
                            ok=(["a", "b"],), bad=(["red"], ["a", "a"]),
                            context={}),
    "tasks.initial_puck_fractions": FieldDoc("share", _SHARES, ok=([0.5, 0.5],),
                                             bad=([0.3, 0.3],)),
    "tasks.weights": FieldDoc("", f"empty (all 1) or {_K}, each > 0 and finite",
                              ok=([], [2.0, 1.0]), bad=([0.0, 1.0], [1.0])),
    "tasks.colours": FieldDoc("", f"empty (defaults) or {_K}, non-empty matplotlib colours",
                              ok=([], ["tab:blue", "#00ff00"]), bad=(["red"],)),
    "sensors.sonar_count": FieldDoc("transducers", ">= 1", bad=(0,)),
    "sensors.sonar_fov_deg": FieldDoc("°", "in (0, 360]", ok=(360.0,), bad=(0.0, 361.0)),
    "sensors.sonar_range": FieldDoc("m", "> 0", bad=(0.0,)),
    "sensors.camera_fov_deg": FieldDoc("°", "in (0, 360)", bad=(0.0, 360.0)),
    "sensors.camera_range": FieldDoc("m", "> 0", bad=(0.0,)),
    "sensors.gripper_depth": FieldDoc("m", "> 0", bad=(0.0,)),
    "sensors.gripper_width": FieldDoc("m", "> 0 and > `pucks.diameter`", bad=(0.0, 0.05)),
    "sensors.camera_detect_probability": FieldDoc("probability", "in [0, 1]", ok=(0.0,),
                                                  bad=(1.1,)),
    "sensors.camera_misclassify_probability": FieldDoc("probability", "in [0, 1]", ok=(1.0,),
                                                       bad=(-0.1,)),
    "sensors.odometry_noise": FieldDoc("", ">= 0 and < 1/√3 (0.5774)", ok=(0.5,),
                                       bad=(-0.1, 0.58)),
    "sensors.camera_occlusion": FieldDoc("", _choices(S.CAMERA_OCCLUSIONS),
                                         ok=S.CAMERA_OCCLUSIONS, bad=("partial",)),
    "sensors.camera_pucks_occlude": FieldDoc("", "true only with `camera_occlusion` "
                                             '`"centre"` or `"full"`', bad=(True,)),
    "sensors.camera_near_range": FieldDoc("m", "> 0; < `camera_range` when "
                                          "`camera_far_detect_probability` < 1", bad=(0.0,)),
    "sensors.camera_far_detect_probability": FieldDoc(
        "probability", "in [0, 1]", ok=(0.2,), bad=(1.5,)),
    "sensors.camera_falloff": FieldDoc("", _choices(S.CAMERA_FALLOFFS), ok=S.CAMERA_FALLOFFS,
                                       bad=("log",)),
    "controller.puck_history": FieldDoc("entries", ">= 1", ok=(1,), bad=(0,)),
    "controller.robot_history": FieldDoc("entries", ">= 1", ok=(1,), bad=(0,)),
    "controller.observation_distance": FieldDoc("m", "> 0", bad=(0.0,)),
    "controller.wander_straight_min": FieldDoc("s", "> 0 and <= `wander_straight_max`",
                                               bad=(0.0, 11.0)),
    "controller.wander_straight_max": FieldDoc("s", ">= `wander_straight_min`", bad=(1.0,)),
    "controller.wander_turn_min": FieldDoc("s", "> 0 and <= `wander_turn_max`", bad=(0.0,)),
    "controller.wander_turn_max": FieldDoc("s", ">= `wander_turn_min`", bad=(0.5,)),
    "controller.wander_turn_rate_min_deg": FieldDoc("°/s", ">= 0 and <= "
                                                    "`wander_turn_rate_max_deg`", ok=(0.0,),
                                                    bad=(-1.0, 70.0)),
    "controller.wander_turn_rate_max_deg": FieldDoc("°/s", ">= `wander_turn_rate_min_deg` and "
                                                    "<= `robots.max_turn_rate_deg`",
                                                    bad=(10.0, 100.0)),
    "controller.servo_gain": FieldDoc("1/s", "> 0", bad=(0.0,)),
    "controller.avoid_turn_rate_deg": FieldDoc("°/s", "> 0 and <= `robots.max_turn_rate_deg`",
                                               bad=(0.0, 100.0)),
    "controller.grasp_any_type": FieldDoc("", "true or false", ok=(False,)),
    "controller.rule": FieldDoc("", lambda: _choices(list(rule_registry.RULES))()
                                + " (`lmms.rule.register_rule` adds more)",
                                ok=tuple(rule_registry.RULES), bad=("nope",)),
    "run.duration": FieldDoc("s", "> 0, a whole multiple of `run.sample_interval`",
                             bad=(0.0, 30005.0)),
    "run.dt": FieldDoc("s", "in (0, 1], dividing `sample_interval` and `switch_window`",
                       ok=(0.05,), bad=(0.0, 2.0, 0.3)),
    "run.sample_interval": FieldDoc("s", "> 0, a whole multiple of `run.dt`, dividing "
                                    "`duration` and `switch_window`", ok=(50.0,),
                                    bad=(0.0, 10.05, 20.0)),
    "run.switch_window": FieldDoc("s", "> 0, a whole multiple of `run.sample_interval`",
                                  ok=(100.0,), bad=(0.0, 55.0)),
    "run.runs": FieldDoc("runs", ">= 1", ok=(1,), bad=(0,)),
    "run.seed": FieldDoc("", "in [0, 2³²)", ok=(2**32 - 1,), bad=(-1, 2**32)),
    "run.backend": FieldDoc("", _choices(S.BACKENDS), ok=S.BACKENDS, bad=("tpu",)),
    "run.driver": FieldDoc("", _choices(S.DRIVERS), ok=S.DRIVERS, bad=("fast",)),
    "run.threads": FieldDoc("threads", f"in [0, {S.MAX_THREADS}] (0: all cores)", ok=(1,),
                            bad=(-1, S.MAX_THREADS + 1)),
    "model.interval_mean": FieldDoc("s", "unset, or > 0", ok=(7.0,), bad=(0.0,)),
    "model.interval_cv": FieldDoc("", "unset, or >= 0", ok=(0.0,), bad=(-0.1,)),
    "model.pucks_mean": FieldDoc("pucks", "unset, or >= 0", ok=(2.5,), bad=(-1.0,)),
    "model.robots_mean": FieldDoc("robots", "unset, or >= 0", ok=(0.7,), bad=(-1.0,)),
    "model.pucks_other_rate": FieldDoc("pucks", "unset, or >= 0; set together with "
                                       "`pucks_own_extra` and `robots_own_bias`", bad=(1.0,)),
    "model.pucks_own_extra": FieldDoc("pucks", "unset, or >= 0; set with the other two",
                                      bad=(1.0,)),
    "model.robots_own_bias": FieldDoc("", "unset, or > 0; set with the other two", bad=(1.0,)),
    "model.pucks_repeat": FieldDoc("correlation", "unset, or in [0, 1); needs the "
                                   "task-conditional fields", ok=(0.1,), bad=(1.0,),
                                   context=_CONDITIONAL),
    "model.robots_repeat": FieldDoc("correlation", "unset, or in [0, 1); needs the "
                                    "task-conditional fields", ok=(0.1,), bad=(1.0,),
                                    context=_CONDITIONAL),
    "model.pucks_repeat_decay": FieldDoc("", "unset, or in [0, 1); needs the "
                                         "task-conditional fields", ok=(0.5,), bad=(1.0,),
                                         context=_CONDITIONAL),
    "model.robots_repeat_decay": FieldDoc("", "unset, or in [0, 1); needs the "
                                          "task-conditional fields", ok=(0.0,), bad=(-0.1,),
                                          context=_CONDITIONAL),
    # schedule events: [[schedule.events]] tables, each a time and one action
    "schedule.events.time": FieldDoc(
        "s", "in (0, `run.duration`), strictly after the event before it",
        meaning="When the event acts: at the first tick at or after it, after every process "
                "due then (the sample taken at that time shows the state before it)."),
    "schedule.events.puck_fractions.puck_fractions": FieldDoc(
        "share", _SHARES,
        meaning="The new puck-type shares; the fewest pucks needed are recoloured, chosen "
                "uniformly at random (positions unchanged)."),
    "schedule.events.puck_fractions.source": FieldDoc(
        "", "unset, or the `name` of one of `pucks.sources`",
        meaning="With puck sources: the one source whose shares change (its pucks are "
                "recoloured, the others' not); unset, every source's shares become "
                "`puck_fractions`."),
    "schedule.events.pucks.source": FieldDoc(
        "", "unset, or the `name` of one of `pucks.sources`",
        meaning="With puck sources: the one source whose count becomes `count` (at its "
                "shares in force, new pucks in its region); unset, `count` is the new total, "
                "split over the sources in proportion to their counts (largest remainder)."),
    "schedule.events.fail.fraction": FieldDoc(
        "share", "in (0, 1]; exactly one of `fraction` and `count`",
        meaning="Share of the alive robots (of `task`, if given) that fail, rounded half up "
                "(0.5 of 7 is 4)."),
    "schedule.events.fail.count": FieldDoc(
        "robots", ">= 1 and <= the robots surely alive then; exactly one of `fraction` and "
                  "`count`",
        meaning="Number of alive robots (of `task`, if given) that fail; all of them when "
                "fewer are on `task`."),
    "schedule.events.fail.task": FieldDoc(
        "", "a name in `tasks.names`, or left out (any robot)",
        meaning="Fail only robots foraging this task."),
    "schedule.events.fail.mode": FieldDoc(
        "", _choices(S.FAIL_MODES),
        meaning='"stop": the robot halts where it is, its beacon dark (no camera sees it), '
                'still a sonar echo and an obstacle; "remove": it leaves the arena.'),
    "schedule.events.add.count": FieldDoc(
        "robots", ">= 1; the robots in the arena must still fit",
        meaning="New robots, at uniformly random free spots, with empty histories and a "
                "uniform heading; they take the lowest empty slots."),
    "schedule.events.add.task": FieldDoc(
        "", f'a name in `tasks.names`, or `"{S.RANDOM_TASK}"`',
        meaning="The new robots' task; \"random\": uniform over the tasks for each (not the "
                "initial fractions: a newcomer knows nothing)."),
    "schedule.events.pucks.count": FieldDoc(
        "pucks", ">= 1; the pucks must fit inside the wall clearance",
        meaning="The new puck count (all types): type counts nearest to the shares in force "
                "(largest remainder); surplus pucks are removed at random, new ones placed at "
                "random free spots."),
}

#: The scenario's sections in the order the reference lists them (``schedule`` separately).
SECTIONS = ("arena", "robots", "pucks", "tasks", "sensors", "controller", "run", "model")


def section_classes() -> dict[str, type]:
    """Section name -> dataclass, read from :class:`lmms.scenario.Scenario`'s fields."""
    hints = typing.get_type_hints(S.Scenario)
    return {f.name: hints[f.name] for f in dataclasses.fields(S.Scenario)}


def event_classes() -> dict[str, type]:
    """TOML action key -> event dataclass (:data:`lmms.scenario.EVENT_ACTIONS`)."""
    return {key: cls for cls, key in S.EVENT_ACTIONS.items()}


_FIELD_LINE = re.compile(r"^\s+(\w+)\s*:\s*\S")


def field_comments(cls: type) -> dict[str, str]:
    """Field name -> the text of the ``#:`` comment lines above it in ``cls``'s source. A
    field with no comment of its own directly below a commented one (no blank line between)
    shares that comment (``wander_straight_min`` / ``wander_straight_max``)."""
    out: dict[str, str] = {}
    pending: list[str] = []
    last = ""
    for line in inspect.getsource(cls).splitlines()[1:]:
        stripped = line.strip()
        if stripped.startswith("#:"):
            pending.append(stripped[2:].strip())
            continue
        m = _FIELD_LINE.match(line)
        if m and not stripped.startswith(("def ", "@", "#", '"')):
            if pending:
                last = " ".join(pending)
            out[m.group(1)] = last if (pending or last) else ""
            pending = []
            continue
        pending = []
        if not stripped or stripped.startswith(("def ", "@")):
            last = ""
    return {k: v for k, v in out.items() if v}


def _type_name(tp: Any) -> str:
    text = getattr(tp, "__name__", None) if not typing.get_args(tp) else None
    if text is None:
        text = str(tp).replace("typing.", "")
    return text.replace("NoneType", "None")


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _toml(value: Any) -> str:
    if value is dataclasses.MISSING:
        return "required"
    if value is None:
        return "unset"
    if isinstance(value, bool):
        return "`true`" if value else "`false`"
    if isinstance(value, str):
        return f'`"{value}"`'
    if isinstance(value, list):
        if value and dataclasses.is_dataclass(value[0]):
            return "the paper's two changes (below)"
        return "`[" + ", ".join(_toml(v).strip("`") for v in value) + "]`"
    return f"`{value!r}`"


_ROLE = re.compile(r":(?:mod|func|class|data|meth|attr):`~?([^`]+)`")


def _clean(text: str) -> str:
    """Docstring text as Markdown: Sphinx roles and double backquotes become code spans."""
    return _ROLE.sub(r"`\1`", text).replace("``", "`")


def _cell(text: str) -> str:
    return _clean(text).replace("|", "\\|").replace("\n", " ")


def _allowed(doc: FieldDoc) -> str:
    return doc.allowed() if callable(doc.allowed) else doc.allowed


def field_rows(prefix: str, cls: type, meanings: dict[str, str] | None = None) -> list[dict]:
    """One dict per field of ``cls``: key, type, default, unit, meaning, allowed (``meaning``
    empty and ``doc`` None where the field is undocumented; the test fails on those)."""
    hints = typing.get_type_hints(cls)
    comments = field_comments(cls) if meanings is None else meanings
    rows = []
    for f in dataclasses.fields(cls):
        key = f"{prefix}.{f.name}"
        doc = FIELDS.get(key)
        rows.append({
            "key": key, "name": f.name, "type": _type_name(hints[f.name]),
            "default": _default(f), "unit": doc.unit if doc else "",
            "meaning": (doc.meaning if doc and doc.meaning else comments.get(f.name, "")),
            "allowed": _allowed(doc) if doc else "", "doc": doc,
        })
    return rows


def all_rows() -> list[dict]:
    """Every documented field: the sections', then the schedule events'."""
    rows: list[dict] = []
    for name, cls in section_classes().items():
        if name != "schedule":
            rows += field_rows(name, cls)
    for action, cls in event_classes().items():
        for row in field_rows(f"schedule.events.{action}", cls, meanings={}):
            if row["name"] == "time":
                doc = FIELDS["schedule.events.time"]
                row.update(key="schedule.events.time", unit=doc.unit, meaning=doc.meaning,
                           allowed=_allowed(doc), doc=doc)
            rows.append(row)
    return rows


def _table(rows: list[dict], show_default: bool = True) -> list[str]:
    head = "| field | type | default | unit | meaning | allowed |" if show_default else \
        "| field | type | unit | meaning | allowed |"
    out = [head, "|" + "---|" * (6 if show_default else 5)]
    for r in rows:
        cells = [f"`{r['name']}`", f"`{r['type']}`"]
        if show_default:
            cells.append(_toml(r["default"]))
        cells += [r["unit"] or "—", _cell(r["meaning"]) or "**undocumented**",
                  _cell(r["allowed"]) or "**undocumented**"]
        out.append("| " + " | ".join(cells) + " |")
    return out


def scenario_reference() -> str:
    """The Markdown of every scenario field, section by section (generated)."""
    classes = section_classes()
    lines: list[str] = []
    for name in SECTIONS:
        cls = classes[name]
        lines += [f"## `[{name}]`", "", _clean(inspect.getdoc(cls)).replace("\n", " "), ""]
        lines += _table(field_rows(name, cls)) + [""]
    lines += ["## `[[schedule.events]]`", "",
              _clean(inspect.getdoc(S.ScheduleConfig)).replace("\n", " "), "",
              "Each `[[schedule.events]]` table holds `time` and exactly one action key; the "
              "default schedule is the paper's: `puck_fractions = [0.8, 0.2]` at 10 000 s and "
              "`[0.5, 0.5]` at 20 000 s. An empty list (`events = []` under `[schedule]`, or "
              "`sc.schedule.events = []`) keeps the initial shares for the whole run.", ""]
    time_doc = FIELDS["schedule.events.time"]
    lines += _table([{"name": "time", "type": "float", "default": dataclasses.MISSING,
                      "unit": time_doc.unit, "meaning": time_doc.meaning,
                      "allowed": _allowed(time_doc)}]) + [""]
    for action, cls in event_classes().items():
        rows = [r for r in field_rows(f"schedule.events.{action}", cls, meanings={})
                if r["name"] != "time"]
        inline = "[0.8, 0.2]" if action == "puck_fractions" else "{ ... }"
        lines += [f"### `{action} = {inline}`", "",
                  f"Python: `lmms.scenario.{cls.__name__}`. "
                  + _clean(inspect.getdoc(cls)).replace("\n", " "), ""]
        lines += _table(rows) + [""]
    return "\n".join(lines).rstrip() + "\n"


# -- command line -------------------------------------------------------------------------


def subparsers(parser: argparse.ArgumentParser | None = None) -> dict[str, argparse.ArgumentParser]:
    """Subcommand name -> its parser, from :func:`lmms.cli.build_parser` (or ``parser``)."""
    if parser is None:
        from lmms.cli import build_parser

        parser = build_parser()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _flag_default(action: argparse.Action) -> str:
    if isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
        return "—"
    d = action.default
    if d is None or d is argparse.SUPPRESS or d == []:
        return "—"
    return f"`{d}`"


def cli_reference() -> str:
    """The Markdown of every subcommand: its usage, description and arguments (generated)."""
    from lmms.cli import build_parser

    top = build_parser()
    top_flags = ", ".join(f"`{s}`" for a in top._actions for s in a.option_strings)
    lines: list[str] = [f"`lmms` itself takes {top_flags} and one of the subcommands below: "
                        + ", ".join(f"`{n}`" for n in subparsers(top)) + ".", ""]
    for name, p in subparsers(top).items():
        p.formatter_class = lambda prog: argparse.HelpFormatter(prog, width=100)
        usage = p.format_usage().strip().removeprefix("usage: ")
        lines += [f"## `lmms {name}`", "", "```text", usage, "```", ""]
        if p.description:
            lines += [_clean(p.description).replace("\n", " "), ""]
        lines += ["| argument | value | default | what it does |", "|---|---|---|---|"]
        for a in p._actions:
            if isinstance(a, argparse._HelpAction):
                continue
            flags = ", ".join(f"`{s}`" for s in a.option_strings) or f"`{a.metavar or a.dest}`"
            takes = a.nargs != 0
            metavar = a.metavar or (a.dest.upper() if a.option_strings else "")
            value = "—" if not takes or not a.option_strings else f"`{metavar}`"
            if a.choices is not None and a.option_strings:
                value = " \\| ".join(f"`{c}`" for c in a.choices)
            help_text = (a.help or "").replace("%(default)s", str(a.default))
            lines.append(f"| {flags} | {value} | {_flag_default(a)} | {_cell(help_text)} |")
        lines.append("")
    return "\n".join(lines).rstrip() + "\n"


#: Markers in a docs page that the build hook replaces with a generated page body.
GENERATED = {"<!-- lmms:scenario-fields -->": scenario_reference,
             "<!-- lmms:cli -->": cli_reference}


def fill(markdown: str) -> str:
    """``markdown`` with every marker of :data:`GENERATED` replaced by its generated text."""
    for marker, fn in GENERATED.items():
        if marker in markdown:
            markdown = markdown.replace(marker, fn())
    return markdown


def on_page_markdown(markdown, page, config, files):  # noqa: ARG001 (MkDocs' signature)
    """MkDocs hook: fill the generated parts of a page."""
    return fill(markdown)


_SPHINX_ROLE_HTML = re.compile(r":(?:mod|func|class|data|meth|attr|exc|obj):(<code>)~?")


def on_page_content(html, page, config, files):  # noqa: ARG001 (MkDocs' signature)
    """MkDocs hook: the docstrings' Sphinx roles (``:func:`x```) shown as plain code spans."""
    return _SPHINX_ROLE_HTML.sub(r"\1", html)


# -- the API reference's source tree --------------------------------------------------------

#: Where :func:`api_source_tree` puts the copy mkdocstrings reads (``paths`` in mkdocs.yml).
API_SOURCE = os.path.join("build", "api-src")


def api_source_tree(root: str | None = None) -> str:
    """A copy of the sources laid out as the installed package: ``lmms/`` with the top-level
    ``kernels/`` and ``models/`` as ``lmms/kernels`` and ``lmms/models`` (pyproject.toml's
    package-dir mapping), so that the API reference can name ``lmms.models.ode`` as users
    import it (the static reader of mkdocstrings knows nothing of the mapping, and it follows
    symbolic links back to where they point). Rebuilt at every build; returns its path."""
    import shutil

    root = os.path.abspath(root or os.path.join(os.path.dirname(__file__), ".."))
    top = os.path.join(root, API_SOURCE)
    pkg = os.path.join(top, "lmms")
    if os.path.isdir(top):
        shutil.rmtree(top)
    keep = shutil.ignore_patterns("__pycache__", "*.pyc")
    shutil.copytree(os.path.join(root, "lmms"), pkg, ignore=keep)
    for name in ("kernels", "models"):
        shutil.copytree(os.path.join(root, name), os.path.join(pkg, name), ignore=keep)
    return top


def on_config(config):
    """MkDocs hook: lay out the API reference's source tree again (``mkdocs serve`` calls this
    at every rebuild, so the copy follows the sources)."""
    api_source_tree(os.path.dirname(config["config_file_path"]))
    return config


if "mkdocs" in sys.modules:  # loaded by MkDocs: before mkdocstrings sets its search paths
    api_source_tree()


def main(argv: list[str] | None = None) -> int:
    """``python docs/hooks.py scenario|cli``: print the generated Markdown."""
    args = sys.argv[1:] if argv is None else argv
    pages = {"scenario": scenario_reference, "cli": cli_reference}
    if len(args) != 1 or args[0] not in pages:
        print("usage: python docs/hooks.py scenario|cli", file=sys.stderr)
        return 2
    sys.stdout.write(pages[args[0]]())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

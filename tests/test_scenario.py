"""Scenario: paper preset, dict/TOML round trips, validation rules, overrides."""

from __future__ import annotations

import math
import os
import random
from collections.abc import Callable

import pytest

from lmms.scenario import (
    ProportionChange,
    Scenario,
    ScenarioError,
    apply_overrides,
    dumps_toml,
    from_dict,
    load_scenario,
    loads_toml,
    save_scenario,
    to_dict,
    validate,
)

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    import tomli as tomllib


# --------------------------------------------------------------------------------------------
# The paper preset
# --------------------------------------------------------------------------------------------


def test_paper_preset_validates_and_has_the_papers_numbers() -> None:
    sc = Scenario.paper()
    assert validate(sc) is sc
    assert sc.robots.count == 20
    assert sc.pucks.count == 50
    assert sc.arena.area == 315.0
    assert sc.arena.radius == pytest.approx(10.01, abs=0.005)
    assert sc.tasks.names[0] == "red"
    assert sc.tasks.initial_puck_fractions == [0.3, 0.7]
    assert [ev.time for ev in sc.schedule.events] == [10000.0, 20000.0]
    assert [ev.puck_fractions[0] for ev in sc.schedule.events] == [0.8, 0.5]
    assert sc.run.duration == 30000.0
    assert sc.n_tasks == 2


@pytest.mark.parametrize("history", [10, 30, 50, 100])
def test_paper_history_sets_both_histories(history: int) -> None:
    sc = validate(Scenario.paper(history=history))
    assert sc.controller.puck_history == sc.controller.robot_history == history


def test_scenario_error_is_a_value_error() -> None:
    assert issubclass(ScenarioError, ValueError)


def test_copy_is_deep() -> None:
    sc = Scenario.paper()
    cp = sc.copy()
    assert cp == sc and cp is not sc
    cp.robots.initial_fractions[0] = 0.9
    cp.schedule.events[0].puck_fractions[0] = 0.1
    cp.tasks.names.append("blue")
    assert sc == Scenario.paper()


# --------------------------------------------------------------------------------------------
# Dicts
# --------------------------------------------------------------------------------------------


def test_dict_round_trip_and_shape() -> None:
    sc = Scenario.paper()
    d = to_dict(sc)
    assert set(d) == {
        "arena",
        "robots",
        "pucks",
        "tasks",
        "sensors",
        "controller",
        "schedule",
        "run",
    }
    assert d["schedule"] == {
        "events": [
            {"time": 10000.0, "puck_fractions": [0.8, 0.2]},
            {"time": 20000.0, "puck_fractions": [0.5, 0.5]},
        ]
    }
    assert from_dict(d) == sc
    d["robots"]["initial_fractions"][0] = 0.0  # a deep copy: the scenario is untouched
    assert sc.robots.initial_fractions == [0.5, 0.5]


def test_partial_dict_overrides_only_what_it_names() -> None:
    sc = from_dict({"robots": {"count": 40}, "arena": {"area": 400}})
    expected = Scenario()
    expected.robots.count = 40
    expected.arena.area = 400.0
    assert sc == expected
    assert isinstance(sc.arena.area, float)
    assert from_dict({}) == Scenario()


def test_schedule_events_replace_the_whole_schedule() -> None:
    sc = from_dict({"schedule": {"events": [{"time": 500, "puck_fractions": [1, 0]}]}})
    assert sc.schedule.events == [ProportionChange(500.0, [1.0, 0.0])]
    assert from_dict({"schedule": {"events": []}}).schedule.events == []


@pytest.mark.parametrize(
    ("d", "message"),
    [
        ({"robots": {"cont": 3}}, "unknown key 'robots.cont' (did you mean 'robots.count'?)"),
        ({"robot": {"count": 3}}, "unknown section 'robot' (did you mean 'robots'?)"),
        ({"robots": {"puck_history": 3}}, "(did you mean 'controller.puck_history'?)"),
        ({"level": {"kind": "ode"}}, "unknown section 'level'"),
        ({"run": {"zzzzzz": 1}}, "unknown key 'run.zzzzzz'"),
        (
            {"schedule": {"events": [{"tme": 5, "puck_fractions": [0.5, 0.5]}]}},
            "unknown key 'schedule.events[0].tme' (did you mean 'schedule.events[0].time'?)",
        ),
        ({"schedule": {"events": [{"time": 5}]}}, "schedule.events[0]"),
        ({"schedule": {"events": [5]}}, "schedule.events[0] must be a table"),
        ({"schedule": {"events": {"time": 5}}}, "schedule.events must be a list"),
        ({"robots": 5}, "robots must be a table"),
        ({"robots": {"count": "abc"}}, "robots.count must be an integer, got 'abc'"),
        ({"robots": {"count": 20.0}}, "robots.count must be an integer, got 20.0"),
        ({"robots": {"count": True}}, "robots.count must be an integer, got true"),
        ({"robots": {"diameter": False}}, "robots.diameter must be a number, got false"),
        ({"robots": {"diameter": "0.3"}}, "robots.diameter must be a number, got '0.3'"),
        ({"robots": {"diameter": math.inf}}, "robots.diameter must be a finite number"),
        ({"robots": {"diameter": math.nan}}, "robots.diameter must be a finite number"),
        ({"controller": {"grasp_any_type": 1}}, "controller.grasp_any_type must be true or"),
        ({"run": {"backend": 3}}, "run.backend must be a string, got 3"),
        ({"tasks": {"names": "red"}}, "tasks.names must be a list of strings, got 'red'"),
        ({"tasks": {"names": ["red", 2]}}, "tasks.names[1] must be a string, got 2"),
        ({"robots": {"initial_fractions": 0.5}}, "robots.initial_fractions must be a list of"),
        ({"robots": {"initial_fractions": [0.5, "x"]}}, "robots.initial_fractions[1] must be a"),
    ],
)
def test_from_dict_rejects_unknown_keys_and_bad_types(d: dict, message: str) -> None:
    with pytest.raises(ScenarioError) as info:
        from_dict(d)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_no_suggestion_when_nothing_is_close() -> None:
    with pytest.raises(ScenarioError) as info:
        from_dict({"robots": {"qqqqqqqq": 1}})
    assert str(info.value) == "unknown key 'robots.qqqqqqqq'"


def test_from_dict_validates() -> None:
    with pytest.raises(ScenarioError, match=r"robots\.count must be >= 1, got -5"):
        from_dict({"robots": {"count": -5}})


# --------------------------------------------------------------------------------------------
# Validation rules: every rule has a rejected case naming its field
# --------------------------------------------------------------------------------------------


def _set(path: str, value: object) -> Callable[[Scenario], None]:
    section, key = path.split(".")

    def mutate(sc: Scenario) -> None:
        setattr(getattr(sc, section), key, value)

    return mutate


def _event(i: int, key: str, value: object) -> Callable[[Scenario], None]:
    def mutate(sc: Scenario) -> None:
        setattr(sc.schedule.events[i], key, value)

    return mutate


def _three_tasks(sc: Scenario) -> None:
    sc.tasks.names = ["red", "green", "blue"]


RULES: list[tuple[str, Callable[[Scenario], None], str]] = [
    ("area=0", _set("arena.area", 0.0), "arena.area"),
    ("area<0", _set("arena.area", -1.0), "arena.area"),
    ("count=-5", _set("robots.count", -5), "robots.count must be >= 1, got -5"),
    ("count=0", _set("robots.count", 0), "robots.count"),
    ("count float", _set("robots.count", 20.0), "robots.count must be an integer"),
    ("diameter", _set("robots.diameter", 0.0), "robots.diameter"),
    ("cruise<=0", _set("robots.cruise_speed", 0.0), "robots.cruise_speed"),
    ("cruise>max", _set("robots.cruise_speed", 0.6), "robots.cruise_speed must be <="),
    ("max_speed", _set("robots.max_speed", 0.0), "robots.max_speed"),
    ("max_turn", _set("robots.max_turn_rate_deg", 0.0), "robots.max_turn_rate_deg"),
    ("rf length", _set("robots.initial_fractions", [1.0]), "robots.initial_fractions"),
    ("rf range", _set("robots.initial_fractions", [1.2, -0.2]), "robots.initial_fractions[0]"),
    ("rf sum", _set("robots.initial_fractions", [0.5, 0.6]), "robots.initial_fractions"),
    ("pf length", _set("tasks.initial_puck_fractions", [0.3, 0.3, 0.4]), "initial_puck"),
    ("pf range", _set("tasks.initial_puck_fractions", [-0.5, 1.5]), "initial_puck_fractions[0]"),
    ("pf sum", _set("tasks.initial_puck_fractions", [0.3, 0.3]), "tasks.initial_puck_fractions"),
    ("ev length", _event(0, "puck_fractions", [1.0]), "schedule.events[0].puck_fractions"),
    ("ev range", _event(1, "puck_fractions", [2.0, -1.0]), "schedule.events[1].puck_fractions"),
    ("ev sum", _event(1, "puck_fractions", [0.5, 0.4]), "schedule.events[1].puck_fractions"),
    ("pucks.count", _set("pucks.count", 0), "pucks.count"),
    ("pucks.diameter", _set("pucks.diameter", 0.0), "pucks.diameter"),
    ("puck>gripper", _set("pucks.diameter", 0.16), "pucks.diameter must be < sensors.gripper"),
    ("3 tasks, 2 shares", _three_tasks, "robots.initial_fractions must have 3 entries"),
    ("1 task", _set("tasks.names", ["red"]), "tasks.names must have 2 to 16 entries"),
    ("17 tasks", _set("tasks.names", [f"t{i}" for i in range(17)]),
     "tasks.names must have 2 to 16 entries"),
    ("weights length", _set("tasks.weights", [1.0, 2.0, 3.0]), "tasks.weights must be empty"),
    ("weight <= 0", _set("tasks.weights", [1.0, 0.0]), "tasks.weights[1] must be > 0"),
    ("colours length", _set("tasks.colours", ["red"]), "tasks.colours must be empty"),
    ("colour empty", _set("tasks.colours", ["red", " "]), "tasks.colours[1]"),
    ("unknown rule", _set("controller.rule", "jones2004"), "controller.rule must be one of"),
    ("same names", _set("tasks.names", ["red", "red"]), "tasks.names must be distinct"),
    ("empty name", _set("tasks.names", ["red", ""]), "tasks.names[1]"),
    ("sonar_count", _set("sensors.sonar_count", 0), "sensors.sonar_count"),
    ("sonar_fov=0", _set("sensors.sonar_fov_deg", 0.0), "sensors.sonar_fov_deg"),
    ("sonar_fov>360", _set("sensors.sonar_fov_deg", 361.0), "sensors.sonar_fov_deg"),
    ("sonar_range", _set("sensors.sonar_range", 0.0), "sensors.sonar_range"),
    ("camera_fov=0", _set("sensors.camera_fov_deg", 0.0), "sensors.camera_fov_deg"),
    ("camera_fov=360", _set("sensors.camera_fov_deg", 360.0), "sensors.camera_fov_deg"),
    ("camera_range", _set("sensors.camera_range", 0.0), "sensors.camera_range"),
    ("gripper_depth", _set("sensors.gripper_depth", 0.0), "sensors.gripper_depth"),
    ("gripper_width", _set("sensors.gripper_width", 0.0), "sensors.gripper_width"),
    ("puck_history", _set("controller.puck_history", 0), "controller.puck_history must be >= 1"),
    ("robot_history", _set("controller.robot_history", 0), "controller.robot_history"),
    ("observation", _set("controller.observation_distance", 0.0), "observation_distance"),
    ("straight_min", _set("controller.wander_straight_min", 0.0), "wander_straight_min"),
    ("straight_max", _set("controller.wander_straight_max", 1.0), "wander_straight_max"),
    ("turn_min", _set("controller.wander_turn_min", 0.0), "controller.wander_turn_min"),
    ("turn_max", _set("controller.wander_turn_max", 0.5), "controller.wander_turn_max"),
    ("rate_min<0", _set("controller.wander_turn_rate_min_deg", -1.0), "wander_turn_rate_min"),
    ("rate_max<min", _set("controller.wander_turn_rate_max_deg", 10.0), "wander_turn_rate_max"),
    ("rate_max>bound", _set("controller.wander_turn_rate_max_deg", 91.0), "wander_turn_rate_max"),
    ("servo_gain", _set("controller.servo_gain", 0.0), "controller.servo_gain"),
    ("avoid=0", _set("controller.avoid_turn_rate_deg", 0.0), "controller.avoid_turn_rate_deg"),
    ("avoid>bound", _set("controller.avoid_turn_rate_deg", 91.0), "avoid_turn_rate_deg must be"),
    ("grasp type", _set("controller.grasp_any_type", 1), "controller.grasp_any_type"),
    ("ev time=0", _event(0, "time", 0.0), "schedule.events[0].time"),
    ("ev time<0", _event(0, "time", -5.0), "schedule.events[0].time"),
    ("ev time=dur", _event(1, "time", 30000.0), "schedule.events[1].time"),
    ("ev order", _event(1, "time", 5000.0), "schedule.events[1].time must be greater"),
    ("ev equal", _event(1, "time", 10000.0), "schedule.events[1].time"),
    ("duration", _set("run.duration", 0.0), "run.duration"),
    ("dt=0", _set("run.dt", 0.0), "run.dt"),
    ("dt>1", _set("run.dt", 2.0), "run.dt must be <= 1"),
    ("sample=0", _set("run.sample_interval", 0.0), "run.sample_interval"),
    ("sample%dt", _set("run.sample_interval", 0.15), "run.sample_interval must be a whole mult"),
    ("window=0", _set("run.switch_window", 0.0), "run.switch_window"),
    ("window%dt", _set("run.switch_window", 50.05), "run.switch_window must be a whole multiple"),
    ("window%sample", _set("run.switch_window", 55.0), "run.switch_window"),
    ("duration%sample", _set("run.duration", 29995.0), "run.duration must be a whole multiple"),
    ("runs", _set("run.runs", 0), "run.runs"),
    ("seed<0", _set("run.seed", -1), "run.seed"),
    ("seed>=2^32", _set("run.seed", 2**32), "run.seed"),
    ("seed float", _set("run.seed", 1.0), "run.seed must be an integer"),
    ("backend", _set("run.backend", "tpu"), "run.backend must be one of 'cpu', 'gpu'"),
    ("driver", _set("run.driver", "fast"), "run.driver"),
    ("threads", _set("run.threads", -1), "run.threads"),
    ("robots fit", _set("robots.count", 5000), "robots.count=5000 robots of diameter 0.3 do not"),
    ("pucks fit", _set("pucks.count", 100000), "pucks.count=100000 pucks of diameter"),
]


@pytest.mark.parametrize(("mutate", "message"), [r[1:] for r in RULES], ids=[r[0] for r in RULES])
def test_validate_rejects(mutate: Callable[[Scenario], None], message: str) -> None:
    sc = Scenario.paper()
    mutate(sc)
    with pytest.raises(ScenarioError) as info:
        validate(sc)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_exact_messages() -> None:
    sc = Scenario.paper()
    sc.tasks.names = ["a", "b", "c"]
    with pytest.raises(ScenarioError) as info:
        validate(sc)
    assert str(info.value) == (
        "robots.initial_fractions must have 3 entries (one per task in tasks.names), got 2"
    )
    sc = Scenario.paper()
    sc.controller.puck_history = 0
    with pytest.raises(ScenarioError) as info:
        validate(sc)
    assert str(info.value) == "controller.puck_history must be >= 1, got 0"
    sc = Scenario.paper()
    sc.robots.count = 2000
    with pytest.raises(ScenarioError) as info:
        validate(sc)
    limit = math.floor(0.5 * 315.0 / (math.pi * (0.15 + 0.05) ** 2))
    assert str(info.value) == (
        f"robots.count=2000 robots of diameter 0.3 do not fit in an arena of area 315.0 m^2 "
        f"(at most {limit})"
    )


def test_validate_accepts_edge_values() -> None:
    sc = Scenario.paper()
    sc.robots.cruise_speed = sc.robots.max_speed
    sc.sensors.sonar_fov_deg = 360.0
    sc.controller.wander_turn_rate_min_deg = 0.0
    sc.controller.wander_turn_rate_max_deg = sc.robots.max_turn_rate_deg
    sc.controller.wander_straight_max = sc.controller.wander_straight_min
    sc.run.dt = 1.0
    sc.run.seed = 2**32 - 1
    sc.run.driver = "robot"
    sc.run.backend = "gpu"
    sc.robots.initial_fractions = [0.1 + 0.2, 0.7]  # sums to 1 within rounding only
    sc.tasks.initial_puck_fractions = [1, 0]  # ints are fine for float fields
    sc.schedule.events = []
    sc.robots.count = math.floor(0.5 * 315.0 / (math.pi * 0.2**2))
    assert validate(sc) is sc


def test_validate_does_not_clamp() -> None:
    sc = Scenario.paper()
    sc.robots.cruise_speed = 0.7
    with pytest.raises(ScenarioError):
        validate(sc)
    assert sc.robots.cruise_speed == 0.7


# --------------------------------------------------------------------------------------------
# TOML
# --------------------------------------------------------------------------------------------


def _modified() -> Scenario:
    sc = Scenario.paper(history=30)
    sc.arena.area = 123.456789012345678
    sc.robots.count = 7
    sc.robots.initial_fractions = [0.1, 0.9]
    sc.sensors.sonar_range = 1 / 3
    sc.controller.servo_gain = 1e-7
    sc.controller.observation_distance = 0.1
    sc.controller.grasp_any_type = False
    sc.tasks.names = ['ro"t\\', "grün\té"]
    sc.schedule.events = [
        ProportionChange(5000.0, [0.1, 0.9]),
        ProportionChange(12345.6789, [1 / 3, 2 / 3]),
        ProportionChange(25000.5, [0.0, 1.0]),
    ]
    sc.run.dt = 0.05
    sc.run.seed = 2**32 - 1
    sc.run.backend = "gpu"
    return validate(sc)


@pytest.mark.parametrize("sc", [Scenario.paper(), _modified()], ids=["paper", "modified"])
def test_toml_round_trip(sc: Scenario) -> None:
    text = dumps_toml(sc)
    assert tomllib.loads(text) == to_dict(sc)
    assert loads_toml(text) == sc


def test_toml_layout() -> None:
    text = dumps_toml(_modified())
    assert text.count("[[schedule.events]]") == 3
    for section in ("arena", "robots", "pucks", "tasks", "sensors", "controller", "run"):
        assert f"\n[{section}]\n" in text
    assert "servo_gain = 1e-07\n" in text
    assert "observation_distance = 0.1\n" in text


def test_toml_round_trip_empty_schedule() -> None:
    sc = Scenario.paper()
    sc.schedule.events = []
    assert loads_toml(dumps_toml(sc)) == sc


def test_toml_floats_round_trip_exactly() -> None:
    rng = random.Random(1)
    for _ in range(200):
        sc = Scenario.paper()
        sc.controller.servo_gain = rng.uniform(0.0, 1.0) * 10.0 ** rng.randint(-300, 300)
        if sc.controller.servo_gain == 0.0:
            continue
        assert loads_toml(dumps_toml(sc)).controller.servo_gain == sc.controller.servo_gain


def test_loads_toml_partial_and_int_for_float() -> None:
    sc = loads_toml("[robots]\ncount = 30\n[arena]\narea = 400\n")
    assert sc.robots.count == 30
    assert sc.arena.area == 400.0 and isinstance(sc.arena.area, float)
    assert sc.pucks == Scenario().pucks


def test_loads_toml_errors_name_the_source() -> None:
    with pytest.raises(ScenarioError, match=r"^my\.toml: robots\.count must be >= 1, got 0$"):
        loads_toml("[robots]\ncount = 0\n", source="my.toml")
    with pytest.raises(ScenarioError, match=r"^my\.toml: unknown section 'level'"):
        loads_toml("[level]\nkind = 'ode'\n", source="my.toml")


def test_malformed_toml_file_names_file_and_line(tmp_path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[robots]\ncount = 20\ndiameter 0.3\n", encoding="utf-8")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert message.startswith(f"{path}: line 3, column ")
    assert "Expected '='" in message
    assert "(at line" not in message
    assert "\n" not in message


def test_malformed_toml_at_end_of_file(tmp_path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text('[run]\nbackend = "cpu', encoding="utf-8")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(info.value).startswith(f"{path}: line 2")


def test_bad_values_in_file_name_the_file(tmp_path) -> None:
    path = tmp_path / "s.toml"
    path.write_text("[robots]\ncont = 20\n", encoding="utf-8")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(info.value) == f"{path}: unknown key 'robots.cont' (did you mean 'robots.count'?)"


def test_missing_file(tmp_path) -> None:
    with pytest.raises(ScenarioError, match="nope.toml"):
        load_scenario(tmp_path / "nope.toml")


def test_save_and_load(tmp_path) -> None:
    path = tmp_path / "scenario.toml"
    sc = _modified()
    save_scenario(sc, path)
    assert load_scenario(path) == sc
    assert load_scenario(str(path)) == sc
    save_scenario(Scenario.paper(), path)  # overwrite in place
    assert load_scenario(path) == Scenario.paper()
    assert os.listdir(tmp_path) == ["scenario.toml"]  # no temporary file left behind


def test_save_failure_leaves_no_temp_file(tmp_path) -> None:
    target = tmp_path / "dir"
    target.mkdir()
    (target / "x").write_text("keep")
    with pytest.raises(OSError):
        save_scenario(Scenario.paper(), target)  # a non-empty directory cannot be replaced
    assert sorted(os.listdir(tmp_path)) == ["dir"]


# --------------------------------------------------------------------------------------------
# Overrides
# --------------------------------------------------------------------------------------------


def test_overrides_parse_toml_values_and_bare_strings() -> None:
    sc = apply_overrides(
        Scenario.paper(),
        [
            "robots.count=40",
            "robots.diameter=0.25",
            "arena.area=400",
            "controller.grasp_any_type=false",
            'tasks.names=["a","b"]',
            "robots.initial_fractions=[1, 0]",
            "run.backend=gpu",
            'run.driver="env"',
            " run.seed = 7 ",
        ],
    )
    assert sc.robots.count == 40
    assert sc.robots.diameter == 0.25
    assert sc.arena.area == 400.0 and isinstance(sc.arena.area, float)
    assert sc.controller.grasp_any_type is False
    assert sc.tasks.names == ["a", "b"]
    assert sc.robots.initial_fractions == [1.0, 0.0]
    assert sc.run.backend == "gpu"
    assert sc.run.driver == "env"
    assert sc.run.seed == 7


def test_overrides_schedule_events_inline_tables() -> None:
    sc = apply_overrides(
        Scenario.paper(), ["schedule.events=[{time = 100, puck_fractions = [0.5, 0.5]}]"]
    )
    assert sc.schedule.events == [ProportionChange(100.0, [0.5, 0.5])]


def test_later_override_wins() -> None:
    sc = apply_overrides(Scenario.paper(), ["robots.count=40", "robots.count=41"])
    assert sc.robots.count == 41


def test_overrides_do_not_mutate_input() -> None:
    sc = Scenario.paper()
    out = apply_overrides(sc, ["robots.count=40", "robots.initial_fractions=[0.2, 0.8]"])
    assert sc == Scenario.paper()
    assert out is not sc
    out.tasks.names[0] = "blue"
    out.schedule.events[0].puck_fractions[0] = 0.0
    assert sc == Scenario.paper()
    assert apply_overrides(sc, []) == sc


@pytest.mark.parametrize(
    ("item", "message"),
    [
        ("robots.cont=3", "unknown key 'robots.cont' (did you mean 'robots.count'?)"),
        ("robot.count=3", "unknown section 'robot' (did you mean 'robots'?)"),
        ("robots.count", "override 'robots.count' must have the form section.key=value"),
        ("count=3", "must have the form section.key=value"),
        ("robots.count=abc", "robots.count must be an integer, got 'abc'"),
        ("robots.count=4.0", "robots.count must be an integer, got 4.0"),
        ("robots.count=", "robots.count must be an integer, got ''"),
        ("controller.grasp_any_type=yes", "controller.grasp_any_type must be true or false"),
        ("robots.count=-5", "robots.count must be >= 1, got -5"),
        ("run.backend=tpu", "run.backend must be one of"),
        ("tasks.names=[a,b]", "tasks.names must be a list of strings"),
    ],
)
def test_bad_overrides(item: str, message: str) -> None:
    sc = Scenario.paper()
    with pytest.raises(ScenarioError) as info:
        apply_overrides(sc, [item])
    assert message in str(info.value)
    assert sc == Scenario.paper()

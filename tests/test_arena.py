"""Arenas beyond the paper's circle: geometry as scenario data, and the robot in that world.

One maze (a rectangle with thin and thick walls, pillars and a block) is compiled once per
driver: hand-placed tests (sonar ranges to walls and obstacles, lines of sight blocked by
them) use the env-parallel world; a long run in both drivers checks that no robot crosses a
wall, no puck is placed or respawns in an obstacle or nearer than its clearance, and that
the two drivers agree bit for bit. Bad input is refused with one line naming the field.
"""

import math
import subprocess
import sys

import numpy as np
import pytest
from hand_placed import put_robot

from lmms import arena
from lmms.scenario import Scenario, ScenarioError, dumps_toml, from_dict, loads_toml, to_dict

E = 4  # every world here: one size class of environments (one engine per driver)

MAZE_OBSTACLES = [
    {"kind": "wall", "start": [0.0, -5.0], "end": [0.0, 2.0], "thickness": 0.1},
    {"kind": "wall", "start": [-7.0, 1.5], "end": [-3.0, 1.5], "thickness": 0.2},
    {"kind": "disc", "x": 3.5, "y": 2.5, "radius": 0.5},
    {"kind": "rectangle", "x": 4.0, "y": -2.5, "width": 2.0, "height": 1.5, "angle_deg": 20.0},
    {"kind": "disc", "x": -4.0, "y": -2.5, "radius": 0.3},
]


def maze(**arena_fields) -> Scenario:
    """A 14 m x 10 m rectangle with MAZE_OBSTACLES, 12 robots and 16 pucks."""
    d = to_dict(Scenario.paper(history=5))
    d["arena"].update(shape="rectangle", width=14.0, height=10.0,
                      obstacles=[dict(o) for o in MAZE_OBSTACLES])
    d["arena"].update(arena_fields)
    d["robots"]["count"] = 12
    d["pucks"].update(count=16, wall_clearance=0.5)
    d["run"]["duration"] = 1000.0
    d["schedule"]["events"] = []
    return from_dict(d)


# ------------------------------------------------------------------ scenario data


def test_default_arena_is_written_as_before_and_round_trips():
    """The paper's circle writes ``area`` alone (the scenario file is unchanged); other
    shapes and obstacles round-trip through TOML with only the fields their kind uses."""
    text = dumps_toml(Scenario())
    assert "[arena]\narea = 315.0\n\n[robots]" in text
    sc = maze()
    text = dumps_toml(sc)
    assert loads_toml(text) == sc
    assert text.count("[[arena.obstacles]]") == len(MAZE_OBSTACLES)
    assert 'kind = "disc"\nx = 3.5\ny = 2.5\nradius = 0.5\n' in text


def test_geometry_areas_and_floor():
    """Floor area: the rectangle's less the obstacles'; the even-odd floor test knows the
    block's inside from the outside and the outside of the rectangle."""
    sc = maze()
    g = arena.build(sc.arena)
    walls = 7.0 * 0.1 + math.pi * 0.05 ** 2 + 4.0 * 0.2 + math.pi * 0.1 ** 2
    assert g.area == pytest.approx(140.0 - walls - math.pi * 0.25 - 3.0 - math.pi * 0.09)
    assert sc.arena.radius == pytest.approx(math.hypot(7.0, 5.0))
    fl = arena.floor_parity(g, [4.0, 6.0, 7.5, -6.0], [-2.5, -4.0, 0.0, 4.0])
    assert fl.tolist() == [False, True, False, True]


@pytest.mark.parametrize("change,needle", [
    ({"shape": "polygon", "vertices": [[0, 0], [4, 4], [4, 0], [0, 4]]},
     "arena.vertices is self-intersecting"),
    ({"shape": "polygon", "vertices": [[0, 0], [4, 0]]}, "arena.vertices needs at least 3"),
    ({"obstacles": [{"kind": "disc", "x": 9.0, "y": 0.0, "radius": 0.5}]},
     "arena.obstacles[0] (disc at (9.0, 0.0)) lies (partly) outside the arena"),
    ({"obstacles": [{"kind": "rectangle", "x": 6.5, "y": 0.0, "width": 2.0, "height": 1.0}]},
     "arena.obstacles[0] (rectangle"),
    ({"obstacles": [{"kind": "rectangle", "x": 0.0, "y": 0.0, "width": 2.0, "height": 2.0},
                    {"kind": "rectangle", "x": 1.0, "y": 1.0, "width": 2.0, "height": 2.0}]},
     "arena.obstacles[1] (rectangle at (1.0, 1.0)) overlaps arena.obstacles[0]"),
    ({"obstacles": [{"kind": "blob"}]}, "arena.obstacles[0].kind must be one of"),
    ({"shape": "square"}, "arena.shape must be one of"),
    ({"obstacles": [{"kind": "wall", "start": [1.0, 1.0], "end": [1.0, 1.0]}]},
     "arena.obstacles[0] has start == end"),
    ({"run.dt": 0.4}, "run.dt=0.4 s lets a robot at robots.max_speed=0.5 m/s move"),
])
def test_bad_arena_is_refused_naming_the_field(change, needle):
    d = to_dict(Scenario())
    d["arena"].update(shape="rectangle", width=14.0, height=10.0)
    if "run.dt" in change:
        d["run"]["dt"] = change["run.dt"]
        d["run"].update(duration=400.0, sample_interval=4.0, switch_window=40.0)
        d["schedule"]["events"] = []
    else:
        d["arena"].update(change)
    with pytest.raises(ScenarioError) as err:
        from_dict(d)
    assert needle in str(err.value)


def test_bodies_that_do_not_fit_the_free_floor_are_refused():
    """The fit checks count the free floor, not the outline: a rectangle mostly filled by a
    block holds fewer robots and pucks."""
    d = to_dict(Scenario())
    d["arena"].update(shape="rectangle", width=6.0, height=6.0, obstacles=[
        {"kind": "rectangle", "x": 0.0, "y": 0.0, "width": 5.0, "height": 5.0}])
    d["pucks"]["wall_clearance"] = 0.05
    with pytest.raises(ScenarioError, match=r"robots\.count=20 robots .* do not fit in the"):
        from_dict(d)
    d["robots"]["count"] = 2
    d["pucks"]["count"] = 200
    with pytest.raises(ScenarioError, match=r"pucks\.count=200 pucks"):
        from_dict(d)


@pytest.mark.parametrize("arena_text,needle", [
    ('[arena]\nshape = "polygon"\nvertices = [[0.0, 0.0], [4.0, 4.0], [4.0, 0.0], '
     '[0.0, 4.0]]\n', "arena.vertices is self-intersecting"),
    ('[arena]\nshape = "map"\nmap = "no-plan.png"\n', "arena.map="),
    ('[arena]\narea = 315.0\n\n[[pucks.sources]]\nname = "out"\nshape = "disc"\nx = 30.0\n'
     "count = 50\n", "pucks.sources[0] ('out', a disc at (30.0, 0.0)) has no free floor"),
])
def test_cli_refuses_a_bad_arena_with_one_line(tmp_path, arena_text, needle):
    """exit 2, one line naming the field, nothing runs (no output directory)."""
    f = tmp_path / "bad.toml"
    f.write_text(dumps_toml(Scenario()).replace("[arena]\narea = 315.0\n", arena_text))
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "lmms.cli", "run", str(f), "--quiet", "--out",
                        str(out)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 2, p.stderr
    assert needle in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and not out.exists()


def test_well_mixed_levels_take_walled_arenas_only_calibrated():
    """The DES and ODE levels run a walled arena with the observation model measured there
    (lmms calibrate), or for a caller that calibrates first (lmms compare); not on the
    open circle's geometric defaults."""
    from lmms.models.common import check_scenario

    with pytest.raises(ValueError, match="only with the observation model measured there"):
        check_scenario(maze())
    check_scenario(maze(), will_calibrate=True)
    sc = maze()
    sc.model.interval_mean, sc.model.pucks_mean, sc.model.robots_mean = 8.0, 1.5, 0.6
    check_scenario(sc)


# ------------------------------------------------------------------ kernels


@pytest.fixture
def maze_world(ti_runtime):
    """The maze's env-driver world, reset; built as one of :func:`_maze_pair` (the robot
    world first, then this one: the same field ids, and kernels, as every pair of the
    maze), both closed after the test, so the next test of the maze takes them from the
    pool (no compile, no cache load)."""
    worlds = _maze_pair(maze(), 5)
    w = worlds["env"]
    w.reset()
    yield w
    for v in worlds.values():
        v.close()


def _maze_pair(sc, seed: int) -> dict:
    """The maze's env-driver world and its robot-driver world (one tick per launch), open
    together (``World.side_by_side``: taken from the pool, or built so that the pair's
    kernels are found in the cache)."""
    from lmms.kernels.world import World

    env, robot = World.side_by_side(dict(sc=sc, n_envs=E, seed=seed, driver="env"),
                                    dict(sc=sc, n_envs=E, seed=seed, driver="robot",
                                         grid_serial=False))
    return {"env": env, "robot": robot}


def blank(w):
    """Every robot removed, every puck slot empty, histories' triggers reset."""
    st = w.state()
    st["alive"][:] = 0
    st["ptype"][:] = -1
    st["px"][:] = 0.0
    st["py"][:] = 0.0
    st["odo"][:] = 0.0
    st["tick"][:] = 0
    st["avoid_dir"][:] = 0
    st["wphase"][:] = 0
    st["wtimer"][:] = 100.0
    st["wrate"][:] = 0.0
    st["last_obs"][:] = -1
    st["heading"][:] = 0.0
    st["hc"][:] = 1.0
    st["hs"][:] = 0.0
    st["task"][:] = 0
    return st


def test_sonar_range_to_walls_and_obstacles_is_exact(maze_world):
    """Hand-placed robots: the echo of a thin wall, a pillar, the outer wall and a wall seen
    obliquely is the gap from the body surface, to 1 mm, at the right bearing; a wall
    behind the robot is not heard."""
    from lmms.kernels.sensors import FAR

    w = maze_world
    rr = w.RR
    cases = [  # (x, y, heading, expected gap or None, expected bearing)
        (-0.8, -1.0, 0.0, 0.8 - 0.05 - rr, 0.0),  # thin wall (x = 0, 0.1 thick) ahead
        (2.2, 2.5, 0.0, 1.3 - 0.5 - rr, 0.0),  # pillar of radius 0.5
        (6.0, 0.0, 0.0, 1.0 - rr, 0.0),  # the outer wall at x = 7
        (-0.8, -1.0, math.pi / 4, 0.8 - 0.05 - rr, -math.pi / 4),  # the thin wall, oblique
        (-0.6, -1.0, math.pi, None, 0.0),  # the thin wall is behind
        (-5.0, 0.9, math.pi / 2, 0.6 - 0.1 - rr, 0.0),  # thick wall (0.2) at y = 1.5
        (-4.0, -3.5, math.pi / 2, 1.0 - 0.3 - rr, 0.0),  # the small pillar
        (4.0, 0.0, -math.pi / 2, None, 0.0),  # the block is out of range (its top ~1.05 m)
    ]
    for start in range(0, len(cases), E):
        st = blank(w)
        for e, (x, y, h, _, _) in enumerate(cases[start:start + E]):
            put_robot(st, e, 0, x, y, heading=h)
        w.load_state(st)
        w.clear()
        son = w.sonar_readings()
        for e, (*_, gap, bear) in enumerate(cases[start:start + E]):
            d, b = son[e, 0]
            if gap is None:
                assert d == pytest.approx(FAR), (start + e, d)
            else:
                assert abs(d - gap) < 1e-3, (start + e, d, gap)
                assert abs(b - bear) < 1e-3, (start + e, b, bear)


def test_a_puck_or_robot_behind_a_wall_is_neither_recorded_nor_servoed_to(maze_world):
    """Red pucks 3.5 m ahead of a red forager due to observe: behind the thin wall (env 0)
    and behind the pillar (env 2) they are not recorded and not servoed to; with the line
    of sight clear (env 1) the puck is both. A robot beacon behind the wall (env 3) is not
    recorded."""
    from lmms.kernels.world import VISUAL_SERVOING

    w = maze_world
    st = blank(w)
    put_robot(st, 0, 0, -2.0, -2.0, odo=2.5)
    st["px"][0, 0], st["py"][0, 0], st["ptype"][0, 0] = 1.5, -2.0, 0
    put_robot(st, 1, 0, -2.0, 3.5, odo=2.5)
    st["px"][1, 0], st["py"][1, 0], st["ptype"][1, 0] = 1.5, 3.5, 0
    put_robot(st, 2, 0, 1.0, 2.5, odo=2.5)
    st["px"][2, 0], st["py"][2, 0], st["ptype"][2, 0] = 5.0, 2.5, 0
    put_robot(st, 3, 0, -2.0, -3.0, odo=2.5)
    put_robot(st, 3, 1, 1.5, -3.0, heading=math.pi / 2)
    w.load_state(st)
    w.clear()
    w.advance(1)
    beh = w.state()["beh"]
    m = w.metrics()
    assert m["obs"][:3].tolist() == [1, 1, 1] and m["obs"][3] >= 1
    assert m["pseen"][:3].tolist() == [0, 1, 0]
    assert [beh[e, 0] == VISUAL_SERVOING for e in range(3)] == [False, True, False]
    assert m["rseen"][3] == 0


def _check_free(geom, st, rr, puck_clear, where):
    alive = st["alive"] != 0
    x, y = st["rx"][alive], st["ry"][alive]
    assert arena.floor_parity(geom, x, y).all(), where
    assert arena.clearance(geom, x, y).min() >= rr - 1e-4, where
    have = st["ptype"] >= 0
    px, py = st["px"][have], st["py"][have]
    assert arena.floor_parity(geom, px, py).all(), where
    assert arena.clearance(geom, px, py).min() >= puck_clear - 1e-4, where


def _crossed(geom, x0, y0, x1, y1):
    """Did any move (x0, y0) -> (x1, y1) cross a capsule's centreline?"""
    c = geom.caps
    c = c[(c[:, 0] != c[:, 2]) | (c[:, 1] != c[:, 3])]  # discs: the clearance test's
    moves = np.column_stack([x0, y0, x1, y1])
    return arena.segments_cross(moves[(x0 != x1) | (y0 != y1)], c[:, :4]).any()


def test_maze_no_robot_crosses_a_wall_and_pucks_respawn_on_free_floor(ti_runtime):
    """10^4 ticks of the maze in both drivers (the robot driver one tick per launch), the
    sonar nearly blind so that robots run into walls: every 20 ticks no robot moved across
    a wall, every robot clears every wall by its radius,
    every puck lies on the floor at its clearance (placement, respawn, and robots and pucks
    added half-way), and the drivers' states and metrics are identical."""
    sc = maze()
    geom = arena.build(sc.arena)
    worlds = _maze_pair(sc, 5)
    try:
        for w in worlds.values():
            w.reset()
            # a 2-cm sonar: with the paper's 1 m, Avoiding turns every robot away long before
            # it reaches a wall, and the collision test would go unexercised (checked: with
            # wall collisions switched off this test still passed)
            w.sonar_range = 0.02
            w.sonar_reach2 = (0.02 + 2.0 * w.RR) ** 2
        clear = worlds["env"].puck_clear
        rr = worlds["env"].RR
        prev = {k: w.state() for k, w in worlds.items()}
        _check_free(geom, prev["env"], rr, clear, "placement")
        for chunk in range(500):
            for k, w in worlds.items():
                if chunk == 250:  # robots leave and join, pucks go and come: free floor only
                    for e in range(E):
                        g = np.random.default_rng([e, 29])
                        w.fail_robots(e, [0, 1], mode="remove")
                        w.add_robots(e, [0, 1], g)
                        w.set_puck_count(e, 10, g)
                        w.set_puck_count(e, 16, g)
                    p = prev[k] = w.state()
                    _check_free(geom, p, rr, clear, (k, "perturbed"))
                w.advance(20)
                st = w.state()
                p = prev[k]
                alive = st["alive"] != 0
                assert not _crossed(geom, p["rx"][alive], p["ry"][alive], st["rx"][alive],
                                    st["ry"][alive]), (k, chunk)
                _check_free(geom, st, rr, clear, (k, chunk))
                prev[k] = st
            if chunk % 100 == 99:
                for key in prev["env"]:
                    assert np.array_equal(prev["env"][key], prev["robot"][key]), (chunk, key)
        ma, mb = worlds["env"].metrics(), worlds["robot"].metrics()
        for key in ma:
            assert np.array_equal(ma[key], mb[key]), key
        assert ma["collected"].sum() > 20  # pucks were taken and respawned
        assert ma["respawn_fail"].sum() == 0 and ma["obs"].sum() > 0
    finally:
        for w in worlds.values():
            w.close()


# ------------------------------------------------------------------ puck sources

SOURCES = [  # in the maze: a turned rectangle, a triangle, a disc
    {"name": "west", "shape": "rectangle", "x": -4.0, "y": -3.0, "width": 4.0, "height": 3.0,
     "angle_deg": 30.0, "count": 8, "fractions": [1.0, 0.0]},
    {"name": "east", "shape": "polygon", "vertices": [[1.0, -4.0], [6.0, 4.0], [1.0, 4.0]],
     "count": 5, "fractions": [0.0, 1.0]},
    {"name": "north", "shape": "disc", "x": -4.0, "y": 3.0, "radius": 1.5, "count": 3},
]


def maze_sources(events=()) -> Scenario:
    """The maze with SOURCES (16 pucks: 8 red, 5 green, 3 at the initial shares)."""
    d = to_dict(maze())
    d["pucks"]["sources"] = [dict(s) for s in SOURCES]
    d["schedule"]["events"] = list(events)
    return from_dict(d)


def test_puck_sources_round_trip_and_set_the_shares_in_force():
    """Sources and a puck_fractions event naming one round-trip through TOML with only the
    fields their shape uses; the shares in force are the sources' weighted by their counts;
    without sources nothing about the scenario's text or dict changes."""
    from lmms.schedule import shares_in_force, source_shares_in_force

    assert "sources" not in to_dict(Scenario())["pucks"]
    assert "[[pucks.sources]]" not in dumps_toml(Scenario())
    sc = maze_sources([{"time": 500.0, "puck_fractions": [0.5, 0.5], "source": "east"}])
    text = dumps_toml(sc)
    assert loads_toml(text) == sc and from_dict(to_dict(sc)) == sc
    assert text.count("[[pucks.sources]]") == 3
    assert 'name = "north"\nshape = "disc"\nx = -4.0\ny = 3.0\nradius = 1.5\ncount = 3\n' in text
    assert 'puck_fractions = [0.5, 0.5]\nsource = "east"\n' in text
    per = source_shares_in_force(sc)
    assert per == [[[1.0, 0.0], [0.0, 1.0], [0.3, 0.7]], [[1.0, 0.0], [0.5, 0.5], [0.3, 0.7]]]
    assert shares_in_force(sc)[0] == pytest.approx([(8 + 0.9) / 16, (5 + 2.1) / 16])
    assert shares_in_force(sc)[1] == pytest.approx([(8 + 2.5 + 0.9) / 16, (2.5 + 2.1) / 16])


@pytest.mark.parametrize("change,needle", [
    ({0: {"x": 30.0}}, "pucks.sources[0] ('west', a rectangle at (30.0, -3.0)) has no free "
     "floor at the pucks' clearance"),
    ({2: {"x": 4.0, "y": -2.5, "radius": 0.7}}, "pucks.sources[2] ('north', a disc at (4.0, "
     "-2.5)) has no free floor"),
    ({0: {"count": 7}}, "pucks.sources counts add up to 15, not to pucks.count=16"),
    ({1: {"name": "west"}}, "pucks.sources[1].name='west' is not distinct"),
    ({1: {"vertices": [[1.0, -4.0], [6.0, 4.0], [6.0, -4.0], [1.0, 4.0]]}},
     "pucks.sources[1].vertices is self-intersecting"),
    ({2: {"shape": "blob"}}, "pucks.sources[2].shape must be one of rectangle, disc, polygon, "
     "colour"),
    ({2: {"shape": "colour", "colour": "#ff0000"}}, "pucks.sources[2].shape='colour' takes a "
     "colour of the floor plan, but arena.shape is 'rectangle'"),
    ({0: {"fractions": [0.5]}}, "pucks.sources[0].fractions must have 2 entries"),
    ({2: {"count": 12}, 0: {"count": 0}}, "pucks.sources[0].count must be >= 1"),
    ({"event": {"time": 10.0, "puck_fractions": [0.5, 0.5], "source": "south"}},
     "schedule.events[0].source must be one of 'west', 'east', 'north'"),
    ({"event": {"time": 10.0, "pucks": {"count": 10}, "source": "south"}},
     "schedule.events[0].source must be one of 'west', 'east', 'north'"),
    ({"event": {"time": 10.0, "pucks": {"count": 400}, "source": "north"}},
     "schedule.events[0].pucks brings source 'north' (pucks.sources[2]) to 400 pucks, which "
     "do not fit"),
    ({"event": {"time": 10.0, "fail": {"count": 1}, "source": "west"}},
     "schedule.events[0].source belongs to puck_fractions and pucks events"),
])
def test_bad_puck_sources_are_refused_naming_the_field(change, needle):
    d = to_dict(maze())
    d["pucks"]["sources"] = [dict(s) for s in SOURCES]
    for k, v in change.items():
        if k == "event":
            d["schedule"]["events"] = [v]
        else:
            d["pucks"]["sources"][k].update(v)
    with pytest.raises(ScenarioError) as err:
        from_dict(d)
    assert needle in str(err.value)


def test_puck_sources_in_the_paper_circle_and_the_well_mixed_levels():
    """A source in the paper's circle is checked against the circle's wall clearance; the
    DES and ODE levels take sources only with a measured observation model, and see the
    shares of all pucks (well mixed): a DES run's puck shares are the sources' weighted."""
    from lmms.models.common import check_scenario
    from lmms.models.des import simulate_des

    d = to_dict(Scenario())
    d["pucks"]["sources"] = [{"name": "rim", "shape": "disc", "x": 9.5, "y": 0.0,
                              "radius": 0.5, "count": 50}]
    with pytest.raises(ScenarioError, match=r"pucks.sources\[0\] \('rim'.* has no free floor"):
        from_dict(d)
    d["pucks"]["sources"][0].update(x=0.0, radius=3.0)
    with pytest.raises(ValueError, match="only with the observation model measured there"):
        check_scenario(from_dict(d))
    sc = maze_sources([{"time": 500.0, "puck_fractions": [0.5, 0.5], "source": "east"}])
    sc.model.interval_mean, sc.model.pucks_mean, sc.model.robots_mean = 8.0, 1.5, 0.6
    res = simulate_des(sc, runs=1, seed=3)
    want = [(8 + 0.9) / 16, (8 + 2.5 + 0.9) / 16]
    assert res.puck_fraction[0, [0, -1], 0] == pytest.approx(want)


def _region_counts(sc, st) -> np.ndarray:
    """(E, K, sources + 1): the active robots on each task in each source's region (the
    first holding it), then in none, from the state's positions (host side, float64)."""
    regions = [arena.source_region(src, sc.arena) for src in sc.pucks.sources]
    E, N = st["rx"].shape
    bucket = np.full((E, N), len(regions))
    for k in reversed(range(len(regions))):
        inside = regions[k].inside(st["rx"].ravel(), st["ry"].ravel()).reshape(E, N)
        bucket[inside] = k
    out = np.zeros((E, sc.n_tasks, len(regions) + 1), np.int64)
    for e, i in zip(*np.nonzero(st["alive"] == 1), strict=True):
        out[e, st["task"][e, i], bucket[e, i]] += 1
    return out


def _check_sources(w, st, geom, where):
    """Every source's pucks inside its region at the clearance; returns each source's type
    counts (summed over environments)."""
    counts = []
    for (name, lo, hi), src in zip(w.puck_sources(), w.sc.pucks.sources, strict=True):
        live = st["ptype"][:, lo:hi].ravel() >= 0  # a source's spare slots are empty
        x, y = st["px"][:, lo:hi].ravel()[live], st["py"][:, lo:hi].ravel()[live]
        assert arena.source_region(src, w.sc.arena).inside(x, y).all(), (where, name)
        assert arena.floor_parity(geom, x, y).all(), (where, name)
        assert arena.clearance(geom, x, y).min() >= w.puck_clear - 1e-4, (where, name)
        counts.append(np.bincount(st["ptype"][:, lo:hi].ravel()[live], minlength=2).tolist())
    return counts


def test_pucks_of_a_source_respawn_inside_it_in_both_drivers(ti_runtime):
    """The maze with three sources (a turned rectangle of red pucks, a triangle of green
    ones, a disc at 30 % red), 2 000 ticks in both drivers (the maze's engines: nothing new
    compiles, and the maze test's closed worlds are taken from the pool): every
    250 ticks each source's pucks lie inside its region on free floor at the clearance, its
    type counts unchanged; a puck_fractions event naming one source
    recolours that source's pucks only; at every sample the robots per task per region
    (``metrics()["regions"]``) are those of the robots' positions, and sum to the robots
    per task; the drivers agree bit for bit."""
    from lmms.runner import apply_event

    sc = maze_sources([{"time": 150.0, "puck_fractions": [0.6, 0.4], "source": "east"}])
    geom = arena.build(sc.arena)
    worlds = _maze_pair(sc, 7)
    try:
        for w in worlds.values():
            w.reset()
        start = _check_sources(worlds["env"], worlds["env"].state(), geom, "placed")
        assert start == [[4 * 8, 0], [0, 4 * 5], [4 * 1, 4 * 2]]
        for chunk in range(8):
            if chunk == 4:
                for w in worlds.values():
                    apply_event(w, sc, sc.schedule.events[0], 0)
            for w in worlds.values():
                w.advance(250)
            st = worlds["env"].state()
            want = start if chunk < 4 else [[32, 0], [4 * 3, 4 * 2], [4, 8]]
            assert _check_sources(worlds["env"], st, geom, chunk) == want, chunk
            other = worlds["robot"].state()
            for key in st:
                assert np.array_equal(st[key], other[key]), (chunk, key)
            s = 250 * (chunk + 1) // worlds["env"].ticks_per_sample
            if 250 * (chunk + 1) % worlds["env"].ticks_per_sample == 0:
                want_regions = _region_counts(sc, st)
                for w in worlds.values():
                    assert np.array_equal(w.metrics()["regions"][:, s], want_regions), chunk
        m = worlds["env"].metrics()
        assert m["collected"].sum() > 20 and m["respawn_fail"].sum() == 0
        assert np.array_equal(m["regions"].sum(axis=-1), m["robots"])
        assert m["regions"][..., :3].sum() > 0 and m["regions"][..., 3].sum() > 0
        assert np.array_equal(m["regions"], worlds["robot"].metrics()["regions"])
    finally:
        for w in worlds.values():
            w.close()


def test_puck_count_events_change_a_source_or_split_over_them(ti_runtime):
    """``pucks`` events with sources: one naming a source sets its count (east: 5 -> 8
    green pucks, in its region), one naming none splits the new total over the sources in
    proportion to their counts (19 -> 10: 4, 4, 2 by largest remainder, each at its own
    shares); the shares in force are weighted by the counts in force, the well-mixed levels
    see the totals; both drivers alike (the maze's engines)."""
    from lmms.models.common import schedule_phases, swarm_events
    from lmms.runner import apply_event
    from lmms.scenario import source_counts_in_force, source_slots
    from lmms.schedule import shares_in_force, source_shares_in_force

    sc = maze_sources([{"time": 50.0, "pucks": {"count": 8}, "source": "east"},
                       {"time": 100.0, "pucks": {"count": 10}}])
    assert loads_toml(dumps_toml(sc)) == sc
    assert 'pucks = { count = 8 }\nsource = "east"\n' in dumps_toml(sc)
    assert source_counts_in_force(sc) == [[8, 5, 3], [8, 8, 3], [4, 4, 2]]
    assert source_slots(sc) == [(0, 8), (8, 16), (16, 19)]
    assert shares_in_force(sc)[2] == pytest.approx([(4 + 0.6) / 10, (4 + 1.4) / 10])
    assert [ev.count for _, ev in swarm_events(sc)] == [19, 10]
    assert len(schedule_phases(sc)[0]) == 3
    geom = arena.build(sc.arena)
    shares = source_shares_in_force(sc)
    worlds = _maze_pair(sc, 13)
    try:
        for w in worlds.values():
            w.reset()
            assert w.P >= 19
        want = [[[32, 0], [0, 20], [4, 8]], [[32, 0], [0, 32], [4, 8]],
                [[16, 0], [0, 16], [4, 4]]]
        for k in range(3):
            if k:
                for w in worlds.values():
                    apply_event(w, sc, sc.schedule.events[k - 1], k - 1, shares[k])
            st = worlds["env"].state()
            assert _check_sources(worlds["env"], st, geom, k) == want[k], k
            for w in worlds.values():
                w.advance(300)
            st = worlds["env"].state()
            assert _check_sources(worlds["env"], st, geom, k) == want[k], k
            other = worlds["robot"].state()
            for key in st:
                assert np.array_equal(st[key], other[key]), (k, key)
    finally:
        for w in worlds.values():
            w.close()


def test_a_failed_respawn_lands_on_free_floor_in_both_drivers(ti_runtime):
    """One source of all 16 pucks, a 120 m square over the 14 m x 10 m maze (free floor on
    about 0.8 % of it: 64 draws all miss more than half the time): every failed respawn
    (counted) goes to a fallback cell, so after every 250 ticks every puck lies on free
    floor at the clearance and inside the arena, in both drivers, bit for bit alike (the
    maze's engines)."""
    d = to_dict(maze())
    d["pucks"]["sources"] = [{"name": "all", "shape": "rectangle", "x": 0.0, "y": 0.0,
                              "width": 120.0, "height": 120.0, "count": 16}]
    sc = from_dict(d)
    geom = arena.build(sc.arena)
    worlds = _maze_pair(sc, 11)
    try:
        for w in worlds.values():
            w.reset()
        for chunk in range(4):
            for w in worlds.values():
                w.advance(250)
            st = worlds["env"].state()
            _check_sources(worlds["env"], st, geom, chunk)
            other = worlds["robot"].state()
            for key in st:
                assert np.array_equal(st[key], other[key]), (chunk, key)
        m = worlds["env"].metrics()
        # about 0.56 of the respawns fail: with ~50 collected, none failing is a 1e-17 chance
        assert m["collected"].sum() > 20
        assert m["respawn_fail"].sum() >= 0.25 * m["collected"].sum()
        assert np.array_equal(m["respawn_fail"], worlds["robot"].metrics()["respawn_fail"])
    finally:
        for w in worlds.values():
            w.close()


# ------------------------------------------------------------------ floor plans from an image


def _plan(path, wall_cols=(4,), door_rows=(6, 7), rows=8, cols=10):
    """A rows x cols floor plan PNG: white floor, a black wall down each of ``wall_cols``
    except at ``door_rows``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image

    img = np.ones((rows, cols))
    for c in wall_cols:
        img[:, c] = 0.0
        img[list(door_rows), c] = 1.0
    matplotlib.image.imsave(path, img, cmap="gray", vmin=0.0, vmax=1.0)
    return path


def test_floor_plan_walls_are_the_dark_pixels_exactly(tmp_path):
    """A 10 x 8 pixel plan at 0.5 m a pixel (5 m x 4 m), a wall one pixel wide down column 4
    with a door in the bottom two rows: the floor's boundary is 8 merged segments, every
    pixel centre is floor exactly where the pixel is light, the floor area is the light
    pixels', and a point's clearance is its distance to the nearest pixel side; a scenario
    file's relative map path is relative to the file."""
    _plan(tmp_path / "plan.png")
    (tmp_path / "sc.toml").write_text(
        '[arena]\nshape = "map"\nmap = "plan.png"\nmap_resolution = 0.5\n\n'
        "[robots]\ncount = 2\n\n[pucks]\ncount = 4\nwall_clearance = 0.3\n")
    from lmms.scenario import load_scenario

    sc = load_scenario(tmp_path / "sc.toml")
    assert sc.arena.map == str(tmp_path / "plan.png")
    g = arena.build(sc.arena)
    assert len(g.caps) == 8 and (g.parity == 1).all() and (g.caps[:, 4] == 0).all()
    assert g.bbox == (-2.5, -2.0, 2.5, 2.0) and g.area == pytest.approx(74 * 0.25)
    rows, cols = np.mgrid[0:8, 0:10]
    x, y = -2.5 + (cols + 0.5) * 0.5, 2.0 - (rows + 0.5) * 0.5
    wall = (cols == 4) & (rows < 6)
    assert (arena.floor_parity(g, x.ravel(), y.ravel()) == ~wall.ravel()).all()
    # pixel (row 2, col 2): 0.75 m from the wall's west side at x = -0.5
    assert arena.clearance(g, [-1.25], [0.75])[0] == pytest.approx(0.75)
    # in the door (row 6, col 4): 0.25 m from the wall's end at y = -1 and from the bottom
    assert arena.clearance(g, [-0.25], [-1.25])[0] == pytest.approx(0.25)
    assert loads_toml(dumps_toml(sc)) == sc


@pytest.mark.parametrize("arena_text,needle", [
    ('shape = "map"\nmap = "missing.png"\n', "arena.map="),
    ('shape = "map"\nmap = "dark.png"\n', "has no floor: every one of its 80 pixels is dark"),
    ('shape = "map"\nmap = "plan.png"\nmap_resolution = 0.0\n', "arena.map_resolution must be"),
    ('shape = "map"\n', "arena.map must name a floor plan image"),
    ('map = "plan.png"\n', "arena.map is set but arena.shape is 'circle'"),
    ('shape = "map"\nmap = "bad.png"\n', "cannot be read as an image"),
    ('shape = "map"\nmap = "plan.png"\nmap_resolution = 0.2\n\n[pucks]\nwall_clearance = 0.1\n',
     "robots.count=20 robots of diameter 0.3 do not fit in the"),
])
def test_bad_floor_plans_are_refused_naming_the_field(tmp_path, arena_text, needle):
    _plan(tmp_path / "plan.png")
    _plan(tmp_path / "dark.png", wall_cols=range(10), door_rows=())
    (tmp_path / "bad.png").write_bytes(b"not a png")
    (tmp_path / "sc.toml").write_text("[arena]\n" + arena_text)
    from lmms.scenario import load_scenario

    with pytest.raises(ScenarioError) as err:
        load_scenario(tmp_path / "sc.toml")
    assert needle in str(err.value) and "\n" not in str(err.value)


RED, GREEN = (1.0, 0.0, 0.0), (0.0, 128 / 255, 0.0)


def colour_plan(path, res: float = 1.4, more=()) -> Scenario:
    """The floor plan of :func:`_plan` (a wall down column 4 with a door in rows 6-7) with a
    red patch (rows 1-3, columns 0-2) and a green one (rows 1-6, columns 6-8), ``res`` m a
    pixel, the maze's obstacles but its first wall on top (at 1.4 m a pixel the maze's
    engine: 14 m x 11.2 m), 6 red pucks on the red pixels and 10 green on the green."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image

    img = np.ones((8, 10, 3))
    img[:, 4] = 0.0
    img[6:8, 4] = 1.0
    img[1:4, 0:3] = RED
    img[1:7, 6:9] = GREEN
    for r, c, rgb in more:
        img[r, c] = rgb
    matplotlib.image.imsave(path, img)
    d = to_dict(maze())
    d["arena"] = {"shape": "map", "map": str(path), "map_resolution": res,
                  "obstacles": [dict(o) for o in MAZE_OBSTACLES[1:]]}
    d["pucks"]["sources"] = [
        {"name": "red", "shape": "colour", "colour": "#ff0000", "count": 6,
         "fractions": [1.0, 0.0]},
        {"name": "green", "shape": "colour", "colour": "#008000", "count": 10,
         "fractions": [0.0, 1.0]}]
    return from_dict(d)


def test_puck_sources_by_colour_of_the_floor_plan(tmp_path, ti_runtime):
    """A source by colour is exactly its pixels (coloured pixels are floor, the walls stay
    the dark grey pixels), round-trips through TOML, and in the kernels (the maze's engine:
    nothing compiles) its pucks are placed and respawn on its pixels' free floor, with the
    robots per region counted as their positions say."""
    from lmms.kernels.world import World

    sc = colour_plan(tmp_path / "colours.png")
    assert loads_toml(dumps_toml(sc)) == sc
    assert 'shape = "colour"\ncolour = "#ff0000"\ncount = 6\n' in dumps_toml(sc)
    g = arena.build(sc.arena)
    rows, cols = np.mgrid[0:8, 0:10]
    x, y = -7.0 + (cols + 0.5) * 1.4, 5.6 - (rows + 0.5) * 1.4
    wall = (cols == 4) & (rows < 6)
    plan = arena.outline_geometry(sc.arena)  # the pixels' walls (no obstacles)
    assert len(plan.caps) == 8
    assert (arena.floor_parity(plan, x.ravel(), y.ravel()) == ~wall.ravel()).all()
    red = arena.source_region(sc.pucks.sources[0], sc.arena)
    assert (red.inside(x.ravel(), y.ravel()) == ((rows < 4) & (rows >= 1) & (cols < 3)).ravel()
            ).all()
    assert red.area == pytest.approx(9 * 1.4 ** 2) and len(red.edges) == 4
    green = arena.source_region(sc.pucks.sources[1], sc.arena)
    assert green.inside([3.5], [0.0])[0] and not green.inside([-3.5], [3.0])[0]
    pair = _maze_pair(sc, 3)  # the maze's kernels, as the pair builds them
    w = pair["env"]
    try:
        assert w.engine_key() == World._configured(maze(), E, driver="env").engine_key()
        w.reset()
        collected = 0
        for chunk in range(4):
            w.advance(250)
            st = w.state()
            _check_sources(w, st, g, chunk)
            if chunk % 2 == 1:
                s = 250 * (chunk + 1) // w.ticks_per_sample
                assert np.array_equal(w.metrics()["regions"][:, s], _region_counts(sc, st))
        m = w.metrics()
        collected = int(m["collected"].sum())
        assert collected > 5 and m["respawn_fail"].sum() == 0
    finally:
        for v in pair.values():
            v.close()


@pytest.mark.parametrize("change,needle", [
    ({"colour": "#0000ff"}, "pucks.sources[0].colour='#0000ff': no pixel of arena.map="),
    ({"colour": "reddish"}, "pucks.sources[0].colour must be a colour ('#rrggbb' or a colour "
     "name), got 'reddish'"),
    ({"colour": "#00ff00"}, "pucks.sources[0] ('red', the colour '#00ff00' of arena.map) has "
     "no free floor"),
])
def test_bad_colour_sources_are_refused_naming_the_field(tmp_path, change, needle):
    """No pixel of the colour (the message lists the map's colours), not a colour, and a
    colour whose pixels have no free floor (one 1.4 m pixel boxed in by wall pixels and the
    image's border, 0.75 m of clearance)."""
    sc = colour_plan(tmp_path / "colours.png", more=[(7, 9, (0.0, 1.0, 0.0)),
                                                     (6, 9, (0.0, 0.0, 0.0)),
                                                     (7, 8, (0.0, 0.0, 0.0))])
    d = to_dict(sc)
    d["pucks"]["wall_clearance"] = 0.75
    d["pucks"]["sources"][0].update(change)
    with pytest.raises(ScenarioError) as err:
        from_dict(d)
    assert needle in str(err.value) and "\n" not in str(err.value)
    if "no pixel" in needle:
        assert "its coloured pixels are #008000, #ff0000, #00ff00" in str(err.value)


def test_region_columns_of_timeseries_round_trip(tmp_path):
    """With puck sources, timeseries.csv has a robots_in_<source> column per source and a
    robots_outside_sources column (the rows as without: run x time x task); load gives
    the counts back, to_dataframe equals the file, concat joins them; without sources the
    file is as it was."""
    import pandas as pd

    from lmms.result import Result, concat

    sc = maze_sources()
    R, S, K = 2, 3, 2
    g = np.random.default_rng(4)
    reg = g.integers(0, 5, size=(R, S, K, 4))
    robots = reg.sum(-1)
    alive = robots.sum(-1)
    res = Result(scenario=sc, times=np.arange(S) * 10.0,
                 robot_fraction=robots / alive[..., None], puck_fraction=np.full((R, S, K), 0.5),
                 alive=alive, collected=g.integers(0, 3, size=(R, S, K)),
                 window_starts=np.zeros(1), switches=np.zeros((R, 1), np.int64),
                 observations=np.ones(R, np.int64), pucks_seen=np.ones(R, np.int64),
                 robots_seen=np.ones(R, np.int64), region_robots=reg)
    res.save(tmp_path / "r")
    head = (tmp_path / "r" / "timeseries.csv").read_text().splitlines()[0]
    assert head == ("run,time,task,robot_fraction,puck_fraction,alive,collected,"
                    "robots_in_west,robots_in_east,robots_in_north,robots_outside_sources")
    back = Result.load(tmp_path / "r")
    assert np.array_equal(back.region_robots, reg)
    pd.testing.assert_frame_equal(back.to_dataframe(),
                                  pd.read_csv(tmp_path / "r" / "timeseries.csv"))
    assert concat([back, back]).region_robots.shape == (2 * R, S, K, 4)
    try:
        import xarray  # noqa: F401  (optional: the xarray extra)
    except ImportError:
        pass
    else:
        ds = back.to_xarray()
        assert ds["region_robots"].sel(region="outside_sources").shape == (R, S, K)
    res.region_robots = None
    res.save(tmp_path / "plain")
    assert Result.load(tmp_path / "plain").region_robots is None
    assert (tmp_path / "plain" / "timeseries.csv").read_text().splitlines()[0] == (
        "run,time,task,robot_fraction,puck_fraction,alive,collected")


def test_render_draws_a_floor_plan_and_the_puck_sources():
    """lmms render's arena axes for examples/two_rooms.toml: the plan's wall pixels as an
    image over the floor, the image's extent the arena's box, and one dashed outline per
    source in its pucks' colour."""
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lmms import render
    from lmms.scenario import load_scenario

    sc = load_scenario(Path(__file__).resolve().parents[1] / "examples" / "two_rooms.toml")
    fig, ax = plt.subplots()
    try:
        render._arena_axes(ax, render.arena_radius(sc), sc)
        (img,) = ax.images
        assert img.get_extent() == pytest.approx([-12.0, 12.0, -6.6, 6.6])
        assert int((img.get_array()[..., 3] > 0).sum()) == 234  # the wall's pixels
        dashed = [p for p in ax.patches if p.get_linestyle() not in ("solid", "-")]
        assert len(dashed) == 2
        colours = [matplotlib.colors.to_hex(p.get_edgecolor()) for p in dashed]
        assert colours == [matplotlib.colors.to_hex(c) for c in ("tab:red", "tab:green")]
    finally:
        plt.close(fig)

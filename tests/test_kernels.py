"""Hand-placed worlds for each behaviour and sensor, the history ring buffer against a deque,
and the kernel transition rule against lmms.rule.

One small probe scenario (3 robots, 4 pucks) is compiled once; each test uses one environment
per case (VMAS style), with unused robots removed (alive = 0) and unused puck slots empty
(type -1).
"""

import math
from collections import deque

import numpy as np
import pytest
import taichi as ti
from hand_placed import put_puck, put_robot

from lmms.rule import switch_probability_counts
from lmms.scenario import Scenario

E = 16


def probe_scenario() -> Scenario:
    sc = Scenario.paper(history=5)
    sc.robots.count = 3
    sc.pucks.count = 4
    sc.run.duration = 100.0
    sc.schedule.events = []
    return sc


@pytest.fixture
def world(ti_runtime):
    from lmms.kernels.world import World

    w = World(probe_scenario(), E, seed=7)
    w.reset()
    yield w
    w.close()


def blank(w):
    """State with every robot removed, every puck slot empty, odometry 0, tick 0."""
    st = w.state()
    st["alive"][:] = 0
    st["ptype"][:] = -1
    st["px"][:] = 0.0
    st["py"][:] = 0.0
    st["odo"][:] = 0.0
    st["tick"][:] = 0
    st["avoid_dir"][:] = 0
    st["wphase"][:] = 0
    st["wtimer"][:] = 100.0  # a long straight stretch: wandering goes straight ahead
    st["wrate"][:] = 0.0
    st["last_obs"][:] = -1
    st["rx"][:] = np.array([-100.0, 100.0, 200.0])  # far apart (only matters if alive)
    st["ry"][:] = 0.0
    st["heading"][:] = 0.0
    st["hc"][:] = 1.0
    st["hs"][:] = 0.0
    st["task"][:] = 0
    return st


def load(w, st):
    w.load_state(st)
    w.clear()


def step(w, n=1):
    w.advance(n)
    return w.state()


def test_wall_distance_triggers_avoiding(world):
    """Sonar: a wall 0.9 m ahead of the body triggers Avoiding, 1.1 m does not."""
    w = world
    st = blank(w)
    for e, gap in enumerate([0.9, 1.1, 0.5, 1.5]):
        put_robot(st, e, 0, w.R - w.RR - gap, 0.0, heading=0.0)
    load(w, st)
    beh = step(w)["beh"]
    from lmms.kernels.world import AVOIDING

    assert beh[0, 0] == AVOIDING
    assert beh[1, 0] != AVOIDING
    assert beh[2, 0] == AVOIDING
    assert beh[3, 0] != AVOIDING


def test_robot_distance_triggers_avoiding(world):
    """Sonar: another robot 0.9 m (surface to surface) ahead triggers Avoiding, 1.1 m not;
    behind the robot (outside the front 180 degrees) it is not seen."""
    from lmms.kernels.world import AVOIDING

    w = world
    st = blank(w)
    d = 2 * w.RR
    put_robot(st, 0, 0, 0.0, 0.0)
    put_robot(st, 0, 1, d + 0.9, 0.0, heading=math.pi)
    put_robot(st, 1, 0, 0.0, 0.0)
    put_robot(st, 1, 1, d + 1.1, 0.0, heading=math.pi / 2)
    put_robot(st, 2, 0, 0.0, 0.0)
    put_robot(st, 2, 1, -(d + 0.5), 0.0, heading=math.pi)  # behind robot 0
    put_robot(st, 3, 0, 0.0, 0.0)
    put_robot(st, 3, 1, 0.0, d + 0.5, heading=math.pi / 2)  # at +90 degrees: in the ring
    load(w, st)
    beh = step(w)["beh"]
    assert beh[0, 0] == AVOIDING
    assert beh[1, 0] != AVOIDING
    assert beh[2, 0] != AVOIDING
    assert beh[3, 0] == AVOIDING


def test_avoiding_turns_away_from_the_echo(world):
    w = world
    st = blank(w)
    put_robot(st, 0, 0, 0.0, 0.0)
    put_robot(st, 0, 1, 0.8, 0.5)  # ahead-left
    put_robot(st, 1, 0, 0.0, 0.0)
    put_robot(st, 1, 1, 0.8, -0.5)  # ahead-right
    load(w, st)
    st = step(w, 3)
    assert st["heading"][0, 0] < 0.0  # turned right
    assert st["heading"][1, 0] > 0.0  # turned left
    # turning in place: no translation while avoiding
    assert st["rx"][0, 0] == 0.0 and st["rx"][1, 0] == 0.0


@pytest.mark.parametrize("angle,dist,seen", [
    (29.0, 3.0, True), (31.0, 3.0, False), (-29.0, 3.0, True), (-31.0, 3.0, False),
    (0.0, 4.9, True), (0.0, 5.1, False), (10.0, 4.9, True), (10.0, 5.1, False),
])
def test_camera_cone_for_servoing_and_observing(world, angle, dist, seen):
    """A puck of the desired type at 29 degrees / 4.9 m is servoed to and counted by an
    observation; at 31 degrees / 5.1 m it is neither."""
    from lmms.kernels.world import VISUAL_SERVOING

    w = world
    st = blank(w)
    a = math.radians(angle)
    put_robot(st, 0, 0, -3.0, 0.0, task=0, odo=2.5)  # due to observe this tick
    put_puck(st, 0, 0, -3.0 + dist * math.cos(a), dist * math.sin(a), 0)
    put_robot(st, 1, 0, -3.0, 0.0, task=0, odo=0.0)  # same, no observation
    put_puck(st, 1, 0, -3.0 + dist * math.cos(a), dist * math.sin(a), 0)
    load(w, st)
    st = step(w)
    m = w.metrics()
    assert (st["beh"][1, 0] == VISUAL_SERVOING) == seen
    assert m["pseen"][0] == (1 if seen else 0)
    assert m["obs"][0] == 1 and m["obs"][1] == 0
    assert st["last_obs"][0, 0] == 0


def test_wrong_colour_puck_is_not_servoed_to(world):
    from lmms.kernels.world import VISUAL_SERVOING, WANDERING

    w = world
    st = blank(w)
    put_robot(st, 0, 0, 0.0, 0.0, task=0)
    put_puck(st, 0, 0, 2.0, 0.3, 1)  # green puck ahead, robot forages red
    put_robot(st, 1, 0, 0.0, 0.0, task=1)
    put_puck(st, 1, 0, 2.0, 0.3, 1)  # same puck, robot forages green
    load(w, st)
    beh = step(w)["beh"]
    assert beh[0, 0] == WANDERING
    assert beh[1, 0] == VISUAL_SERVOING


def test_servoing_steers_towards_the_nearest_desired_puck(world):
    w = world
    st = blank(w)
    put_robot(st, 0, 0, 0.0, 0.0, task=0)
    put_puck(st, 0, 0, 2.0, 0.6, 0)  # nearest red, to the left
    put_puck(st, 0, 1, 4.0, -1.0, 0)  # farther red, to the right
    load(w, st)
    st = step(w, 5)
    assert st["heading"][0, 0] > 0.0


def test_grasp_consumes_and_respawns_same_type(world):
    """A puck between the jaws is grasped: consumed, counted, and a puck of the same type
    appears elsewhere; the type counts stay constant."""
    from lmms.kernels.world import GRASPING

    w = world
    st = blank(w)
    for e in range(4):
        put_robot(st, e, 0, 0.0, 0.0, task=0)
        put_puck(st, e, 0, w.RR + 0.05, 0.0, e % 2)  # red for e even, green for e odd
        put_puck(st, e, 1, -5.0, 0.0, 0)
        put_puck(st, e, 2, -5.0, 3.0, 1)
    load(w, st)
    before = np.array([np.bincount(st["ptype"][e][st["ptype"][e] >= 0], minlength=2)
                       for e in range(4)])
    st = step(w)
    after = np.array([np.bincount(st["ptype"][e][st["ptype"][e] >= 0], minlength=2)
                      for e in range(4)])
    for e in range(4):
        assert st["beh"][e, 0] == GRASPING  # grasp_any_type: any colour in the jaws
        assert st["ptype"][e, 0] == e % 2
        moved = math.hypot(st["px"][e, 0] - (w.RR + 0.05), st["py"][e, 0])
        assert moved > 0.3
        assert math.hypot(st["px"][e, 0], st["py"][e, 0]) <= w.R - w.PR + 1e-5
    assert (before == after).all()
    # collected is reported at the next sample boundary
    w.advance(w.ticks_per_sample - 1)
    col = w.metrics()["collected"][:4, 1]
    assert (col[:, 0] == [1, 0, 1, 0]).all() and (col[:, 1] == [0, 1, 0, 1]).all()


def test_observation_fires_after_two_metres_and_not_before(world):
    w = world
    st = blank(w)
    put_robot(st, 0, 0, -4.0, 0.0)
    load(w, st)
    path = 0.0
    prev = (-4.0, 0.0)
    fired_at = None
    for _ in range(200):
        st = step(w)
        if st["last_obs"][0, 0] >= 0:
            fired_at = path
            break
        path += math.hypot(st["rx"][0, 0] - prev[0], st["ry"][0, 0] - prev[1])
        prev = (float(st["rx"][0, 0]), float(st["ry"][0, 0]))
    assert fired_at is not None
    assert fired_at >= 2.0 - 1e-4  # not before 2 m
    assert fired_at < 2.0 + w.cruise * w.dt + 1e-4  # at the first tick after 2 m
    # odometry restarts at the observation: only that tick's move is counted since
    assert st["odo"][0, 0] <= w.cruise * w.dt + 1e-6


def test_history_ring_buffer_matches_a_deque(world):
    """Random layouts, repeated observations by robot 0: the kernel's histories (contents in
    order and running counts) equal a Python deque(maxlen=H) fed the same sightings in
    index order."""
    w = world
    rng = np.random.default_rng(1)
    H = w.HPmax
    refs_p = [deque(maxlen=H) for _ in range(E)]
    refs_r = [deque(maxlen=H) for _ in range(E)]
    st = blank(w)
    load(w, st)
    for _rnd in range(12):
        st = w.state()
        st["alive"][:] = 1
        for e in range(E):
            th = rng.uniform(-math.pi, math.pi)
            put_robot(st, e, 0, 0.0, 0.0, heading=th, task=int(rng.integers(2)), odo=2.0)
            for i in (1, 2):
                r, a = rng.uniform(0.5, 6.0), th + rng.uniform(-0.8, 0.8)
                put_robot(st, e, i, r * math.cos(a), r * math.sin(a), task=int(rng.integers(2)))
                st["odo"][e, i] = 0.0
            for p in range(w.P):
                r, a = rng.uniform(0.5, 6.0), th + rng.uniform(-0.8, 0.8)
                put_puck(st, e, p, r * math.cos(a), r * math.sin(a), int(rng.integers(2)))
            c, s = st["hc"][e, 0], st["hs"][e, 0]
            for p in range(w.P):
                dx, dy = st["px"][e, p] - 0.0, st["py"][e, p] - 0.0
                if _in_cone(w, dx, dy, c, s):
                    refs_p[e].append(int(st["ptype"][e, p]))
            for j in (1, 2):
                dx, dy = st["rx"][e, j], st["ry"][e, j]
                if _in_cone(w, dx, dy, c, s):
                    refs_r[e].append(int(st["task"][e, j]))
        st["tick"][:] = 0
        w.load_state(st)
        w.advance(1)
        h = w.histories()
        for e in range(E):
            for buf, head, ln, cnt, ref in (
                    (h["ph_buf"], h["ph_head"], h["ph_len"], h["ph_cnt"], refs_p[e]),
                    (h["rh_buf"], h["rh_head"], h["rh_len"], h["rh_cnt"], refs_r[e])):
                n = ln[e, 0]
                assert n == len(ref)
                Hk = buf.shape[2]
                start = (head[e, 0] - n) % Hk if n == Hk else 0
                got = [int(buf[e, 0, (start + k) % Hk]) for k in range(n)]
                assert got == list(ref)
                assert list(cnt[e, 0]) == [list(ref).count(0), list(ref).count(1)]


def _in_cone(w, dx, dy, c, s):
    dx, dy, c, s = (np.float32(v) for v in (dx, dy, c, s))
    d2 = dx * dx + dy * dy
    f = dx * c + dy * s
    return bool(d2 <= np.float32(w.cam_r2) and f > 0 and f * f >= np.float32(w.cam_cos2) * d2)


def test_kernel_rule_matches_python_rule(ti_runtime):
    """The kernel copy of Eq. 1-2 equals lmms.rule on every (robot count, puck count) of a
    history of length 20."""
    from lmms.kernels.controller import switch_probability

    H = 20
    out = ti.field(ti.f32, shape=(H + 1, H + 1))

    @ti.kernel
    def grid():
        for a, b in out:
            out[a, b] = switch_probability(ti.cast(a, ti.f32) / H, ti.cast(b, ti.f32) / H)

    grid()
    a, b = np.meshgrid(np.arange(H + 1), np.arange(H + 1), indexing="ij")
    ref = switch_probability_counts(a, H, b, H)
    np.testing.assert_allclose(out.to_numpy(), ref, atol=1e-6)
    assert ref[H, 0] == 1.0 and ref[0, H] == 0.0 and ref[10, 10] == 0.0


def test_rng_matches_numpy_reference(ti_runtime):
    from lmms.kernels import rng

    out = ti.field(ti.f32, shape=256)

    @ti.kernel
    def draw(seed: ti.u32):
        for i in range(256):
            out[i] = rng.uniform(seed, i % 7, i, 3 * i, rng.OBSERVE_SWITCH)

    draw(12345)
    i = np.arange(256)
    ref = rng.uniform_np(12345, i % 7, i, 3 * i, rng.OBSERVE_SWITCH)
    assert (out.to_numpy().astype(np.float64) == ref).all()
    assert 0.3 < ref.mean() < 0.7


def test_beam_sees_a_puck_at_the_far_corner_of_the_jaws_across_a_cell_edge(world):
    """Regression: the break-beam's cell search must reach the jaws' far corners
    (sqrt(depth_far^2 + half_width^2) from the centre), not only ``grip_far``. Robot i=0 in
    each environment sits just left of a puck-grid cell edge; the puck lies at the far corner
    of its jaws, in the next cell; it is of the other colour (grasp_any_type)."""
    from lmms.kernels.world import GRASPING

    w = world
    st = blank(w)
    far, half = w.grip_far - 0.002, w.grip_half - 0.002
    th = -math.atan2(half, far)  # the far left corner of the jaws lies straight ahead (+x)
    reach = math.hypot(far, half)
    edges = [-w.R + k * w.cell for k in range(1, w.G)]  # the grid's inner cell edges
    edges = [x for x in edges if abs(x) < w.R - 3.0]
    assert edges
    for e, edge in enumerate(edges):
        x0 = edge - reach + 0.005  # robot in one cell, the puck just across the edge
        put_robot(st, e, 0, x0, 0.0, heading=th, task=1)
        put_puck(st, e, 0, x0 + reach, 0.0, 0)
        col = lambda v: math.floor((v + w.R) / w.cell)  # noqa: E731
        assert col(x0 + reach) != col(x0 + w.grip_far)
    load(w, st)
    beh = step(w)["beh"]
    assert (beh[:len(edges), 0] == GRASPING).all()


def test_seeds_from_2_to_the_31_compile_and_hash_like_numpy(ti_runtime):
    """A run seed of 2**31 or more (validation allows [0, 2**32)) reaches the kernels as the
    same 32 bits: the world builds, steps, and its first wander draw is the NumPy twin's."""
    from lmms.kernels import rng
    from lmms.kernels.world import World
    from lmms.scenario import Scenario

    sc = Scenario.paper()
    sc.run.duration = 10.0
    sc.schedule.events = []
    big = 2654430649
    w = World(sc, 1, seed=big)
    try:
        w.reset()
        w.advance(20)
        assert w.host_seed == big and (w.seed & 0xFFFFFFFF) == big
        assert int(w.metrics()["obs"].sum()) >= 0
    finally:
        w.close()

    @ti.kernel
    def draw(seed: ti.i32) -> ti.f32:
        return rng.uniform(seed, 3, 5, 7, rng.WANDER_SIGN)

    signed = big - (1 << 32)
    assert draw(signed) == rng.uniform_np(big, 3, 5, 7, rng.WANDER_SIGN)

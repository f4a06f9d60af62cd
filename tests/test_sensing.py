"""Camera fidelity and noisy sensing in the embodied kernels (``[sensors]`` fields).

- occlusion: hand-placed robots show that an occluded puck and an occluded robot are not
  recorded and unoccluded ones are, for ``camera_occlusion = "centre"`` and ``"full"``, pucks
  occluding pucks, a stopped robot's body, an occluder whose centre is outside the cone;
- detection probability and range falloff: recorded counts against the probabilities set,
  with tolerances from the binomial standard error (fixed seeds);
- misclassification: the measured rate against the one set;
- odometry noise: the spread of the observation intervals against its analytic value;
- both drivers bit-identical with everything on, and the robot driver at 1 and 2 threads;
- the paper's perfect sensors (the defaults) give exactly today's results (a pinned digest);
- validation: one-line ScenarioErrors naming the field.
"""

from __future__ import annotations

import hashlib
import math
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from lmms.scenario import ProportionChange, Scenario, ScenarioError, from_dict, to_dict

DRIVERS = ("env", "robot")


def _world(sc, n_envs, **kw):
    from lmms.kernels.world import World

    return World(sc, n_envs, **kw)


def _scenario(n_robots: int, n_pucks: int, history: int, area: float = 315.0, **sensors):
    sc = Scenario.paper(history=history)
    sc.robots.count = n_robots
    sc.pucks.count = n_pucks
    sc.arena.area = area
    sc.run.duration = 1000.0
    sc.schedule.events = []
    for k, v in sensors.items():
        setattr(sc.sensors, k, v)
    return sc


def _blank(w) -> dict:
    """Every robot removed, every puck slot empty, odometry 0, long straight wandering."""
    st = w.state()
    st.pop("heading")
    for k, v in (("alive", 0), ("ptype", -1), ("px", 0.0), ("py", 0.0), ("rx", 0.0),
                 ("ry", 0.0), ("hc", 1.0), ("hs", 0.0), ("odo", 0.0), ("tick", 0),
                 ("avoid_dir", 0), ("wphase", 0), ("wtimer", 1.0e6), ("wrate", 0.0),
                 ("last_obs", -1), ("task", 0)):
        st[k][:] = v
    return st


def _put_robot(st, e, i, x, y, task, odo=0.0, alive=1, heading=0.0):
    st["alive"][e, i] = alive
    st["rx"][e, i], st["ry"][e, i] = x, y
    st["hc"][e, i], st["hs"][e, i] = math.cos(heading), math.sin(heading)
    st["task"][e, i] = task
    st["odo"][e, i] = odo


def _put_puck(st, e, p, x, y, kind):
    st["px"][e, p], st["py"][e, p], st["ptype"][e, p] = x, y, kind


def _polar(d, deg):
    a = math.radians(deg)
    return d * math.cos(a), d * math.sin(a)


# ------------------------------------------------------------------ occlusion

# Robot 0 of each environment observes from the origin, heading +x (odometry past 2 m);
# everything else is hand-placed. Colours: 0 red, 1 green.
# (robot slot, x, y, task, alive); (puck slot, x, y, type)
_OCCLUSION_ENVS = [
    # 0: robot 1 stands in front; robot 2 and puck 0 lie right behind it, on the line of
    # sight; robot 3 and puck 1 are in plain view
    dict(robots=[(1, 1.5, 0.0, 1, 1), (2, 3.5, 0.0, 0, 1), (3, 3.0, -1.3, 1, 1)],
         pucks=[(0, 3.0, 0.0, 0), (1, 2.5, 1.0, 1)]),
    # 1: robot 1 covers the line of sight to robot 2's centre and one of its edges, not the
    # other; puck 1 lies exactly behind puck 0 (radius 4 cm) at a bearing of 20 degrees
    dict(robots=[(1, 2.0, 0.1, 1, 1), (2, 4.0, 0.0, 0, 1)],
         pucks=[(0, *_polar(1.2, 20.0), 1), (1, *_polar(2.6, 20.0), 0)]),
    # 2: the front robot has failed (STOPPED: its beacon is dark, its body still blocks)
    dict(robots=[(1, 1.5, 0.0, 1, 2), (2, 3.5, 0.0, 0, 1)], pucks=[(0, 3.0, 0.0, 0)]),
    # 3: the occluder's centre is outside the cone (bearing 32 degrees), its body covers the
    # lines of sight to robot 2's centre (bearing 28) and outer edge, not to its inner edge
    dict(robots=[(1, *_polar(2.0, 32.0), 1, 1), (2, *_polar(4.0, 28.0), 0, 1)], pucks=[]),
]
# expected (puck history counts [red, green], robot history counts [red, green]) per env
_OCCLUSION_EXPECT = {
    ("centre", False): [([0, 1], [0, 2]), ([1, 1], [0, 1]), ([0, 0], [0, 0]),
                        ([0, 0], [0, 0])],
    ("full", True): [([0, 1], [0, 2]), ([0, 1], [1, 1]), ([0, 0], [0, 0]), ([0, 0], [1, 0])],
}
# what the paper's ideal camera records in the same layouts (everything in the cone)
_IDEAL = [([1, 1], [1, 2]), ([1, 1], [1, 1]), ([1, 0], [1, 0]), ([0, 0], [1, 0])]


@pytest.mark.parametrize("driver", DRIVERS)
@pytest.mark.parametrize("mode,pucks_occlude", list(_OCCLUSION_EXPECT))
def test_occluded_puck_and_robot_are_not_recorded(ti_runtime, driver, mode, pucks_occlude):
    """Hand-placed robots, one observation each. Env 0: a robot 1.5 m ahead hides the puck
    and the robot right behind it (not recorded) while the robot itself and a puck and robot
    off the line of sight are recorded. Env 1: a robot covering the line of sight to
    another's centre and one edge hides it under "centre" but not under "full" (the other
    edge shows); a puck right behind another puck is hidden only when pucks occlude. Env 2:
    a stopped robot is not seen (dark beacon) yet still hides what is behind it. Env 3: an
    occluder whose centre is outside the cone still hides (under "centre") a robot near the
    cone's edge. The ideal camera would have recorded more in every environment."""
    sc = _scenario(4, 2, history=5, camera_occlusion=mode, camera_pucks_occlude=pucks_occlude)
    w = _world(sc, len(_OCCLUSION_ENVS), seed=3, driver=driver)
    try:
        w.reset()
        st = _blank(w)
        for e, env in enumerate(_OCCLUSION_ENVS):
            _put_robot(st, e, 0, 0.0, 0.0, task=0, odo=2.5)
            for i, x, y, task, alive in env["robots"]:
                _put_robot(st, e, i, x, y, task, alive=alive)
            for p, x, y, kind in env["pucks"]:
                _put_puck(st, e, p, x, y, kind)
        w.load_state(st)
        w.clear()
        w.advance(1)
        h = w.histories()
        m = w.metrics()
        got = [(h["ph_cnt"][e, 0].tolist(), h["rh_cnt"][e, 0].tolist())
               for e in range(len(_OCCLUSION_ENVS))]
        assert got == _OCCLUSION_EXPECT[(mode, pucks_occlude)]
        assert m["obs"].tolist() == [1] * len(_OCCLUSION_ENVS)  # robot 0 only observed
        assert m["pseen"].tolist() == [sum(g[0]) for g in got]
        assert m["rseen"].tolist() == [sum(g[1]) for g in got]
        for (gp, gr), (ip, ir) in zip(got, _IDEAL, strict=True):
            assert sum(gp) <= sum(ip) and sum(gr) <= sum(ir)
        assert got != _IDEAL
    finally:
        w.close()


# ------------------------------------------------------------------ noisy camera, odometry

P_DETECT, P_MISCLASS = 0.6, 0.2
NEAR, P_FAR = 2.0, 0.2
ODO_NOISE = 0.3
N_PUCKS, N_BEACONS = 20, 8
STATS_ENVS = 16  # even: near layout, odd: far layout (16: the small worlds' engine)
ODO_ROBOTS = 2 * (1 + N_BEACONS)  # robot slots of the noisy world (the odometry test's)
# a huge arena: robots driving straight for the odometry test never reach the wall
HUGE_AREA = 125_600.0


def _falloff(d):
    """The linear range falloff set in the noisy world (1 up to NEAR, P_FAR at 5 m)."""
    d = np.asarray(d, dtype=np.float64)
    return 1.0 - (1.0 - P_FAR) * np.clip((d - NEAR) / (5.0 - NEAR), 0.0, 1.0)


def _layout(far: bool):
    """Pucks and beacon positions inside the cone, clear of each other (no occlusion in this
    world anyway): near (0.8-1.9 m, detection P_DETECT) or far (3.6-4.8 m, falloff)."""
    lo, hi = (3.6, 4.8) if far else (0.8, 1.9)
    pucks = [_polar(lo + (hi - lo) * (k + 0.5) / N_PUCKS, -24.0 + 48.0 * ((k * 0.618) % 1.0))
             for k in range(N_PUCKS)]
    beacons = [_polar(lo + (hi - lo) * (k + 0.5) / N_BEACONS, -25.0 + 50.0 * k / (N_BEACONS - 1))
               for k in range(N_BEACONS)]
    return pucks, beacons


@pytest.fixture
def noisy(ti_runtime):
    """The env-driver world with every noise source on (no occlusion), in a huge arena."""
    sc = _scenario(ODO_ROBOTS, N_PUCKS, history=30, area=HUGE_AREA,
                   camera_detect_probability=P_DETECT,
                   camera_misclassify_probability=P_MISCLASS, camera_near_range=NEAR,
                   camera_far_detect_probability=P_FAR, odometry_noise=ODO_NOISE)
    w = _world(sc, STATS_ENVS, seed=21)
    w.reset()
    yield w
    w.close()


def test_detection_falloff_and_misclassification_rates(noisy):
    """16 environments x 16 observations (different ticks, so fresh draws), each of 20 red
    pucks and 8 red beacons in the cone of robot 0, all near (d < 2 m: recorded with
    probability 0.6) or all far (3.6-4.8 m: 0.6 x the linear falloff to 0.2 at 5 m, about
    0.12-0.25). The recorded counts match the sum of the per-object probabilities within 4
    binomial standard errors, per layout and kind; the share of recorded objects reported
    green matches the misclassification probability 0.2 within 4 standard errors."""
    w = noisy
    layouts = [_layout(far=bool(e % 2)) for e in range(w.E)]
    rounds = 16
    rec = {(far, kind): 0 for far in (False, True) for kind in ("p", "r")}
    expect = {k: 0.0 for k in rec}
    var = {k: 0.0 for k in rec}
    green = recorded = 0
    for r in range(rounds):
        st = _blank(w)
        for e, (pucks, beacons) in enumerate(layouts):
            st["tick"][e] = 17 * r + 5
            _put_robot(st, e, 0, 0.0, 0.0, task=0, odo=2.5)
            for i, (x, y) in enumerate(beacons):
                _put_robot(st, e, 1 + i, x, y, task=0)
            for p, (x, y) in enumerate(pucks):
                _put_puck(st, e, p, x, y, 0)
        w.load_state(st)
        w.clear()
        w.advance(1)
        h, m = w.histories(), w.metrics()
        assert (m["obs"] == 1).all()
        for e, (pucks, beacons) in enumerate(layouts):
            far = bool(e % 2)
            for kind, objs, seen in (("p", pucks, m["pseen"][e]), ("r", beacons, m["rseen"][e])):
                q = P_DETECT * _falloff(np.hypot(*np.array(objs).T))
                rec[(far, kind)] += int(seen)
                expect[(far, kind)] += float(q.sum())
                var[(far, kind)] += float((q * (1 - q)).sum())
            for pre in ("ph", "rh"):
                green += int(h[f"{pre}_cnt"][e, 0, 1])
                recorded += int(h[f"{pre}_len"][e, 0])
    for k in rec:
        assert abs(rec[k] - expect[k]) <= 4.0 * math.sqrt(var[k]), (k, rec[k], expect[k])
    # the falloff matters: far objects are recorded far less often than near ones
    assert rec[(True, "p")] < 0.5 * rec[(False, "p")]
    rate = green / recorded
    assert abs(rate - P_MISCLASS) <= 4.0 * math.sqrt(P_MISCLASS * (1 - P_MISCLASS) / recorded)


def test_misclassification_is_keyed_per_object(noisy):
    """The kernel's draws are :func:`lmms.kernels.rng.uniform_of_np`'s, keyed by (observer
    id, tick, object): with one puck and one beacon in view at a fixed tick, whether each
    is recorded, and in which colour, is exactly what the NumPy twin predicts."""
    from lmms.kernels import rng

    w = noisy
    t = 40
    st = _blank(w)
    for e in range(w.E):
        st["tick"][e] = t
        _put_robot(st, e, 0, 0.0, 0.0, task=0, odo=2.5)
        _put_robot(st, e, 3, 1.0, 0.2, task=1)
        _put_puck(st, e, 5, 1.2, -0.3, 1)
    w.load_state(st)
    w.clear()
    w.advance(1)
    h = w.histories()
    run = np.arange(w.E)
    f32 = np.float32
    for pre, other, colour, det, mis in (("ph", 5, 1, rng.DETECT_PUCK, rng.MISCLASSIFY_PUCK),
                                         ("rh", 3, 1, rng.DETECT_ROBOT, rng.MISCLASSIFY_ROBOT)):
        u_det = rng.uniform_of_np(w.host_seed, run, 0, t, det, other)
        u_mis = rng.uniform_of_np(w.host_seed, run, 0, t, mis, other)
        seen = u_det.astype(f32) < f32(P_DETECT)
        shown = np.where(u_mis.astype(f32) < f32(P_MISCLASS), 1 - colour, colour)
        assert np.array_equal(h[f"{pre}_len"][:, 0], seen.astype(int)), pre
        for e in np.flatnonzero(seen):
            assert h[f"{pre}_cnt"][e, 0, shown[e]] == 1, (pre, e)
        assert 0 < seen.sum() < w.E


def _interval_moments(step: float, noise: float, n: int = 400_000):
    """Mean, variance and fourth central moment of the observation interval in ticks of a
    robot moving ``step`` m per tick whose odometer scale is 1 + noise * z, z ~ U(-sqrt 3,
    sqrt 3): the interval is ceil(2 / (step * (1 + noise * z))) ticks (midpoint rule)."""
    u = (np.arange(n) + 0.5) / n
    k = np.ceil(2.0 / (step * (1.0 + noise * math.sqrt(3.0) * (2.0 * u - 1.0))))
    mu = k.mean()
    return mu, ((k - mu) ** 2).mean(), ((k - mu) ** 4).mean()


def test_odometry_noise_spreads_the_observation_intervals(noisy):
    """18 robots per environment drive straight outwards at cruise speed (0.03 m a tick)
    through an empty arena for 6 000 ticks. Without noise every interval between two
    observations is ceil(2 / 0.03) = 67 ticks; with odometry_noise 0.3 the odometer's scale
    1 + 0.3 z (z ~ U(-sqrt 3, sqrt 3), one per interval) spreads them to a standard deviation
    of about 25 ticks. The measured mean and variance of ~20 000 intervals (the kernel's
    running count, sum and sum of squares) match the analytic values within 4 standard
    errors."""
    w = noisy
    st = _blank(w)
    n = ODO_ROBOTS
    for e in range(w.E):
        for i in range(n):
            a = 2.0 * math.pi * (i + 0.1 * e) / n
            _put_robot(st, e, i, 10.0 * math.cos(a), 10.0 * math.sin(a), task=i % 2, heading=a)
    w.load_state(st)
    w.clear()
    w.advance(6000)
    cnt, s1, s2 = (w.metrics()["interval_ticks"].sum(axis=0)).astype(np.float64)
    mean = s1 / cnt
    var = s2 / cnt - mean ** 2
    step = w.sc.robots.cruise_speed * w.sc.run.dt
    mu, sig2, m4 = _interval_moments(step, ODO_NOISE)
    assert cnt > 15_000
    assert abs(mean - mu) <= 4.0 * math.sqrt(sig2 / cnt), (mean, mu)
    assert abs(var - sig2) <= 4.0 * math.sqrt((m4 - sig2 ** 2) / cnt), (var, sig2)
    mu0, sig2_0, _ = _interval_moments(step, 0.0)
    assert (mu0, sig2_0) == (67.0, 0.0)  # the noise-free intervals, for comparison
    assert math.sqrt(var) > 20.0


# ------------------------------------------------------------------ drivers and threads

_NOISY_ALL = dict(camera_occlusion="full", camera_pucks_occlude=True,
                  camera_detect_probability=0.7, camera_misclassify_probability=0.1,
                  camera_near_range=1.0, camera_far_detect_probability=0.3,
                  camera_falloff="apparent_size", odometry_noise=0.3)


def test_drivers_identical_with_every_noise_source_on(drivers_side_by_side):
    """60 robots and 150 pucks in the paper's arena (crowded, so occlusion happens), every
    sensing option on, a recolouring mid-run: the env-parallel and robot-parallel drivers
    agree bit for bit on every state array, history and metric."""
    from lmms.runner import recolour

    sc = _scenario(60, 150, history=7, **_NOISY_ALL)
    sc.controller.robot_history = 4
    sc.schedule.events = [ProportionChange(100.0, [0.8, 0.2])]
    worlds = drivers_side_by_side(sc, 2, seed=8)
    try:
        for w in worlds.values():
            w.reset()
        for chunk in range(3):
            for w in worlds.values():
                w.advance(300)
                if chunk == 1:
                    recolour(w, [0.8, 0.2], event_index=0)
            a, b = worlds["env"].state(), worlds["robot"].state()
            for k in a:
                assert np.array_equal(a[k], b[k]), (chunk, k)
        for get in ("histories", "metrics"):
            a, b = getattr(worlds["env"], get)(), getattr(worlds["robot"], get)()
            for k in a:
                assert np.array_equal(a[k], b[k]), (get, k)
        m = worlds["env"].metrics()
        assert m["obs"].sum() > 500 and m["switches"].sum() > 0
    finally:
        for w in worlds.values():
            w.close()


_CHILD = textwrap.dedent("""
    import os, sys
    os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
    import numpy as np
    from lmms.kernels import runtime
    from lmms.kernels.world import World
    from lmms.scenario import Scenario

    threads, path = int(sys.argv[1]), sys.argv[2]
    runtime.ensure_init("cpu", threads)
    sc = Scenario.paper(history=10)
    # 2 x 1 200 robots: Taichi gives a CPU task at least 512 iterations, so the loops over
    # (environment, robot) must be well above 1 000 for several threads to share them. The
    # world's shape is test_pinned_kernels' thread test's: the sensing options are run-time
    # switches, so both tests run on one compiled engine per thread count
    sc.robots.count = 1200
    sc.pucks.count = 2400
    sc.arena.area = 8000.0
    sc.run.duration = 20.0
    sc.schedule.events = []
    for k, v in {noisy!r}.items():
        setattr(sc.sensors, k, v)
    w = World(sc, 2, seed=29, driver="robot", grid_serial=False)
    w.reset()
    w.advance(200)
    out = {{f"state_{{k}}": v for k, v in w.state().items()}}
    out.update({{f"hist_{{k}}": v for k, v in w.histories().items()}})
    out.update({{f"metric_{{k}}": v for k, v in w.metrics().items()}})
    w.close()
    np.savez(path, **out)
""").format(noisy=_NOISY_ALL)


def test_robot_driver_with_noise_identical_at_1_and_2_threads(tmp_path, run_children):
    """Child processes run two 1 200-robot environments with every sensing option on,
    robot-parallel driver (one tick per launch, every loop 2 400 iterations: split over the
    threads), Taichi at 1 and at 2 CPU threads: bit-identical state, histories and metrics."""
    paths = {t: tmp_path / f"t{t}.npz" for t in (1, 2)}
    # the engines of test_pinned_kernels' thread test: compiled once, whichever runs first
    run_children(_CHILD, {t: [t, p] for t, p in paths.items()}, exclusive="thread-engines")
    a, b = (dict(np.load(paths[t])) for t in (1, 2))
    assert set(a) == set(b)
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    assert a["metric_obs"].sum() > 2000


# ------------------------------------------------------------------ the paper's sensors

#: SHA-256 of a short default run (below), computed with the kernels as they were before
#: the camera and sensor-noise fields existed (commit 6d46686). With the paper's perfect
#: sensors every sensing switch is off (the features' code is compiled in but never runs,
#: kernels.params.Switch), so the digest must not change. Regenerate
#: (and say why) only if a deliberate change of the default behaviour elsewhere moves it.
DEFAULT_DIGEST = "8a05a389e15ef144a72710721548156243a3728c328d49cb290d0c7e9e2ce53f"


def _digest(w) -> str:
    h = hashlib.sha256()
    parts = {**{f"s_{k}": v for k, v in w.state().items()},
             **{f"h_{k}": v for k, v in w.histories().items()},
             **{f"m_{k}": v for k, v in w.metrics().items()}}
    for k in sorted(parts):
        a = np.ascontiguousarray(parts[k])
        h.update(k.encode())
        h.update(str(a.dtype).encode())
        h.update(a.tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("driver", DRIVERS)
def test_perfect_sensors_give_todays_results_exactly(ti_runtime, driver):
    """The paper's scenario (20 robots, 50 pucks, H = 10, a recolouring at 150 s) for 3 000
    ticks in 2 environments, with every sensing field written out at its default: state,
    histories and metrics hash to the digest of the code before these fields existed."""
    d = to_dict(Scenario.paper(history=10))
    d["run"]["duration"] = 300.0
    d["schedule"] = {"events": [{"time": 150.0, "puck_fractions": [0.8, 0.2]}]}
    d["sensors"].update(camera_detect_probability=1.0, camera_misclassify_probability=0.0,
                        odometry_noise=0.0, camera_occlusion="none",
                        camera_pucks_occlude=False, camera_far_detect_probability=1.0)
    sc = from_dict(d)
    w = _world(sc, 2, seed=11, driver=driver)
    try:
        w.reset()
        w.advance(3000)
        assert _digest(w) == DEFAULT_DIGEST
    finally:
        w.close()


# ------------------------------------------------------------------ validation


@pytest.mark.parametrize("key,value,needle", [
    ("camera_detect_probability", -0.1, "sensors.camera_detect_probability must be in [0, 1]"),
    ("camera_detect_probability", 1.5, "sensors.camera_detect_probability must be in [0, 1]"),
    ("camera_misclassify_probability", 1.01,
     "sensors.camera_misclassify_probability must be in [0, 1]"),
    ("camera_misclassify_probability", -1e-9,
     "sensors.camera_misclassify_probability must be in [0, 1]"),
    ("camera_far_detect_probability", 2.0,
     "sensors.camera_far_detect_probability must be in [0, 1]"),
    ("odometry_noise", -0.01, "sensors.odometry_noise must be >= 0 and < 1/sqrt(3)"),
    ("odometry_noise", 0.6, "sensors.odometry_noise must be >= 0 and < 1/sqrt(3)"),
    ("camera_occlusion", "majority", "sensors.camera_occlusion must be one of 'none', "
                                     "'centre', 'full', got 'majority'"),
    ("camera_falloff", "cubic", "sensors.camera_falloff must be one of 'linear', "
                                "'apparent_size', got 'cubic'"),
    ("camera_near_range", 0.0, "sensors.camera_near_range must be > 0"),
    ("camera_pucks_occlude", True, "sensors.camera_pucks_occlude=true needs "
                                   "sensors.camera_occlusion"),
    ("camera_detect_probability", "high", "sensors.camera_detect_probability must be a number"),
    ("camera_occlusion", 1, "sensors.camera_occlusion must be a string"),
])
def test_bad_sensing_fields_are_refused(key, value, needle):
    """Out-of-range probabilities, odometry noise at or past the limit, unknown choices,
    pucks occluding without occlusion and wrong types: a one-line ScenarioError that names
    the field."""
    with pytest.raises(ScenarioError) as info:
        from_dict({"sensors": {key: value}})
    msg = str(info.value)
    assert needle in msg and "\n" not in msg


def test_near_range_must_lie_inside_the_camera_range_only_with_a_falloff():
    """camera_near_range >= camera_range is refused when a falloff is set (it would divide by
    zero or never apply), and allowed without one (there is nothing to fall off)."""
    with pytest.raises(ScenarioError, match="sensors.camera_near_range must be < "
                                            "sensors.camera_range"):
        from_dict({"sensors": {"camera_near_range": 5.0, "camera_far_detect_probability": 0.5}})
    sc = from_dict({"sensors": {"camera_range": 1.5}})  # the default near range, 2 m
    assert sc.sensors.camera_near_range > sc.sensors.camera_range
    edge = from_dict({"sensors": {"odometry_noise": 0.577, "camera_detect_probability": 0.0,
                                  "camera_misclassify_probability": 1.0,
                                  "camera_occlusion": "centre", "camera_pucks_occlude": True}})
    assert edge.sensors.odometry_noise == 0.577


def test_cli_refuses_a_bad_sensing_override():
    """``lmms run --set sensors.camera_occlusion=centr``: exit 2, one line, nothing runs."""
    p = subprocess.run([sys.executable, "-m", "lmms.cli", "run", "--quiet", "--set",
                        "sensors.camera_occlusion=centr"], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 2, p.stderr
    assert "sensors.camera_occlusion" in p.stderr and "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1

"""Pinned behaviour of the embodied world, through its public API only (``World``'s methods,
its state dict, ``histories()``, ``metrics()`` and :mod:`lmms.kernels.rng`'s NumPy twin), so
that a reorganisation of the kernels is provably behaviour-preserving:

- a batch of environments with different history lengths is bit-identical to separate worlds
  (what ``lmms reproduce`` relies on);
- the history ring buffers with H below the buffer width and more sightings than H;
- the switching step of the kernel, draw for draw;
- respawn and placement legality, and no robot overlap in a crowded world, under both drivers;
- the robot-parallel driver is bit-identical at 1 and 2 Taichi threads.
"""

from __future__ import annotations

import math
import textwrap
from collections import deque

import numpy as np
import pytest

from lmms.scenario import Scenario

DRIVERS = ("env", "robot")


def _world(sc, n_envs, **kw):
    from lmms.kernels.world import World

    return World(sc, n_envs, **kw)


def _small(n_robots: int, n_pucks: int, history: int = 5, duration: float = 100.0):
    sc = Scenario.paper(history=history)
    sc.robots.count = n_robots
    sc.pucks.count = n_pucks
    sc.run.duration = duration
    sc.schedule.events = []
    return sc


def _blank(w) -> dict:
    """Every robot removed, every puck slot empty, odometry 0, straight wandering ahead."""
    st = w.state()
    st.pop("heading")
    st["alive"][:] = 0
    st["ptype"][:] = -1
    st["px"][:] = 0.0
    st["py"][:] = 0.0
    st["rx"][:] = 0.0
    st["ry"][:] = 0.0
    st["hc"][:] = 1.0
    st["hs"][:] = 0.0
    st["odo"][:] = 0.0
    st["tick"][:] = 0
    st["avoid_dir"][:] = 0
    st["wphase"][:] = 0
    st["wtimer"][:] = 100.0
    st["wrate"][:] = 0.0
    st["last_obs"][:] = -1
    st["task"][:] = 0
    return st


def _put_robot(st, e, i, x, y, task, odo=0.0):
    st["alive"][e, i] = 1
    st["rx"][e, i], st["ry"][e, i] = x, y
    st["task"][e, i] = task
    st["odo"][e, i] = odo


def _cone_spots(n: int, r0: float, angle0: float):
    """n points well inside the camera cone (60 degrees, 5 m) of a robot at the origin heading
    +x, away from its edges: distances r0 .. r0 + 2.8 m, angles within +-24 degrees."""
    out = []
    for k in range(n):
        a = math.radians(angle0 + 48.0 * ((k * 0.618 + 0.3) % 1.0) - 24.0)
        r = r0 + 2.8 * (k + 0.5) / max(n, 1)
        out.append((r * math.cos(a), r * math.sin(a)))
    return out


def _ring_contents(buf, head, length, H):
    """A ring buffer's entries, oldest first (only the first H slots are the ring)."""
    start = (head - length) % H
    return [int(buf[(start + k) % H]) for k in range(length)]


def _assert_same(a: dict, b: dict, what: str):
    assert set(a) == set(b), what
    for k in a:
        assert a[k].shape == b[k].shape and np.array_equal(a[k], b[k]), (what, k)


# ------------------------------------------------------------------ 1. batch == separate


def test_batch_of_history_lengths_equals_separate_worlds(ti_runtime):
    """One world with two environments of puck/robot histories 10 and 30 (run ids 4 and 9)
    equals, bit for bit, a world of H = 10 (run id 4) and a world of H = 30 (run id 9): every
    state array, every metric, and the histories' logical contents (heads, lengths, counts
    and the first H slots of the ring; the batched H = 10 ring lives in a width-30 buffer).
    A mid-run recolouring (as a schedule event does) is applied to all three alike.

    The env-parallel driver (what such small batches run on); the robot-parallel driver's
    rings below the buffer width are pinned by the ring-buffer test below, and the drivers'
    equality by tests/test_drivers.py."""
    driver, ticks = "env", 3000
    seed, runs, hs = 13, (4, 9), (10, 30)
    sc = Scenario.paper(history=10)
    sc.run.duration = 2 * ticks * sc.run.dt
    sc.schedule.events = []

    def run(w) -> list:
        """Both chunks of one world (closed after): its state, histories and metrics after
        each. The worlds run one after another, so each takes the one before's engine from
        the pool (worlds open together would each compile the kernels anew: their fields
        get other ids)."""
        out = []
        try:
            w.reset()
            for chunk in range(2):
                w.advance(ticks)
                if chunk == 0:
                    types = w.state()["ptype"]
                    types[:, :40] = 0  # 80 % red
                    types[:, 40:] = 1
                    w.load_state({"ptype": types})
                out.append((w.state(), w.histories(), w.metrics()))
        finally:
            w.close()
        return out

    batch = run(_world(sc, 2, seed=seed, run_ids=list(runs), puck_histories=list(hs),
                       robot_histories=list(hs), driver=driver))
    # the single worlds' scenarios differ from the batch's only in history length
    singles = [run(_world(_with_duration(Scenario.paper(history=h), sc.run.duration), 1,
                          seed=seed, run_ids=[r], driver=driver))
               for h, r in zip(hs, runs, strict=True)]
    for chunk in range(2):
        bst, bh, bm = batch[chunk]
        for e, (single, H) in enumerate(zip(singles, hs, strict=True)):
            sst, sh, sm = single[chunk]
            _assert_same({k: v[e:e + 1] for k, v in bst.items()}, sst, f"state env {e}")
            _assert_same({k: v[e:e + 1] for k, v in bm.items()}, sm, f"metrics env {e}")
            for p in ("ph", "rh"):
                for k in ("head", "len", "cnt"):
                    assert np.array_equal(bh[f"{p}_{k}"][e:e + 1], sh[f"{p}_{k}"]), (e, p, k)
                assert sh[f"{p}_buf"].shape[2] == H
                assert np.array_equal(bh[f"{p}_buf"][e:e + 1, :, :H], sh[f"{p}_buf"]), (e, p)
    # the runs were long enough to matter: the H = 10 rings wrapped, pucks were collected
    bst, h, m = batch[-1]
    assert (h["ph_len"][0] == 10).all() and (h["rh_len"][0] == 10).mean() > 0.5
    assert (h["ph_len"][1] > 10).all()
    assert (m["collected"].sum(axis=(1, 2)) > 0).all() and (m["obs"] > 0).all()
    assert not np.array_equal(bst["rx"][0], bst["rx"][1])


def _with_duration(sc, duration):
    sc.run.duration = duration
    sc.schedule.events = []
    return sc


# ------------------------------------------------------------------ 2 and 3: one probe world

# The ring-buffer and switching tests share one engine per driver (the fixture is per test:
# its world goes back to the pool, and the next test takes it):
# environments 0-2 for the rings, the rest (H = 5) one per switching case. Buffers are 30
# wide, so every ring with H < 30 lives in a wider buffer.
RING_HP, RING_HR = [3, 10, 30], [10, 3, 30]


def _f32_rule(own_r, len_r, own_p, len_p):
    """The kernel's rule in float32 arithmetic (it computes the shares and Eq. 1-2 in f32)."""
    if len_r == 0 or len_p == 0:
        return np.float32(0.0)
    f = np.float32
    r = f(own_r) / f(len_r)
    p = f(own_p) / f(len_p)
    return (r - p) * (f(1.0) - p) if r > p else f(0.0)


# (task of robot 0, pucks seen, of them its own colour, robots seen, of them on its task)
SWITCH_CASES = [
    (0, 0, 0, 3, 3),  # empty puck history: no switch, although R = 1 > P
    (1, 0, 0, 2, 2),
    (0, 3, 0, 0, 0),  # empty robot history
    (1, 4, 0, 0, 0),
    (0, 0, 0, 0, 0),  # both empty
    (0, 4, 2, 2, 1),  # R = P = 1/2
    (1, 2, 1, 4, 2),
    (0, 5, 5, 1, 1),  # R = P = 1
    (1, 3, 0, 2, 0),  # R = P = 0
    (0, 4, 3, 4, 1),  # R < P
    (1, 5, 4, 3, 2),
    (0, 5, 0, 5, 5),  # R = 1, P = 0: probability 1
    (1, 5, 0, 1, 1),
    (0, 5, 1, 2, 2),  # R > P: 0.64
    (1, 4, 1, 4, 3),  # 0.375
    (0, 5, 2, 3, 2),  # 0.16
    (1, 3, 1, 5, 4),  # 0.311
    (0, 2, 1, 5, 4),  # 0.15
    (1, 5, 2, 4, 4),  # 0.36
]
# each case once with a draw that switches where the probability allows it, and the cases
# with 0 < probability < 1 once more with a draw that does not
SWITCH_ENVS = [(c, True) for c in SWITCH_CASES] + [
    (c, False) for c in SWITCH_CASES if 0.0 < _f32_rule(c[4], c[3], c[2], c[1]) < 1.0]
S0 = len(RING_HP)  # the first switching environment


#: environments of the probe world: the small worlds' 16 (their engine); the switching
#: cases take the 13 after the rings, in rounds
PROBE_ENVS = 16


@pytest.fixture(params=DRIVERS)
def probe(request, ti_runtime):
    n = PROBE_ENVS
    w = _world(_small(14, 40, history=5), n, seed=5,
               puck_histories=RING_HP + [5] * (n - S0),
               robot_histories=RING_HR + [5] * (n - S0), driver=request.param)
    yield w
    w.close()


def test_ring_buffer_below_buffer_width_with_more_sightings_than_H(probe):
    """Environments with puck/robot histories (3, 10), (10, 3), (30, 30) in buffers 30 wide.
    Robot 0 observes four times; some observations hold more pucks or robots than H (up to
    25 pucks and 13 robots in its cone at once). After each one, each history equals a
    deque(maxlen=H) fed the sightings in index order: length capped at H, running counts
    those of the last H entries, ring contents in order."""
    w = probe
    hp, hr = RING_HP, RING_HR
    rng = np.random.default_rng(2)
    refs_p = [deque(maxlen=h) for h in hp]
    refs_r = [deque(maxlen=h) for h in hr]
    w.load_state(_blank(w))
    w.clear()
    for n_p, n_r in ((12, 8), (0, 2), (25, 13), (7, 0)):
        st = _blank(w)
        for e in range(len(hp)):
            _put_robot(st, e, 0, 0.0, 0.0, task=int(rng.integers(2)), odo=2.5)
            for i, (x, y) in enumerate(_cone_spots(n_r, 1.0, rng.uniform(-5, 5))):
                _put_robot(st, e, 1 + i, x, y, task=int(rng.integers(2)))
                refs_r[e].append(int(st["task"][e, 1 + i]))
            for p, (x, y) in enumerate(_cone_spots(n_p, 0.8, rng.uniform(-5, 5))):
                st["px"][e, p], st["py"][e, p] = x, y
                st["ptype"][e, p] = int(rng.integers(2))
                refs_p[e].append(int(st["ptype"][e, p]))
        w.load_state(st)  # histories are kept: no clear()
        w.advance(1)
        h = w.histories()
        for e in range(len(hp)):
            for pre, H, ref in (("ph", hp[e], refs_p[e]), ("rh", hr[e], refs_r[e])):
                buf, head = h[f"{pre}_buf"][e, 0], h[f"{pre}_head"][e, 0]
                n = int(h[f"{pre}_len"][e, 0])
                assert buf.shape == (30,)
                assert n == len(ref) <= H, (e, pre)
                assert _ring_contents(buf, head, n, H) == list(ref), (e, pre)
                assert h[f"{pre}_cnt"][e, 0].tolist() == [list(ref).count(0),
                                                           list(ref).count(1)], (e, pre)
    # every round observed exactly once per environment; the sightings were all counted
    m = w.metrics()
    assert m["obs"][:S0].tolist() == [4, 4, 4] and (m["obs"][S0:] == 0).all()
    assert m["pseen"][:S0].tolist() == [44] * 3 and m["rseen"][:S0].tolist() == [23] * 3


def _pick_tick(seed, run, prob, want_switch, ticks):
    """A tick whose switching draw for robot 0 lies clearly below ``prob`` (want_switch) or
    clearly above it; for prob = 0, the tick with the smallest draw (a switch would need only
    a tiny probability)."""
    from lmms.kernels import rng

    t = np.arange(ticks)
    u = rng.uniform_np(seed, run, 0, t, rng.OBSERVE_SWITCH)
    if prob <= 0.0:
        return int(t[np.argmin(u)]), float(u.min())
    ok = (u < prob - 1e-4) if want_switch else (u > prob + 1e-4)
    assert ok.any()
    k = int(np.flatnonzero(ok)[0])
    return int(t[k]), float(u[k])


def test_kernel_switching_step_draw_for_draw(probe):
    """The kernel's decision after an observation, against lmms.rule and the counter-based
    draw u = rng.uniform_np(seed, run id, robot id, tick, OBSERVE_SWITCH): switch iff
    u < (R - P)(1 - P). Each case is one environment (histories of 5 in 30-wide buffers); its
    tick is chosen so that the draw lies clearly on the intended side of the probability
    (switch or stay), or is the smallest available draw where the rule gives 0 (empty
    histories, R = P, R < P). The cases run in rounds of as many as the world has
    environments after the rings.

    Step A: robot 0 observes a hand-placed cone (known puck and robot colours), filling its
    empty histories, and decides. Step B: with those histories kept and nothing in its cone,
    it observes again (a task set anew: the other task in half the environments), and decides
    on the unchanged histories."""
    w = probe
    per_round = w.E - S0
    switched_a, stayed_b = 0, []
    for first in range(0, len(SWITCH_ENVS), per_round):
        n_a, expect_b = _switching_round(w, SWITCH_ENVS[first:first + per_round])
        switched_a += n_a
        stayed_b += [task == k % 2 for k, task in enumerate(expect_b)]
    assert 0 < switched_a < len(SWITCH_ENVS)  # both outcomes occur in step A
    assert not all(stayed_b)  # some switched in step B too


def _switching_round(w, cases):
    """Steps A and B of :func:`test_kernel_switching_step_draw_for_draw` for ``cases`` in
    environments ``S0 ..``; returns step A's number of switches and step B's tasks."""
    from lmms.kernels import rng
    from lmms.rule import switch_probability_counts

    seed, ticks = w.host_seed, 900
    n = len(cases)
    envs = slice(S0, S0 + n)
    assert list(w.run_ids[envs]) == list(range(S0, S0 + n))  # run ids: the env index
    st = _blank(w)
    expect_a = []
    cnt_p, cnt_r, n_switch = np.zeros((n, 2), int), np.zeros((n, 2), int), np.zeros(n, int)
    for k, ((task, lp, a, lr, b), want) in enumerate(cases):
        e = S0 + k
        _put_robot(st, e, 0, 0.0, 0.0, task=task, odo=2.5)
        # own/other colours interleaved in index order
        ptypes = [task] * a + [1 - task] * (lp - a)
        rtasks = [task] * b + [1 - task] * (lr - b)
        ptypes = ptypes[::2] + ptypes[1::2]
        rtasks = rtasks[1::2] + rtasks[::2]
        for p, (x, y) in enumerate(_cone_spots(lp, 0.8, 3.0)):
            st["px"][e, p], st["py"][e, p], st["ptype"][e, p] = x, y, ptypes[p]
        for i, (x, y) in enumerate(_cone_spots(lr, 1.6, -3.0)):
            _put_robot(st, e, 1 + i, x, y, task=rtasks[i])
        cnt_p[k] = np.bincount(np.array(ptypes, int), minlength=2)
        cnt_r[k] = np.bincount(np.array(rtasks, int), minlength=2)
        prob = _f32_rule(b, lr, a, lp)
        # the float32 kernel rule is lmms.rule's
        assert prob == pytest.approx(float(switch_probability_counts(b, lr, a, lp)), abs=1e-6)
        t, u = _pick_tick(seed, e, float(prob), want, ticks)
        assert u == rng.uniform_np(seed, e, 0, t, rng.OBSERVE_SWITCH)
        st["tick"][e] = t
        sw = bool(np.float32(u) < prob)
        assert sw == (want and prob > 0.0)
        expect_a.append(1 - task if sw else task)
        n_switch[k] += sw
    w.load_state(st)
    w.clear()
    w.advance(1)
    st = w.state()
    h = w.histories()
    assert np.array_equal(h["ph_len"][envs, 0], cnt_p.sum(1))
    assert np.array_equal(h["rh_len"][envs, 0], cnt_r.sum(1))
    assert np.array_equal(h["ph_cnt"][envs, 0], cnt_p)
    assert np.array_equal(h["rh_cnt"][envs, 0], cnt_r)
    assert st["task"][envs, 0].tolist() == expect_a
    assert np.array_equal(w.metrics()["switches"][envs].sum(1), n_switch)
    # the other robots did not observe (odometry 0)
    assert w.metrics()["obs"][envs].tolist() == [1] * n

    switched_a = int(n_switch.sum())
    # step B: nothing in the cone; the histories from step A decide
    st2 = _blank(w)
    expect_b = []
    for k in range(n):
        e = S0 + k
        task = k % 2
        _put_robot(st2, e, 0, float(st["rx"][e, 0]), float(st["ry"][e, 0]), task=task,
                   odo=2.5)
        st2["hc"][e, 0], st2["hs"][e, 0] = st["hc"][e, 0], st["hs"][e, 0]
        lp, lr = int(cnt_p[k].sum()), int(cnt_r[k].sum())
        prob = _f32_rule(cnt_r[k, task], lr, cnt_p[k, task], lp)
        t, u = _pick_tick(seed, e, float(prob), k % 4 < 2, ticks)
        st2["tick"][e] = t
        sw = bool(np.float32(u) < prob)
        expect_b.append(1 - task if sw else task)
        n_switch[k] += sw
    w.load_state(st2)  # no clear(): the histories stay
    w.advance(1)
    h2 = w.histories()
    for key in ("ph_len", "rh_len", "ph_cnt", "rh_cnt", "ph_head", "rh_head"):
        assert np.array_equal(h2[key][envs], h[key][envs]), key
    assert w.state()["task"][envs, 0].tolist() == expect_b
    assert np.array_equal(w.metrics()["switches"][envs].sum(1), n_switch)
    assert w.metrics()["obs"][envs].tolist() == [2] * n
    return switched_a, expect_b


# ------------------------------------------------------------------ 4. legality


@pytest.mark.parametrize("driver", DRIVERS)
def test_respawned_pucks_are_legal_and_many_were_collected(ti_runtime, driver):
    """The paper's arena with 250 pucks (the small worlds' 256 puck slots: their engine),
    1000 ticks, inspected after every tick. Every puck
    always lies within the wall clearance, R - max(puck radius, wall_clearance). A puck that
    moved was just respawned (pucks move only then): at that moment it is clear of every
    robot body (centre distance >= robot radius + puck radius) and of every puck not
    respawned in the same tick (>= one puck diameter); the initial layout is clear too.
    Respawns equal the collected pucks, and there are hundreds of them (~700)."""
    sc = _small(20, 250, history=10, duration=100.0)
    R = math.sqrt(sc.arena.area / math.pi)
    rr, pr = 0.5 * sc.robots.diameter, 0.5 * sc.pucks.diameter
    lim = R - max(pr, sc.pucks.wall_clearance)
    eps = 1e-5
    w = _world(sc, 2, seed=8, driver=driver)
    try:
        w.reset()
        st = w.state()

        def check(st, moved):
            assert (np.hypot(st["px"], st["py"]) <= lim + eps).all()
            for e, p in zip(*np.nonzero(moved), strict=True):
                d_rob = np.hypot(st["rx"][e] - st["px"][e, p], st["ry"][e] - st["py"][e, p])
                assert d_rob[st["alive"][e] != 0].min() >= rr + pr - eps, (e, p)
                others = ~moved[e] & (st["ptype"][e] >= 0)
                if moved[e].all():  # the initial layout: every other puck
                    others = (st["ptype"][e] >= 0) & (np.arange(len(others)) != p)
                d_puck = np.hypot(st["px"][e, others] - st["px"][e, p],
                                  st["py"][e, others] - st["py"][e, p])
                assert d_puck.min() >= 2 * pr - eps, (e, p)

        check(st, np.ones_like(st["ptype"], dtype=bool))
        respawns = 0
        for _ in range(1000):
            w.advance(1)
            new = w.state()
            moved = (new["px"] != st["px"]) | (new["py"] != st["py"])
            check(new, moved)
            respawns += int(moved.sum())
            st = new
        m = w.metrics()
        assert m["respawn_fail"].sum() == 0
        assert m["collected"].sum() == respawns
        assert respawns >= 400
    finally:
        w.close()


def test_no_robot_overlap_in_a_crowded_arena_under_both_drivers(drivers_side_by_side):
    """64 robots in a 20 m^2 arena (22 % of the floor covered) with the sonar cut to 2 cm,
    so that robots do run into each other and only the collision rule (a move is accepted
    only if clear of every other robot's old and candidate position) keeps them apart. Every
    100 of 600 ticks: no two bodies overlap, all lie inside the wall, both drivers agree
    bit for bit, and moves were being blocked (the rule was at work)."""
    sc = _small(64, 30, history=10, duration=60.0)  # the small worlds' engine (64 slots)
    sc.arena.area = 20.0
    sc.sensors.sonar_range = 0.02
    R = math.sqrt(sc.arena.area / math.pi)
    rr = 0.5 * sc.robots.diameter
    worlds = drivers_side_by_side(sc, 2, seed=17)
    try:
        for w in worlds.values():
            w.reset()
        start = worlds["env"].state()
        for _ in range(6):
            for w in worlds.values():
                w.advance(100)
            states = {d: w.state() for d, w in worlds.items()}
            _assert_same(states["env"], states["robot"], "drivers")
            st = states["env"]
            assert (np.hypot(st["rx"], st["ry"]) <= R - rr + 1e-5).all()
            for e in range(2):
                x, y = st["rx"][e].astype(np.float64), st["ry"][e].astype(np.float64)
                d = np.hypot(x[:, None] - x[None, :], y[:, None] - y[None, :])
                d[np.diag_indices(len(x))] = np.inf
                assert d.min() >= 2 * rr - 1e-5, e
            # robots whose move of the last tick was refused (``accept`` = 0)
            assert (st["accept"] == 0).sum() > 20
        moved = np.hypot(st["rx"] - start["rx"], st["ry"] - start["ry"])
        assert np.median(moved) > 0.5
    finally:
        for w in worlds.values():
            w.close()


# ------------------------------------------------------------------ 5. thread count

_CHILD = textwrap.dedent("""
    import os, sys
    os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
    import numpy as np
    import taichi as ti
    from lmms.kernels import runtime
    from lmms.kernels.world import World
    from lmms.scenario import Scenario

    threads, path = int(sys.argv[1]), sys.argv[2]
    runtime.ensure_init("cpu", threads)
    sc = Scenario.paper(history=10)
    # 2 x 1 200 robot slots: every parallel loop of the tick (over (environment, robot) and
    # (environment, puck)) has well over Taichi's ~1 000 iterations below which it runs on
    # one thread, so the 2-thread child really splits them (the shape of test_sensing's
    # thread test: both run on one compiled engine per thread count)
    sc.robots.count = 1200
    sc.pucks.count = 2400
    sc.arena.area = 8000.0
    sc.run.duration = 20.0
    sc.schedule.events = []
    w = World(sc, 2, seed=23, driver="robot", grid_serial=False)
    w.reset()
    w.advance(200)
    out = {f"state_{k}": v for k, v in w.state().items()}
    out.update({f"hist_{k}": v for k, v in w.histories().items()})
    out.update({f"metric_{k}": v for k, v in w.metrics().items()})
    out["threads"] = np.array(ti.lang.impl.current_cfg().cpu_max_num_threads)
    w.close()
    np.savez(path, **out)
""")


def test_robot_driver_identical_at_1_and_2_threads(tmp_path, run_children):
    """Two child processes, Taichi on the CPU with 1 and with 2 threads, run the same two
    1 200-robot environments with the robot-parallel driver's parallel tick (loops of 2 400
    robots and 4 800 pucks: above Taichi's serial threshold; atomics, spatial re-sorts) for
    200 ticks: every state array, history and metric is bit-identical."""
    paths = {t: tmp_path / f"t{t}.npz" for t in (1, 2)}
    # the engines of test_sensing's thread test: compiled once, whichever runs first
    run_children(_CHILD, {t: [t, p] for t, p in paths.items()}, exclusive="thread-engines")
    a, b = (dict(np.load(paths[t])) for t in (1, 2))
    assert int(a.pop("threads")) == 1 and int(b.pop("threads")) == 2
    _assert_same(a, b, "1 vs 2 threads")
    assert a["metric_obs"].sum() > 1000 and a["metric_collected"].sum() > 0
    assert a["metric_switches"].sum() > 0

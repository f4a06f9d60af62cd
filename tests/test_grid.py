"""The uniform grids of the robot-parallel driver hold exactly what a brute-force search finds,
and the env-parallel driver's neighbour-list overflow (more than ``NB`` robots within ``nb_r``)
falls back to a full scan that gives the robot driver's results bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from lmms.kernels.grids import VOID
from lmms.scenario import Scenario

E = 2  # environments: the grids have an environment axis
N = 60  # robots: crowded in the paper's arena, so the robot grid's cells are nb_r wide
P = 50


def crowded_scenario() -> Scenario:
    sc = Scenario.paper(history=10)
    sc.robots.count = N
    sc.pucks.count = P
    sc.run.duration = 100.0
    sc.schedule.events = []
    return sc


@pytest.fixture
def robot_world(ti_runtime):
    from lmms.kernels.world import World

    w = World(crowded_scenario(), E, seed=11, driver="robot")
    w.reset()
    yield w
    w.close()


def f32_cell(v, R, cell, G):
    """The kernels' ``grid_index`` in float32 arithmetic, as Taichi evaluates it (times the
    float32 reciprocal of the cell size)."""
    q = (np.float32(v) + np.float32(R)) * np.float32(1.0 / cell)
    return np.clip(np.floor(q).astype(np.int64), 0, G - 1)


def check_puck_grids(w, now, e):
    """Environment e's puck grid and overflow grid against the pucks in state ``now``."""
    g_start, g_idx = w.logical(w.g_start), w.logical(w.g_idx)
    g_x, g_y, g_slot = w.logical(w.g_x), w.logical(w.g_y), w.logical(w.g_slot)
    o_start, o_idx = w.logical(w.o_start), w.logical(w.o_idx)
    o_x, o_y, o_n = w.logical(w.o_x), w.logical(w.o_y), w.logical(w.o_n)
    # the puck grid: as sorted at its last full sort, the pucks live then, each under
    # its own key (cell, or type and cell); the slots of pucks moved since are voided
    # (position VOID) and those pucks are in the overflow grid instead, under their
    # coarse (type, cell) key with their current position: together, exactly the live
    # pucks, each once, with its position
    G = w.G
    live = now["ptype"][e] >= 0
    n_keys = g_start.shape[1] - 1
    assert n_keys in (G * G, w.K * G * G)
    n_sorted = g_start[e, n_keys]
    assert g_start[e, 0] == 0
    assert np.all(np.diff(g_start[e]) >= 0)
    held = g_idx[e, :n_sorted]
    void = g_x[e, :n_sorted] == np.float32(VOID)
    assert np.array_equal(void, g_y[e, :n_sorted] == np.float32(VOID))
    kept = held[~void]
    over = o_idx[e, :o_start[e, -1]]
    assert o_start[e, -1] == o_n[e] == void.sum() and o_n[e] <= w.OL
    assert sorted(np.concatenate([kept, over])) == list(np.flatnonzero(live))
    assert np.array_equal(g_slot[e, kept], np.flatnonzero(~void))
    assert np.all(g_slot[e, over] == -1)
    fx = f32_cell(now["px"][e], w.R, w.cell, G)
    fy = f32_cell(now["py"][e], w.R, w.cell, G)
    key = fy * G + fx if n_keys == G * G else now["ptype"][e] * G * G + fy * G + fx
    key_of_slot = np.repeat(np.arange(n_keys), np.diff(g_start[e]))
    assert np.array_equal(key_of_slot[~void], key[kept])
    assert np.array_equal(g_x[e, :n_sorted][~void], now["px"][e][kept])
    assert np.array_equal(g_y[e, :n_sorted][~void], now["py"][e][kept])
    OG = w.OG
    okey = now["ptype"][e] * OG * OG + (fy // w.OF) * OG + fx // w.OF
    okey_of_slot = np.repeat(np.arange(o_start.shape[1] - 1), np.diff(o_start[e]))
    assert np.array_equal(okey_of_slot, okey[over])
    assert np.array_equal(o_x[e, :len(over)], now["px"][e][over])
    assert np.array_equal(o_y[e, :len(over)], now["py"][e][over])


# ---- layouts: uniform, on cell edges and corners, at the wall, just inside nb_r of another

def _layout(draw, w, n, cell, grid, body_r):
    """n points in the arena of world w, drawn by hypothesis; float64 arrays."""
    lim = w.R - body_r
    edges = [-w.R + k * cell for k in range(grid + 1) if abs(-w.R + k * cell) < lim]
    xs, ys = np.zeros(n), np.zeros(n)
    for i in range(n):
        kind = draw(st.sampled_from(["uniform", "xedge", "yedge", "corner", "wall", "near"]))
        a = draw(st.floats(0.0, 2.0 * math.pi))
        u = draw(st.floats(0.0, 1.0))
        x, y = lim * math.sqrt(u) * math.cos(a), lim * math.sqrt(u) * math.sin(a)
        if kind in ("xedge", "corner"):
            x = draw(st.sampled_from(edges))
            y = math.sqrt(max(0.0, lim * lim - x * x)) * (2.0 * u - 1.0)
        if kind in ("yedge", "corner"):
            y = draw(st.sampled_from(edges))
            if kind == "yedge":
                x = math.sqrt(max(0.0, lim * lim - y * y)) * (2.0 * u - 1.0)
            elif x * x + y * y > lim * lim:
                x = math.copysign(math.sqrt(max(0.0, lim * lim - y * y)), x)
        if kind == "wall":
            x, y = lim * math.cos(a), lim * math.sin(a)
        if kind == "near" and i > 0:
            j = draw(st.integers(0, i - 1))
            d = (w.nb_r - 1e-4) * (1.0 - 10.0 ** -draw(st.floats(1.0, 7.0)))
            x, y = xs[j] + d * math.cos(a), ys[j] + d * math.sin(a)
            r = math.hypot(x, y)
            if r > lim:
                x, y = x * lim / r, y * lim / r
        xs[i], ys[i] = x, y
    return xs, ys


@st.composite
def layouts(draw, w):
    rx, ry, alive, px, py, ptype = [], [], [], [], [], []
    for _ in range(w.E):
        x, y = _layout(draw, w, w.N, w.rcell, w.RG, w.RR)
        rx.append(x)
        ry.append(y)
        alive.append(draw(st.lists(st.sampled_from([1, 1, 1, 1, 0]), min_size=w.N,
                                   max_size=w.N)))
        x, y = _layout(draw, w, w.P, w.cell, w.G, w.PR)
        px.append(x)
        py.append(y)
        ptype.append(draw(st.lists(st.sampled_from([0, 1, 1, -1]), min_size=w.P,
                                   max_size=w.P)))
    f = np.float32
    return {"rx": np.array(rx, f), "ry": np.array(ry, f), "alive": np.array(alive, np.int32),
            "px": np.array(px, f), "py": np.array(py, f), "ptype": np.array(ptype, np.int32)}


@settings(max_examples=12, derandomize=True, deadline=None, database=None,
          phases=(Phase.explicit, Phase.generate),  # no shrinking: each example is a tick
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                 HealthCheck.large_base_example,
                                 HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_grids_hold_what_brute_force_finds(robot_world, data):
    w = robot_world
    lay = data.draw(layouts(w))
    w.load_state(lay)
    w.advance(1)
    # the robot grid as built at the start of that tick, over memory slots; slot k holds
    # robot rid[e, k] (the driver keeps robots in spatial order)
    rid = w.logical(w.rid)
    rg_start = w.logical(w.rg_start)
    rg_idx = w.logical(w.rg_idx)
    now = w.state()  # pucks after the tick (the puck grid is kept up to date)
    RG = w.RG
    for e in range(w.E):
        x = lay["rx"][e].astype(np.float64)
        y = lay["ry"][e].astype(np.float64)
        alive = lay["alive"][e] != 0
        assert sorted(rid[e]) == list(range(w.N))
        # every alive robot exactly once, in the cell of its position
        n_alive = int(alive.sum())
        assert rg_start[e, RG * RG] == n_alive
        assert np.all(np.diff(rg_start[e]) >= 0) and rg_start[e, 0] == 0
        members = rid[e, rg_idx[e, :n_alive]]
        assert sorted(members) == list(np.flatnonzero(alive))
        cx = f32_cell(lay["rx"][e], w.R, w.rcell, RG)
        cy = f32_cell(lay["ry"][e], w.R, w.rcell, RG)
        cell_of = np.repeat(np.arange(RG * RG), np.diff(rg_start[e]))
        assert np.array_equal(cell_of, (cy * RG + cx)[members])
        # the 3 x 3 cells around each robot hold every alive robot within nb_r. The cell
        # index is computed in float32, so a pair within a few ulp (~1e-6 m) of nb_r apart
        # across two cell edges may be missed; nb_r carries a 1-mm margin over the farthest
        # reach any user needs (sonar: sonar_range + 2 RR), so 0.1 mm less is required here
        assert w.nb_r - 1e-4 > w.sonar_range + 2 * w.RR
        reach = w.nb_r - 1e-4
        d2 = (x[:, None] - x[None, :]) ** 2 + (y[:, None] - y[None, :]) ** 2
        for i in np.flatnonzero(alive):
            want = set(np.flatnonzero((d2[i] < reach ** 2) & alive)) - {i}
            got = set()
            for gy in range(max(0, cy[i] - 1), min(RG - 1, cy[i] + 1) + 1):
                lo = rg_start[e, gy * RG + max(0, cx[i] - 1)]
                hi = rg_start[e, gy * RG + min(RG - 1, cx[i] + 1) + 1]
                got.update(rid[e, rg_idx[e, lo:hi]].tolist())
            miss = sorted(want - got)
            assert not miss, "; ".join(
                f"env {e}: robot {j} at ({x[j]!r}, {y[j]!r}), cell ({cx[j]}, {cy[j]}), is "
                f"{math.sqrt(d2[i, j])!r} m from robot {i} at ({x[i]!r}, {y[i]!r}), cell "
                f"({cx[i]}, {cy[i]}), but not among its 3 x 3 cells (rcell {w.rcell!r}, "
                f"nb_r {w.nb_r!r})" for j in miss)
        check_puck_grids(w, now, e)


def test_env_driver_neighbour_overflow_matches_robot_driver(drivers_side_by_side):
    """25 robots packed 0.32 m apart: the middle ones have up to 24 neighbours within nb_r,
    more than the env driver's list holds (NB); it must fall back to scanning every robot and
    give exactly the robot driver's results."""

    sc = crowded_scenario()
    worlds = drivers_side_by_side(sc, E, seed=11)
    try:
        for w in worlds.values():
            w.reset()
        st0 = worlds["env"].state()
        g = np.arange(5) * 0.32
        bx, by = np.meshgrid(g - g.mean(), g - g.mean())
        centres = [(2.0, -1.0), (-6.5, 6.5)]  # open floor; near the wall
        for e, (ox, oy) in enumerate(centres):
            st0["rx"][e, :25] = ox + bx.ravel()
            st0["ry"][e, :25] = oy + by.ravel()
            # keep the other robots clear of the pack
            far = np.hypot(st0["rx"][e, 25:] - ox, st0["ry"][e, 25:] - oy) < 1.5
            st0["rx"][e, 25:][far] = -ox
            st0["ry"][e, 25:][far] = -oy + 0.4 * np.arange(far.sum())
        for w in worlds.values():
            w.load_state(st0)
            w.advance(1)
        env = worlds["env"]
        assert env.NB < 24
        assert (env.logical(env.nb_cnt) > env.NB).any(), "the neighbour list did not overflow"
        for chunk in range(3):
            a, b = worlds["env"].state(), worlds["robot"].state()
            for k in a:
                assert np.array_equal(a[k], b[k]), (chunk, k)
            for w in worlds.values():
                w.advance(100)
        ha, hb = worlds["env"].histories(), worlds["robot"].histories()
        for k in ha:
            assert np.array_equal(ha[k], hb[k]), k
        ma, mb = worlds["env"].metrics(), worlds["robot"].metrics()
        for k in ma:
            assert np.array_equal(ma[k], mb[k]), k
    finally:
        for w in worlds.values():
            w.close()


def test_puck_grids_stay_exact_over_many_ticks(robot_world):
    """After hundreds of ticks of collecting (pucks respawning into the overflow grid, again
    and again) both puck grids still hold exactly the live pucks. (Full sorts when the list
    runs full: tests/test_drivers.py.)"""
    w = robot_world
    w.reset()
    collected = 0
    for _ in range(6):
        w.advance(100)
        now = w.state()
        for e in range(w.E):
            check_puck_grids(w, now, e)
        collected = int(w.metrics()["collected"].sum())
    assert collected > w.E * w.P  # more respawns than pucks: many pucks moved twice
    assert (w.logical(w.o_n) > 0).all()


def test_in_tick_full_sorts_keep_the_puck_grids_exact(ti_runtime, monkeypatch):
    """The robot driver's in-tick full sort (the overflow list ran full; taken from the
    sorted arrays and the moved pucks, :meth:`GridsMixin.merge_puck_grids_parallel`) leaves
    both grids holding exactly the live pucks, sort after sort. A list of 3 pucks runs full
    every few ticks."""
    from lmms.kernels.world import World

    monkeypatch.setattr(World, "overflow_min", 3)
    w = World(crowded_scenario(), E, seed=12, driver="robot", grid_serial=False)
    assert w.OL == 3
    try:
        w.reset()
        sorts = 0
        prev = w.logical(w.o_n).copy()
        for _ in range(40):
            w.advance(5)
            on = w.logical(w.o_n).copy()
            sorts += int((on < prev).sum())  # the list was emptied by a full sort
            prev = on
            now = w.state()
            for e in range(w.E):
                check_puck_grids(w, now, e)
        assert sorts >= 10
    finally:
        w.close()

"""The recorder (frames at the requested ticks, nothing changed by recording), the arena
drawings (disc and density views) and ``lmms render`` (files, frame counts, bad input)."""

import numpy as np
import pytest

from lmms.kernels.status import ACTIVE, GONE, STOPPED
from lmms.recorder import Frame, Recorder, time_to_tick
from lmms.scenario import ProportionChange, Scenario

ROBOT_KEYS = (("x", "rx"), ("y", "ry"), ("heading", "heading"), ("task", "task"),
              ("status", "alive"), ("behaviour", "beh"), ("puck_x", "px"), ("puck_y", "py"),
              ("puck_type", "ptype"))


def small(duration=100.0, runs=2, **run) -> Scenario:
    """The paper's arena and swarm, a short run, no schedule events."""
    sc = Scenario.paper(history=10)
    sc.run.duration = duration
    sc.run.runs = runs
    sc.run.seed = 7
    for k, v in run.items():
        setattr(sc.run, k, v)
    sc.schedule.events = []
    return sc


def test_frames_equal_the_world_state_at_their_ticks(ti_runtime):
    """Run 1 recorded from a 2-run simulation equals a separate one-environment world of
    run id 1 advanced to the same ticks; 0.25 s is recorded at tick 3 (ceil), 0 at tick 0."""
    from lmms import simulate
    from lmms.kernels.world import World

    sc = small()
    rec = Recorder([100.0, 0.0, 0.25, 30.0, 30.0], run=1)
    simulate(sc, processes=[rec], progress=False)
    assert [f.tick for f in rec.frames] == [0, 3, 300, 1000]
    assert [f.time for f in rec.frames] == pytest.approx([0.0, 0.3, 30.0, 100.0])
    w = World(sc, 1, seed=sc.run.seed, run_ids=[1])
    try:
        w.reset()
        for f in rec.frames:
            w.advance(f.tick - int(w.state()["tick"][0]))
            st = w.state()
            assert st["tick"][0] == f.tick
            for key, sk in ROBOT_KEYS:
                np.testing.assert_array_equal(getattr(f, key), st[sk][0], err_msg=key)
    finally:
        w.close()
    # and the robots moved: the frames are not all the same state
    assert not np.array_equal(rec.frames[0].x, rec.frames[-1].x)


@pytest.mark.parametrize("driver", ["env", "robot"])
def test_recording_leaves_the_result_byte_identical(ti_runtime, tmp_path, driver):
    """The same Result files with and without a recorder (the robot-parallel driver
    re-orders robots in memory when state is read; that must not show either)."""
    from lmms import simulate

    sc = small(duration=40.0, driver=driver)
    sc.schedule.events = [ProportionChange(20.0, [0.8, 0.2])]
    plain = simulate(sc, progress=False)
    rec = Recorder(np.arange(0.0, 40.01, 0.5), run=0)
    recorded = simulate(sc, processes=[rec], progress=False)
    assert len(rec.frames) == 81
    plain.save(tmp_path / "plain")
    recorded.save(tmp_path / "recorded")
    for name in ("timeseries.csv", "switches.csv", "observations.csv", "summary.json"):
        assert (tmp_path / "plain" / name).read_bytes() == \
            (tmp_path / "recorded" / name).read_bytes(), name


def test_a_frame_shows_the_world_before_an_event_at_its_time(ti_runtime):
    """Like the Result's samples: at 30 s (the change) still 30 % red pucks, one tick later
    80 %; the shares match the Result's at every sample time."""
    from lmms import simulate

    sc = small(duration=60.0, runs=1)
    sc.schedule.events = [ProportionChange(30.0, [0.8, 0.2])]
    rec = Recorder([0.0, 10.0, 20.0, 30.0, 30.1, 40.0, 50.0, 60.0])
    res = simulate(sc, processes=[rec], progress=False)
    by_time = {round(f.time, 6): f for f in rec.frames}
    assert by_time[30.0].task_shares(2)[1][0] == pytest.approx(0.3)
    assert by_time[30.1].task_shares(2)[1][0] == pytest.approx(0.8)
    for i, t in enumerate(res.times):
        robots, pucks = by_time[round(float(t), 6)].task_shares(2)
        np.testing.assert_allclose(robots, res.robot_fraction[0, i])
        np.testing.assert_allclose(pucks, res.puck_fraction[0, i])


def test_rendered_run_r_is_run_r_of_a_full_run(ti_runtime):
    """What ``lmms render --run 2`` simulates (runs 0..2, the run cut at the last frame)
    gives run 2's shares of the full ``lmms run`` (3 runs, full duration) at each sample."""
    from lmms import simulate
    from lmms.cli.render import truncated

    sc = small(duration=200.0, runs=3)
    full = simulate(sc, progress=False)
    cut, notes = truncated(sc, 100.0)
    assert cut.run.duration == 100.0 and notes == []
    rec = Recorder(np.arange(0.0, 100.01, 10.0), run=2)
    simulate(cut, runs=3, processes=[rec], progress=False)
    robots = np.array([f.task_shares(2)[0] for f in rec.frames])
    np.testing.assert_array_equal(robots, full.robot_fraction[2, :11])
    assert not np.array_equal(full.robot_fraction[2, :11], full.robot_fraction[1, :11])


def test_recorder_checks_times_and_run():
    from lmms.scenario import ScenarioError

    sc = small()
    Recorder([0.0, 100.0], run=1).check(sc)
    for times, run, needle in (([101.0], 0, "within the run"), ([-1.0], 0, "within the run"),
                               ([float("nan")], 0, "within the run"), ([], 0, "at least"),
                               ([1.0], 2, "run index 2"), ([1.0], -1, "run index -1")):
        with pytest.raises(ScenarioError, match=needle):
            Recorder(times, run=run).check(sc)
    assert time_to_tick(30.0, 0.1) == 300 and time_to_tick(0.25, 0.1) == 3


# ------------------------------------------------------------------------------ drawing


def hand_frame(sc: Scenario) -> Frame:
    """Four robots (red, green, failed, empty slot) and three pucks (red, green, empty)."""
    return Frame(time=12.0, tick=120, run=0,
                 x=np.array([0.0, 2.0, -3.0, 0.0], np.float32),
                 y=np.array([0.0, 1.0, 4.0, 0.0], np.float32),
                 heading=np.array([0.0, 1.0, 2.0, 0.0], np.float32),
                 task=np.array([0, 1, 0, 0], np.int32),
                 status=np.array([ACTIVE, ACTIVE, STOPPED, GONE], np.int32),
                 behaviour=np.zeros(4, np.int32),
                 puck_x=np.array([1.0, -1.0, 0.0], np.float32),
                 puck_y=np.array([1.0, -1.0, 0.0], np.float32),
                 puck_type=np.array([0, 1, -1], np.int32))


def test_disc_view_draws_each_robot_puck_and_cone():
    from matplotlib import colors as mcolors
    from matplotlib.collections import LineCollection, PatchCollection, PathCollection

    from lmms.render import FAILED_COLOUR, build_snapshot, task_colours

    sc = small()
    f = hand_frame(sc)
    fig = build_snapshot([f, f], sc, cones=True)
    ax = fig.axes[0]
    assert ax.get_title() == "t = 12 s · robots on red 0.50 · red pucks 0.50"
    scatters = [c for c in ax.collections if isinstance(c, PathCollection)]
    red_pucks, green_pucks, robots = scatters
    assert len(red_pucks.get_offsets()) == 1 and len(green_pucks.get_offsets()) == 1
    assert len(robots.get_offsets()) == 3  # the empty slot is not drawn
    face = robots.get_facecolors()[:, :3]
    red, green = task_colours(sc.tasks.names)
    np.testing.assert_allclose(face, [mcolors.to_rgb(red), mcolors.to_rgb(green),
                                      mcolors.to_rgb(FAILED_COLOUR)])
    cones = [c for c in ax.collections if isinstance(c, PatchCollection)]
    assert len(cones) == 1 and len(cones[0].get_paths()) == 2  # active robots only
    headings = [c for c in ax.collections if isinstance(c, LineCollection)]
    assert len(headings[-1].get_segments()) == 3
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert labels == ["robot on red", "robot on green", "failed robot", "red puck",
                      "green puck", "camera cone"]
    no_cones = build_snapshot([f], sc)
    assert not [c for c in no_cones.axes[0].collections if isinstance(c, PatchCollection)]


def test_trails_join_earlier_frames_to_now():
    from matplotlib.collections import LineCollection

    from lmms.render import build_snapshot, trail_frames

    sc = small()
    f = hand_frame(sc)
    older = [Frame(**{**f.__dict__, "time": t, "tick": round(t * 10),
                      "x": f.x - (12.0 - t) * 0.1}) for t in (0.0, 5.0, 8.0, 11.0)]
    assert [g.time for g in trail_frames(older, f, 5.0)] == [8.0, 11.0]
    fig = build_snapshot([f], sc, trails=5.0, history=older)
    trail = [c for c in fig.axes[0].collections if isinstance(c, LineCollection)][0]
    segs = trail.get_segments()
    assert len(segs) == 3 and len(segs[0]) == 3  # 3 drawn robots, 8 s, 11 s and now
    np.testing.assert_allclose(segs[0][:, 0], [-0.4, -0.1, 0.0], atol=1e-6)


def test_density_maps_count_every_robot_and_puck():
    from lmms.render import choose_view, density_bins, density_maps

    sc = small()
    g = np.random.default_rng(0)
    n, p = 3000, 5000
    r = 9.0 * np.sqrt(g.uniform(size=n))
    a = g.uniform(0, 2 * np.pi, n)
    status = np.full(n, ACTIVE)
    status[:100] = STOPPED
    f = Frame(time=0.0, tick=0, run=0, x=r * np.cos(a), y=r * np.sin(a),
              heading=np.zeros(n), task=(np.arange(n) % 3 == 0).astype(int),
              status=status, behaviour=np.zeros(n, int),
              puck_x=g.uniform(-5, 5, p), puck_y=g.uniform(-5, 5, p),
              puck_type=np.where(np.arange(p) < 1000, 0, 1))
    robots, pucks, edges = density_maps(f, sc, bins=30)
    cell = (edges[1] - edges[0]) ** 2
    active = status == ACTIVE
    assert np.nansum(robots[0]) * cell == pytest.approx((f.task[active] == 0).sum())
    assert np.nansum(robots[1]) * cell == pytest.approx((f.task[active] == 1).sum())
    assert np.nansum(pucks[0]) * cell == pytest.approx(1000)
    assert np.nansum(pucks[1]) * cell == pytest.approx(4000)
    assert np.isnan(robots[0][0, 0])  # a corner cell lies outside the wall
    big = small()
    big.robots.count = 100_000
    assert choose_view(big) == "density" and choose_view(sc) == "discs"
    assert choose_view(big, "discs") == "discs"
    assert 24 <= density_bins(sc) <= density_bins(big) <= 200


def test_density_snapshot_has_a_row_per_frame():
    from lmms.render import build_snapshot

    sc = small()
    f = hand_frame(sc)
    fig = build_snapshot([f, f, f], sc, view="density")
    assert len(fig.subfigs) == 3
    titles = [a.get_title() for a in fig.subfigs[0].axes if a.get_title()]
    assert titles == ["robots on red", "robots on green", "red pucks", "green pucks"]


# ------------------------------------------------------------------------------ the CLI

FAST = ["--set", "run.duration=100", "--set", "schedule.events=[]", "--seed", "3",
        "--quiet"]


def test_span_times_include_both_ends():
    from lmms.cli.render import parse_span, span_times

    assert len(span_times(*parse_span("0:600:10"))) == 61
    assert span_times(*parse_span("5:12:3")) == [5.0, 8.0, 11.0]
    assert span_times(*parse_span("0:0.3:0.1")) == pytest.approx([0.0, 0.1, 0.2, 0.3])


def test_render_writes_a_png_with_one_panel_per_time(ti_runtime, tmp_path):
    from PIL import Image

    from lmms.cli import main

    out = tmp_path / "sub" / "arena.png"
    assert main(["render", "--at", "0,50,100", "--cones", "--trails", "20", "--run", "1",
                 "--out", str(out), *FAST]) == 0
    with Image.open(out) as im:
        assert im.format == "PNG" and im.size[0] > 2 * im.size[1]  # three panels a row


def test_render_gif_has_one_frame_per_step(ti_runtime, tmp_path):
    from PIL import Image

    from lmms.cli import main

    out = tmp_path / "arena.gif"
    assert main(["render", "--gif", "10:60:5", "--trails", "10", "--out", str(out),
                 *FAST]) == 0
    with Image.open(out) as im:
        assert im.format == "GIF" and im.n_frames == 11
    assert [p.name for p in tmp_path.iterdir()] == ["arena.gif"]  # no temp file left


@pytest.mark.parametrize("args,needle", [
    (["--at", "0,200"], "within the run"),
    (["--at", "-5"], "within the run"),
    (["--at", "1,x"], "--at must be"),
    (["--gif", "50:50:5"], "empty"),
    (["--gif", "60:10:5"], "inverted"),
    (["--gif", "0:60:0"], "STEP must be > 0"),
    (["--gif", "0:60"], "START:END:STEP"),
    (["--gif", "0:500:10"], "within the run"),
    (["--at", "10", "--run", "2"], "run index 2"),
    (["--at", "10", "--run", "-1"], "run index -1"),
    (["--at", "10", "--trails", "-1"], "--trails"),
])
def test_bad_input_exits_2_before_simulating(monkeypatch, tmp_path, capsys, args, needle):
    import lmms.runner
    from lmms.cli import main

    def no_simulation(*a, **k):
        raise AssertionError("simulated despite bad input")

    monkeypatch.setattr(lmms.runner, "simulate", no_simulation)
    out = tmp_path / ("a.gif" if "--gif" in args else "a.png")
    rc = main(["render", *args, "--out", str(out), *FAST, "--set", "run.runs=2"])
    err = capsys.readouterr().err
    assert rc == 2
    assert needle in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


@pytest.mark.parametrize("args,out,needle", [
    (["--at", "10"], "a.txt", "not .txt"),
    (["--at", "10"], "a.gif", "not .gif"),
    (["--gif", "0:20:5"], "a.png", "not .png"),
    (["--at", "10"], "", "is a directory"),
    (["--at", "10"], "file/sub/a.png", "cannot write"),  # a folder that is a file
])
def test_bad_output_exits_2_before_simulating(monkeypatch, tmp_path, capsys, args, out,
                                               needle):
    import lmms.runner
    from lmms.cli import main

    monkeypatch.setattr(lmms.runner, "simulate", lambda *a, **k: 1 / 0)
    (tmp_path / "file").write_text("not a folder")
    rc = main(["render", *args, "--out", str(tmp_path / out), *FAST])
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, err

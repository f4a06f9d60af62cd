"""``lmms reproduce`` / ``lmms plot`` and :mod:`lmms.studies.reproduce`: a reduced study end to end,
the summary's consistency with the saved results, and the claims logic on synthetic rows."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from lmms import metrics, plots
from lmms.result import Result
from lmms.scenario import ScenarioError
from lmms.studies import common
from lmms.studies import reproduce as ex

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
HISTORIES = [10, 30]
RUNS = 3
DURATION = 3000.0


def lmms(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "lmms.cli", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=600)


@pytest.fixture(scope="module")
def study(ti_runtime, tmp_path_factory):
    """A reduced study: 2 history lengths x 3 runs x 3000 s, in-process, 2 threads."""
    out = tmp_path_factory.mktemp("repro")
    rep = ex.reproduce(HISTORIES, runs=RUNS, duration=DURATION, seed=5, threads=2, out=out,
                       progress=False)
    return rep


# -- outputs --------------------------------------------------------------------------------


def test_outputs_exist_and_parse(study):
    out = study.out
    for name in ("fig1.png", "fig2.png", "summary.csv", "report.md"):
        assert (out / name).is_file(), name
    for h in HISTORIES:
        res = Result.load(out / f"H{h}")
        assert res.runs == RUNS
        assert res.scenario.controller.puck_history == h
        assert res.scenario.controller.robot_history == h
        # shortened study: three phases, changes at duration/3 and 2*duration/3
        assert [e.time for e in res.scenario.schedule.events] == [1000.0, 2000.0]
        assert [e.puck_fractions for e in res.scenario.schedule.events] == [[0.8, 0.2],
                                                                            [0.5, 0.5]]
        assert res.scenario.run.duration == DURATION
    # one batch: every history length shares the batch's meta
    m10 = Result.load(out / "H10").meta
    assert m10["environments"] == len(HISTORIES) * RUNS
    assert study.run_info["batches"] == 1
    # no temp files left behind by the atomic writes
    assert not [p for p in out.rglob("*.tmp")]


def test_figures_are_pngs_with_one_panel_per_history(study):
    for name in ("fig1.png", "fig2.png"):
        data = (study.out / name).read_bytes()
        assert data[:8] == PNG_SIGNATURE and len(data) > 1000
    loaded = [Result.load(study.out / f"H{h}") for h in HISTORIES]
    fig = plots.build_fig1(loaded)
    assert [ax.get_title() for ax in fig.axes] == [
        f"Puck and Robot History Length = {h}" for h in HISTORIES]


def test_summary_csv_matches_saved_results(study):
    rows = ex.read_summary_csv(study.out / "summary.csv")
    header = (study.out / "summary.csv").read_text().splitlines()[0]
    assert header == ",".join(ex.SUMMARY_COLUMNS)
    assert [(r["history"], r["phase"]) for r in rows] == [(h, p) for h in HISTORIES
                                                          for p in range(3)]
    loaded = [Result.load(study.out / f"H{h}") for h in HISTORIES]
    assert ex.summary_rows(loaded) == rows  # exact: floats are written as shortest repr
    for res in loaded:
        h = res.scenario.controller.puck_history
        mine = [r for r in rows if r["history"] == h]
        stats = metrics.phase_stats(res)
        conv = metrics.phase_convergence(res)
        for r, st, cv in zip(mine, stats, conv, strict=True):
            assert (r["start"], r["end"]) == (st["start"], st["end"])
            assert r["target_red"] == st["target"]["red"]
            assert r["robot_red_mean"] == pytest.approx(st["robot_fraction_mean"]["red"])
            assert r["robot_red_std"] == pytest.approx(st["robot_fraction_std"]["red"])
            assert r["abs_error"] == pytest.approx(abs(r["robot_red_mean"] - r["target_red"]))
            assert r["convergence_time"] == cv["convergence_time"]
            assert r["converged_runs"] == cv["converged_runs"]
        # the phases' switch rates, weighted by length, give the whole-run rate
        whole = ex.whole_run_switch_rates(mine)[h]
        assert whole == pytest.approx(metrics.switches_per_robot_hour(res), rel=1e-9)


def test_report_states_each_claim_with_a_verdict(study):
    text = (study.out / "report.md").read_text()
    for n in (1, 2, 3):
        assert f"### Claim {n}: " in text
    verdicts = [c.verdict for c in study.claims]
    assert all(v in ("PASS", "FAIL") for v in verdicts)
    assert study.claims == ex.claims(ex.read_summary_csv(study.out / "summary.csv"))
    for c in study.claims:
        assert f"| {c.number} | {c.statement} | **{c.verdict}** |" in text
    assert "env-ticks/s" in text and "wall time" in text
    assert "Converged / convergence time" in text


def test_plot_redraws_figures_from_saved_results(study, tmp_path):
    for name in ("fig1.png", "fig2.png"):
        (study.out / name).unlink()
    p = lmms("plot", str(study.out))
    assert p.returncode == 0, p.stderr
    for name in ("fig1.png", "fig2.png"):
        assert (study.out / name).read_bytes()[:8] == PNG_SIGNATURE
    # per-history result directories, explicit --out
    dirs = [str(study.out / f"H{h}") for h in HISTORIES]
    p = lmms("plot", *dirs, "--out", str(tmp_path / "figs"))
    assert p.returncode == 0, p.stderr
    assert sorted(x.name for x in (tmp_path / "figs").iterdir()) == ["fig1.png", "fig2.png"]
    # default out for per-history directories: their common parent
    (study.out / "fig1.png").unlink()
    p = lmms("plot", *dirs)
    assert p.returncode == 0, p.stderr
    assert (study.out / "fig1.png").is_file()


def test_plot_rejects_a_directory_without_results(tmp_path):
    p = lmms("plot", str(tmp_path))
    assert p.returncode == 2
    assert "neither a result directory" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1


def test_cli_reproduce_writes_the_study(tmp_path):
    out = tmp_path / "r"
    p = lmms("reproduce", "--histories", "10,50", "--runs", "1", "--duration", "300",
             "--threads", "2", "--out", str(out), "--quiet")
    assert p.returncode == 0, p.stderr
    assert p.stdout.strip() == f"wrote {out}"
    assert sorted(x.name for x in out.iterdir()) == [
        "H10", "H50", "fig1.png", "fig2.png", "report.md", "summary.csv"]
    res = Result.load(out / "H50")
    assert [e.time for e in res.scenario.schedule.events] == [100.0, 200.0]
    assert len(ex.read_summary_csv(out / "summary.csv")) == 6


# -- bad input ------------------------------------------------------------------------------


@pytest.mark.parametrize("args,needle", [
    (["--histories", "10,x"], "'x' is not a positive integer"),
    (["--histories", "0"], "must be >= 1"),
    (["--histories", "10,,30"], "comma-separated"),
    (["--histories", "10,10"], "more than once"),
    (["--runs", "0"], "run.runs"),
    (["--duration", "100"], "--duration"),
    (["--duration", "3005"], "run.sample_interval"),
])
def test_bad_input_exits_2_with_one_line(args, needle, tmp_path):
    p = lmms("reproduce", *args, "--out", str(tmp_path / "x"), "--quiet")
    assert p.returncode == 2, p.stderr
    assert needle in p.stderr
    assert p.stderr.startswith("lmms: error: ")
    assert "Traceback" not in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()  # failed before anything ran or was written


def test_parse_histories_sorts():
    assert ex.parse_histories("100, 10,50") == [10, 50, 100]
    with pytest.raises(ScenarioError):
        ex.parse_histories("-3")


def test_study_events_scale_only_below_the_papers_duration():
    assert [e.time for e in common.study_events(30000.0)] == [10000.0, 20000.0]
    assert [e.time for e in common.study_events(60000.0)] == [10000.0, 20000.0]
    assert [e.time for e in common.study_events(3000.0)] == [1000.0, 2000.0]
    assert [e.time for e in common.study_events(1000.0)] == [350.0, 650.0]  # 50-s grid
    sc = common.study_scenario([10, 30], runs=2, duration=6000.0)
    assert [e.time for e in sc.schedule.events] == [2000.0, 4000.0]
    assert sc.run.runs == 2 and sc.controller.puck_history == 10


def test_plan_batches_splits_only_when_memory_runs_short():
    sc = common.study_scenario()
    assert ex.plan_batches(sc, [10, 30, 50, 100]) == [[10, 30, 50, 100]]
    one = ex.batch_bytes(sc, [100])  # the longest history alone fits, no two lengths do
    assert ex.plan_batches(sc, [10, 30, 50, 100], limit=one) == [
        [10], [30], [50], [100]]


# -- the claims logic on synthetic rows -----------------------------------------------------


def synthetic_rows(conv, rates, errors=None, histories=(10, 30, 50, 100)):
    """Rows for the paper's schedule. ``conv[p][i]``: mean-series convergence time of phase
    p at histories[i] (None = never); ``rates[p][i]``: switches per robot-hour."""
    bounds = [(0.0, 10000.0, 0.3), (10000.0, 20000.0, 0.8), (20000.0, 30000.0, 0.5)]
    rows = []
    for i, h in enumerate(histories):
        for p, (start, end, target) in enumerate(bounds):
            err = 0.02 if errors is None else errors[p][i]
            ct = conv[p][i]
            rows.append({
                "history": h, "phase": p, "start": start, "end": end, "target_red": target,
                "robot_red_mean": target + err, "robot_red_std": 0.05, "abs_error": abs(err),
                "convergence_time": ct,
                "convergence_time_mean": None if ct is None else ct * 0.8,
                "convergence_time_std": None if ct is None else 50.0,
                "converged_runs": 0 if ct is None else 30,
                "switches_per_robot_hour": rates[p][i],
            })
    return rows


GOOD_CONV = [[300.0, 400.0, 500.0, 600.0], [200.0, 800.0, 1500.0, 3000.0],
             [150.0, 700.0, 1200.0, 2500.0]]
GOOD_RATES = [[12.0, 6.0, 4.0, 2.0]] * 3


def verdicts(rows):
    return [c.verdict for c in ex.claims(rows)]


def test_claims_pass_when_the_paper_holds():
    cl = ex.claims(synthetic_rows(GOOD_CONV, GOOD_RATES))
    assert [c.verdict for c in cl] == ["PASS", "PASS", "PASS"]
    assert [c.number for c in cl] == [1, 2, 3]
    assert "12/12 mean series converged" in cl[0].numbers
    assert "0.020" in cl[0].numbers  # the distance from the target is reported
    assert "12.00 / 6.00 / 4.00 / 2.00" in cl[2].numbers


def test_claim1_fails_when_a_mean_series_never_converges():
    conv = [row[:] for row in GOOD_CONV]
    conv[0][2] = None
    assert verdicts(synthetic_rows(conv, GOOD_RATES)) == ["FAIL", "PASS", "PASS"]
    c1 = ex.claim_stable(synthetic_rows(conv, GOOD_RATES))
    assert "11/12" in c1.numbers and "H=50 phase 0" in c1.details[-1]


def test_claim2_fails_when_convergence_speeds_up_with_history():
    conv = [row[:] for row in GOOD_CONV]
    conv[2][2] = 600.0  # H=50 faster than H=30 after the second change
    assert verdicts(synthetic_rows(conv, GOOD_RATES)) == ["PASS", "FAIL", "PASS"]
    conv = [row[:] for row in GOOD_CONV]
    conv[1] = [500.0, 500.0, 500.0, 500.0]  # flat: not longer at the largest H
    assert verdicts(synthetic_rows(conv, GOOD_RATES))[1] == "FAIL"
    # phase 0 (no change before it) does not count
    conv = [row[:] for row in GOOD_CONV]
    conv[0] = [900.0, 100.0, 50.0, 10.0]
    assert verdicts(synthetic_rows(conv, GOOD_RATES))[1] == "PASS"


def test_claim2_counts_never_as_slower_than_the_phase():
    conv = [row[:] for row in GOOD_CONV]
    conv[1][3] = None  # H=100 never converges after the first change: slowest, still ok
    assert verdicts(synthetic_rows(conv, GOOD_RATES)) == ["FAIL", "PASS", "PASS"]
    conv[1][1] = None  # H=30 never, H=50 does: convergence time falls from H=30 to H=50
    assert verdicts(synthetic_rows(conv, GOOD_RATES))[1] == "FAIL"


def test_claim3_fails_when_switching_does_not_fall():
    rates = [[12.0, 6.0, 6.5, 2.0]] * 3
    assert verdicts(synthetic_rows(GOOD_CONV, rates)) == ["PASS", "PASS", "FAIL"]
    c3 = ex.claim_switching(synthetic_rows(GOOD_CONV, rates))
    assert any("H=30 -> H=50" in d for d in c3.details)


def test_claims_need_two_histories_for_trends():
    one = synthetic_rows([[300.0], [200.0], [150.0]], [[12.0]] * 3, histories=(10,))
    assert verdicts(one) == ["PASS", "N/A", "N/A"]


def test_report_markdown_has_table_and_definitions():
    rows = synthetic_rows(GOOD_CONV, GOOD_RATES)
    text = ex.report_markdown(rows, ex.claims(rows), run_info={"wall_seconds": 12.5})
    assert "| # | claim (paper, section V) | verdict | key numbers |" in text
    assert text.count("**PASS**") == 3
    assert "wall time 12.5 s" in text
    assert "200-s trailing moving average" in text
    csv_text = ex.summary_csv(rows)
    assert csv_text.splitlines()[0] == ",".join(ex.SUMMARY_COLUMNS)
    assert len(csv_text.splitlines()) == 13


def test_summary_csv_round_trips_empty_cells(tmp_path):
    conv = [row[:] for row in GOOD_CONV]
    conv[1][3] = None
    rows = synthetic_rows(conv, GOOD_RATES)
    path = tmp_path / "summary.csv"
    path.write_text(ex.summary_csv(rows))
    back = ex.read_summary_csv(path)
    assert back == rows
    line = path.read_text().splitlines()[1 + 3 * 3 + 1]  # H=100, phase 1
    assert line.startswith("100,1,") and ",,,,0," in line
    assert all(isinstance(r["history"], int) for r in back)
    assert not any(isinstance(v, float) and math.isnan(v) for r in back for v in r.values())
    assert np.isfinite([r["switches_per_robot_hour"] for r in back]).all()

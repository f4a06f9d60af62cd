"""The three levels of model side by side.

:func:`compare` runs one scenario at all three levels - embodied (Taichi kernels,
:func:`lmms.runner.simulate`), stochastic well-mixed (SimPy, :func:`lmms.models.des.simulate_des`)
and macroscopic (mean-field master equation, :func:`lmms.models.ode.simulate_ode`) - after
calibrating the two well-mixed levels' observation model on a short embodied run
(:mod:`lmms.studies.calibrate`) unless the scenario already has a ``[model]`` table. It writes
``compare.json`` (per level: wall time, switches per robot-hour, steady state and convergence
time per phase; RMS differences of the mean red share between the levels) and
``compare.png``.

Definitions (all on the across-run mean of the robot shares; times in seconds):

- RMS difference between two levels: ``sqrt(mean((a_k(t) - b_k(t))^2))`` over the sample times
  the two share (all of them for one scenario: ``0, sample_interval, ..., duration``) and over
  *every task* k. With two tasks the green share's difference is minus the red one's, so this
  is the red share's RMS, which is what is computed then (the numbers of two-task scenarios
  are unchanged); with K > 2 no single task stands for the others.
- Steady state and convergence time per phase: :func:`lmms.metrics.phase_stats` (last quarter
  of the phase) and :func:`lmms.metrics.phase_convergence` (mean-series version: 200-s
  trailing average within +-0.05 of the steady state for good).
- Switches per robot-hour: :func:`lmms.metrics.switches_per_robot_hour` (whole run).

Schedules with swarm events (``fail``, ``add``, ``pucks``): every level applies them (the
embodied kernels to their robots and pucks, the DES to its robot processes, the ODE to its
state distribution), the red share is over the *alive* robots at every level (0 when none is
alive), and each level's phases (one per event) report their mean alive count
(``alive_mean``: integers at the embodied and DES levels, the expected count at the ODE's).
The calibration runs the initial swarm only (:mod:`lmms.studies.calibrate`), and the two
well-mixed levels rescale the calibrated model by density after each swarm event.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lmms import metrics
from lmms.io import atomic_write, finite, json_text, jsonable
from lmms.resources import check_fits
from lmms.result import Result
from lmms.runner import choose_driver
from lmms.scenario import EVENT_ACTIONS, Scenario, dumps_toml, loads_toml, validate
from lmms.studies import calibrate as cal_
from lmms.studies.common import check_well_mixed, mean_red_share, notify

#: The three levels, in the order they are run and reported.
LEVELS: tuple[str, ...] = ("embodied", "des", "ode")
#: Pairs whose RMS difference ``compare.json`` reports (key "a-b").
RMS_PAIRS: tuple[tuple[str, str], ...] = (("embodied", "ode"), ("des", "ode"),
                                          ("embodied", "des"))


@dataclass
class CompareReport:
    """What :func:`compare` returns: the (calibrated) scenario, one Result per level, the
    content of ``compare.json`` and the files written."""

    out: Path
    scenario: Scenario
    results: dict[str, Result]
    data: dict[str, Any]
    files: list[Path] = field(default_factory=list)


def rms_difference(a: Result, b: Result) -> float:
    """RMS difference of the across-run mean robot shares of two Results, over the sample
    times they share (seconds, matched to 1e-6 s) and every task (module docstring; the red
    share alone for two tasks, the same value). NaN when they share none."""
    ta = np.round(np.asarray(a.times, dtype=np.float64), 6)
    tb = np.round(np.asarray(b.times, dtype=np.float64), 6)
    _, ia, ib = np.intersect1d(ta, tb, assume_unique=True, return_indices=True)
    if ia.size == 0:
        return float("nan")
    if a.scenario.n_tasks == 2:
        d = mean_red_share(a)[ia] - mean_red_share(b)[ib]
        return float(np.sqrt(np.mean(d * d)))
    ra = np.asarray(a.robot_fraction, dtype=np.float64).mean(axis=0)[ia]
    rb = np.asarray(b.robot_fraction, dtype=np.float64).mean(axis=0)[ib]
    d = ra - rb
    return float(np.sqrt(np.mean(d * d)))


def level_summary(res: Result) -> dict[str, Any]:
    """One level's entry of ``compare.json``."""
    red = res.scenario.tasks.names[0]
    stats = metrics.phase_stats(res)
    conv = metrics.phase_convergence(res)
    out = {
        "wall_seconds": float(res.meta.get("wall_seconds", float("nan"))),
        "runs": int(res.runs),
        "switches_per_robot_hour": finite(metrics.switches_per_robot_hour(res)),
        "steady_state": [finite(s["robot_fraction_mean"][red]) for s in stats],
        "steady_state_std": [finite(s["robot_fraction_std"][red]) for s in stats],
        "steady_state_tasks": [{k: finite(v) for k, v in s["robot_fraction_mean"].items()}
                               for s in stats],
        "convergence_time": [c["convergence_time"] for c in conv],
        "alive_mean": [finite(s.get("alive_mean")) for s in stats],
        "objects_per_observation": metrics.objects_per_observation(res),
    }
    if "observation_model" in res.meta:
        out["observation_model"] = res.meta["observation_model"]
    if "method" in res.meta:
        out["method"] = res.meta["method"]
    return out


def _prepare(sc: Scenario, runs: int | None, seed: int | None,
             threads: int | None) -> Scenario:
    """A validated copy of ``sc`` with ``runs``, ``seed`` and ``threads`` set where given, that
    the well-mixed models can run and whose embodied world fits here
    (:func:`lmms.resources.check_fits`)."""
    sc = sc.with_run(runs, seed, threads)
    validate(sc)
    check_well_mixed(sc, will_calibrate=sc.model.is_empty())
    check_fits(sc, driver=choose_driver(sc, sc.run.runs))  # the embodied run
    return sc


def _calibrated(sc: Scenario, calibration_runs: int | None,
                calibration_duration: float | None, progress: bool | None,
                say: Callable[[str], None] | None) -> tuple[Scenario, dict[str, Any]]:
    """``sc`` with its observation model calibrated unless it has a ``[model]`` table (seed
    ``run.seed + 1``), and ``compare.json``'s "calibration" entry."""
    c_runs = cal_.DEFAULT_RUNS if calibration_runs is None else calibration_runs
    c_dur = cal_.DEFAULT_DURATION if calibration_duration is None else calibration_duration
    c_seed = (sc.run.seed + 1) % 2**32
    if not sc.model.is_empty():
        return sc, {"calibrated": False, "model": {
            k: getattr(sc.model, k) for k in ("interval_mean", "interval_cv", "pucks_mean",
                                              "robots_mean", "pucks_other_rate",
                                              "pucks_own_extra", "robots_own_bias",
                                              "pucks_repeat", "robots_repeat",
                                              "pucks_repeat_decay", "robots_repeat_decay")}}
    cal_.calibration_scenario(sc, c_runs, c_dur, c_seed)  # check before simulating
    notify(say, f"calibrating: {c_runs} embodied runs x {c_dur:g} s ...")
    cal = cal_.run_calibration(sc, c_runs, c_dur, c_seed, progress=progress)
    m = cal.model
    notify(say, f"calibrated in {cal.wall_seconds:.1f} s: one observation every "
           f"{m.interval_mean:.2f} s, {m.pucks_mean:.2f} pucks and {m.robots_mean:.2f} "
           "robots seen per observation")
    return cal.scenario, {"calibrated": True, **cal.as_dict()}


def _run_levels(sc: Scenario, progress: bool | None,
                say: Callable[[str], None] | None, out: Path | None = None,
                checkpoint_every: float | None = None, resume: bool = False
                ) -> dict[str, Result]:
    """One Result per level of :data:`LEVELS`, in that order. With ``checkpoint_every``, the
    embodied runs checkpoint into ``out/.checkpoint/embodied/`` and are saved to
    ``out/embodied/`` as soon as they finish; ``resume`` reads them back from there."""
    from lmms import checkpoint as ckp
    from lmms.models.des import simulate_des
    from lmms.models.ode import simulate_ode
    from lmms.runner import simulate

    n, dur = sc.run.runs, sc.run.duration
    results: dict[str, Result] = {}
    done = None if out is None else out / "embodied"
    if resume and done is not None and (done / "summary.json").is_file():
        notify(say, f"embodied: read back from {done}")
        results["embodied"] = Result.load(done)
    else:
        notify(say, f"embodied: {n} runs x {dur:g} s ...")
        ck = None if checkpoint_every is None or out is None else ckp.Checkpointing(
            out / ckp.CHECKPOINT_DIR / "embodied", checkpoint_every,
            extra={"command": "compare"})
        results["embodied"] = simulate(sc, progress=progress, checkpoint=ck)
        if ck is not None:
            results["embodied"].save(done)
            ckp.remove(ck.directory)
    notify(say, f"embodied: {results['embodied'].meta['wall_seconds']:.1f} s; DES: {n} runs ...")
    results["des"] = simulate_des(sc)
    notify(say, f"DES: {results['des'].meta['wall_seconds']:.1f} s; ODE ...")
    results["ode"] = simulate_ode(sc)
    notify(say, f"ODE: {results['ode'].meta['wall_seconds']:.2f} s")
    return results


def _compare_data(sc: Scenario, calibration: dict[str, Any],
                  results: dict[str, Result]) -> dict[str, Any]:
    """The content of ``compare.json`` (its "wall_seconds" still ``None``)."""
    levels = {name: level_summary(res) for name, res in results.items()}
    rms = {f"{a}-{b}": finite(rms_difference(results[a], results[b])) for a, b in RMS_PAIRS}
    rates = [levels[k]["switches_per_robot_hour"] for k in LEVELS]
    ratio = (max(rates) / min(rates) if all(r is not None and r > 0 for r in rates)
             else None)
    return {
        "scenario": {
            "robots": sc.robots.count, "pucks": sc.pucks.count, "arena_area": sc.arena.area,
            "puck_history": sc.controller.puck_history,
            "robot_history": sc.controller.robot_history,
            "duration": sc.run.duration, "runs": sc.run.runs, "seed": sc.run.seed,
            "phases": [{"start": s, "end": e, "target_red": tg[0],
                        "target": dict(zip(sc.tasks.names, tg, strict=True))}
                       for s, e, tg in metrics.phases(sc)],
            "events": [{"time": ev.time, "action": EVENT_ACTIONS[type(ev)]}
                       for ev in sc.schedule.events],
        },
        "calibration": calibration,
        "levels": levels,
        "rms": rms,
        "switch_rate_max_over_min": ratio,
        "errors": prediction_errors(levels, rms),
        "wall_seconds": None,
    }


def prediction_errors(levels: dict[str, dict[str, Any]],
                      rms: dict[str, float | None]) -> dict[str, dict[str, Any]]:
    """The errors a level pair "a-b" of :data:`RMS_PAIRS` is judged by (``compare.json``
    "errors"): ``rms`` of the mean red share; ``steady_state_diff`` per phase, a - b (share of
    robots) and its largest magnitude ``steady_state_max_abs``; ``switch_rate_ratio`` a / b of
    the switches per robot-hour; ``convergence_time_diff`` per phase, a - b in seconds
    (``None`` where either never converges)."""
    out: dict[str, dict[str, Any]] = {}
    for a, b in RMS_PAIRS:
        la, lb = levels[a], levels[b]
        ss = [None if x is None or y is None else x - y
              for x, y in zip(la["steady_state"], lb["steady_state"], strict=True)]
        ra, rb = la["switches_per_robot_hour"], lb["switches_per_robot_hour"]
        ct = [None if x is None or y is None else x - y
              for x, y in zip(la["convergence_time"], lb["convergence_time"], strict=True)]
        known = [abs(d) for d in ss if d is not None]
        out[f"{a}-{b}"] = {
            "rms": rms.get(f"{a}-{b}"),
            "steady_state_diff": ss,
            "steady_state_max_abs": max(known) if known else None,
            "switch_rate_ratio": ra / rb if ra is not None and rb else None,
            "convergence_time_diff": ct,
        }
    return out


def compare(sc: Scenario, *, runs: int | None = None, seed: int | None = None,
            out: str | os.PathLike[str] = "lmms-results/compare",
            calibration_runs: int | None = None, calibration_duration: float | None = None,
            threads: int | None = None, progress: bool | None = None,
            say: Callable[[str], None] | None = None,
            checkpoint_every: float | None = None, resume: bool = False) -> CompareReport:
    """Run ``sc`` at the three levels and write ``compare.json`` and ``compare.png`` to ``out``.

    ``runs`` and ``seed`` (default: the scenario's) apply to the embodied and DES levels (the
    ODE is one deterministic "run"). Unless ``sc`` has a ``[model]`` table, the observation
    model is first calibrated (:func:`lmms.studies.calibrate.run_calibration`,
    ``calibration_runs`` x ``calibration_duration`` s, defaults 4 x 2000 s) with seed
    ``seed + 1`` so that the calibration runs are not the comparison's first runs. Also
    written: ``scenario.toml`` (the scenario compared, with its ``[model]`` table) and one
    result directory per level (``embodied/``, ``des/``, ``ode/``). ``say``: a callable for
    progress messages.
    Bad input raises :class:`ScenarioError` before any simulation.

    ``checkpoint_every`` (simulated seconds; None: off): the study's arguments and, once
    done, the calibrated scenario go to ``out/.checkpoint/``, and the embodied runs
    checkpoint there (see :func:`_run_levels`). ``resume``: continue such a comparison: a
    finished calibration and finished embodied runs are read back, not run again.
    """
    from lmms import checkpoint as ckp

    t0 = time.perf_counter()
    sc = _prepare(sc, runs, seed, threads)
    out = Path(out)
    ck_root = out / ckp.CHECKPOINT_DIR
    calibrated = ck_root / "calibrated.json"
    if resume and calibrated.is_file():
        saved = ckp.read_json(calibrated)
        sc, calibration = loads_toml(saved["scenario"], str(calibrated)), saved["calibration"]
    else:
        if checkpoint_every is not None:
            ckp.write_study(ck_root, {"command": "compare", "scenario": dumps_toml(sc),
                                      "calibration_runs": calibration_runs,
                                      "calibration_duration": calibration_duration,
                                      "checkpoint_every": float(checkpoint_every)})
        sc, calibration = _calibrated(sc, calibration_runs, calibration_duration, progress,
                                      say)
        if checkpoint_every is not None:
            atomic_write(calibrated, json_text(jsonable({
                "format": ckp.FORMAT, "scenario": dumps_toml(sc),
                "calibration": calibration})))
    results = _run_levels(sc, progress, say, out, checkpoint_every, resume)
    data = _compare_data(sc, calibration, results)
    rms = data["rms"]
    out.mkdir(parents=True, exist_ok=True)
    files = [atomic_write(out / "scenario.toml", dumps_toml(sc))]
    for name, res in results.items():
        files.append(res.save(out / name))
    files.append(plot_compare(results, out / "compare.png", rms))
    data["wall_seconds"] = time.perf_counter() - t0
    files.append(atomic_write(out / "compare.json", json_text(jsonable(data))))
    ckp.remove(ck_root)
    return CompareReport(out=out, scenario=sc, results=results, data=data, files=files)


_COLOURS = {"embodied": "tab:blue", "des": "tab:orange", "ode": "tab:green"}
_LABELS = {"embodied": "embodied", "des": "stochastic (DES)", "ode": "macroscopic (ODE)"}


def plot_compare(results: dict[str, Result], path: str | os.PathLike[str],
                 rms: dict[str, float | None] | None = None) -> Path:
    """``compare.png``: top, the red puck share and each level's mean red robot share with a
    +-1 std band across runs (where a level has several runs) - with K > 2 tasks, every
    task's target share (dashed, in its colour, ``tasks.colours``) and each level's mean share
    of every task (solid embodied, dashed DES, dotted ODE); bottom, each level's mean
    switches per ``switch_window``."""
    from lmms.plots import new_figure, save_png

    fig = new_figure(9.0, 7.0)
    ax, ax2 = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    first = next(iter(results.values()))
    red = first.scenario.tasks.names[0]
    t = np.asarray(first.times, dtype=np.float64)
    many = first.scenario.n_tasks > 2
    if many:
        _plot_tasks(ax, results)
    else:
        ax.plot(t, np.asarray(first.puck_fraction)[:, :, 0].mean(axis=0), color="tab:red",
                linestyle="--", linewidth=1.5, label=f"{red} pucks")
    for name, res in results.items():
        tt = np.asarray(res.times, dtype=np.float64)
        rf = np.asarray(res.robot_fraction, dtype=np.float64)[:, :, 0]
        mean, std = metrics.mean_std(rf)
        c = _COLOURS.get(name)
        lab = f"{_LABELS.get(name, name)}"
        if many:
            pass
        elif res.runs > 1:
            ax.fill_between(tt, mean - std, mean + std, color=c, alpha=0.15, linewidth=0)
            lab += f" (mean ± 1 std, {res.runs} runs)"
            ax.plot(tt, mean, color=c, linewidth=1.0, label=lab)
        else:
            ax.plot(tt, mean, color=c, linewidth=1.0, label=lab)
        w = float(res.scenario.run.switch_window)
        x = np.asarray(res.window_starts, dtype=np.float64) + w
        sw, _ = metrics.mean_std(np.asarray(res.switches, dtype=np.float64))
        ax2.plot(x, sw, color=c, linewidth=0.7, alpha=0.8, label=_LABELS.get(name, name))
    sc = first.scenario
    title = (f"{sc.robots.count} robots, H = {sc.controller.puck_history}")
    if rms:
        title += "; RMS " + ", ".join(f"{k} {v:.3f}" for k, v in rms.items() if v is not None)
    ax.set_title(title, fontsize="medium")
    ax.set_ylim(0.0, 1.0)
    ax.set_ylabel("Fraction of robots per task" if many else f"Fraction {red}")
    ax.grid(True, alpha=0.3)
    if not many:
        ax.legend(loc="upper left", fontsize="small")
    ax2.set_ylabel(f"State changes per {sc.run.switch_window:g} s")
    ax2.set_xlabel("Simulation Time (seconds)")
    ax2.set_ylim(bottom=0.0)
    ax2.grid(True, alpha=0.3)
    fig.tight_layout()
    return save_png(fig, path)


_STYLES = {"embodied": "-", "des": "--", "ode": ":"}


def _plot_tasks(ax, results: dict[str, Result]) -> None:
    """K > 2: the target division of every task (wide, pale: :func:`lmms.rule.
    target_division` of the puck shares) and each level's mean share of every task, one
    colour per task (``tasks.colours``) and one line style per level; the legend names the
    colours and the styles once each."""
    from matplotlib.lines import Line2D

    from lmms.rule import target_division

    first = next(iter(results.values()))
    sc = first.scenario
    colours = sc.tasks.task_colours()
    t = np.asarray(first.times, dtype=np.float64)
    pf = np.asarray(first.puck_fraction, dtype=np.float64).mean(axis=0)
    target = np.array([target_division(row, sc.tasks.task_weights()) for row in pf])
    handles = []
    for k, name in enumerate(sc.tasks.names):
        ax.plot(t, target[:, k], color=colours[k], linewidth=4.0, alpha=0.25)
        for lvl, res in results.items():
            rf = np.asarray(res.robot_fraction, dtype=np.float64)[:, :, k].mean(axis=0)
            ax.plot(np.asarray(res.times, dtype=np.float64), rf, color=colours[k],
                    linestyle=_STYLES.get(lvl, "-"), linewidth=1.0)
        handles.append(Line2D([], [], color=colours[k], linewidth=4.0, alpha=0.5,
                              label=f"{name} (wide: target)"))
    for lvl in results:
        handles.append(Line2D([], [], color="0.2", linestyle=_STYLES.get(lvl, "-"),
                              label=f"{_LABELS.get(lvl, lvl)}, mean over runs"))
    ax.legend(handles=handles, loc="upper left", fontsize="small", ncol=2)

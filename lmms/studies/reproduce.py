"""The paper's study, end to end: simulate, measure, judge the claims, write the files.

:func:`reproduce` runs Jones & Mataric's (IROS 2003) history-length study — by default 4
history lengths (10, 30, 50, 100; puck history = robot history) x 30 runs x 30 000 s, 20
robots, 50 pucks, red pucks 30 % -> 80 % (at 10 000 s) -> 50 % (at 20 000 s) — as ONE batched
simulation (:func:`lmms.runner.simulate_batch`; every history length and run is an
environment of one Taichi world), then writes into its output directory:

- ``H<h>/``: one result directory per history length (the ``lmms run`` format,
  :meth:`lmms.result.Result.save`);
- ``fig1.png`` and ``fig2.png``: the paper's Fig. 1 and Fig. 2 (:mod:`lmms.plots`);
- ``summary.csv``: one row per (history, phase), columns :data:`SUMMARY_COLUMNS`
  (:func:`summary_rows`);
- ``report.md``: the paper's three claims of section V, each with the numbers for or against
  it and a verdict (:func:`claims`, :func:`report_markdown`), the run's wall time and speed,
  and the definitions used.

Verdicts are computed, never tuned for: a claim that the simulation does not support is
reported as FAIL with its numbers.

On a Dask cluster (``executor="dask"``) the history lengths are pieces (:func:`dask_pieces`)
run by :func:`lmms.studies.sweep.run_pieces`; the outputs are those of the local run but for
the timings.

Shortened studies: a ``duration`` below the paper's 30 000 s keeps three phases, the two
proportion changes moved to about ``duration / 3`` and ``2 * duration / 3``
(:func:`lmms.studies.common.study_events`). Times are in seconds throughout; fractions are
shares of alive robots or pucks.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lmms import metrics, tables
from lmms.io import atomic_write, finite
from lmms.resources import check_fits
from lmms.result import Result
from lmms.scenario import Scenario, ScenarioError
from lmms.studies.common import (
    MAX_BATCH_BYTES,  # noqa: F401 - part of this module's API since before it moved
    PAPER_DURATION,
    PAPER_HISTORIES,
    PAPER_RUNS,
    batch_bytes,
    find_result_dirs,
    history_dir_name,
    memory_limit,
    notify,
    parse_int_list,
    phase_switch_rates,
    study_scenario,
)
from lmms.studies.sweep import Piece, check_executor, halve, run_batch, run_pieces

#: Columns of ``summary.csv``, in order.
SUMMARY_COLUMNS: tuple[str, ...] = (
    "history",
    "phase",
    "start",
    "end",
    "target_red",
    "robot_red_mean",
    "robot_red_std",
    "abs_error",
    "convergence_time",
    "convergence_time_mean",
    "convergence_time_std",
    "converged_runs",
    "switches_per_robot_hour",
)
_INT_COLUMNS = {"history", "phase", "converged_runs"}

#: Why ``checkpoint_every`` and ``executor="dask"`` do not combine (one line).
CHECKPOINTS_ARE_LOCAL = ("--checkpoint-every is for --executor local: Dask workers take no "
                         "in-simulation checkpoints; with --executor dask a study resumes "
                         "from its finished pieces (--resume DIR), so drop it")

#: Where the documentation defines the measures (report.md points there).
README_DEFINITIONS = "the documentation: docs/tutorials/reproduce.md, section \"Definitions\""


# --------------------------------------------------------------------------------------------
# The study's scenario
# --------------------------------------------------------------------------------------------


def parse_histories(text: str) -> list[int]:
    """History lengths from a comma-separated list such as ``"10,30,50,100"``, sorted
    ascending (the claims compare neighbouring lengths); see :func:`parse_int_list`."""
    return parse_int_list(text, "--histories", "10,30,50,100", "history lengths",
                          "history length must be >= 1 (controller.puck_history and "
                          "controller.robot_history)")


def plan_batches(sc: Scenario, histories: Sequence[int],
                 limit: int | None = None) -> list[list[int]]:
    """Split ``histories`` into groups that each fit in ``limit`` bytes (default: the smaller
    of :data:`MAX_BATCH_BYTES` and half the physical memory) as one batched world.

    Normally (the paper's study included) this is one group: everything runs in one batch.
    A history length whose runs alone exceed the limit still gets a group of its own.
    """
    limit = memory_limit() if limit is None else int(limit)
    groups: list[list[int]] = []
    cur: list[int] = []
    for h in histories:
        if cur and batch_bytes(sc, cur + [h]) > limit:
            groups.append(cur)
            cur = []
        cur.append(h)
    if cur:
        groups.append(cur)
    return groups


# --------------------------------------------------------------------------------------------
# Measures
# --------------------------------------------------------------------------------------------


def summary_rows(results: Sequence[Result]) -> list[dict[str, Any]]:
    """One row per (history length, phase) of each Result, keys :data:`SUMMARY_COLUMNS`.

    - ``history``: the Result's ``controller.puck_history``; ``phase``: 0, 1, ...;
      ``start``, ``end``: the phase's bounds (s); ``target_red``: red puck share.
    - ``robot_red_mean``, ``robot_red_std``: red robot share over the phase's last quarter,
      mean and std across runs (:func:`lmms.metrics.phase_stats`); ``abs_error`` =
      ``|robot_red_mean - target_red|``.
    - ``convergence_time``: of the across-run mean series (200-s trailing average within
      +-0.05 of the steady state for good; s), ``None`` where it never converged;
      ``convergence_time_mean``, ``convergence_time_std``, ``converged_runs``: the per-run
      version (500 s, +-0.1) over the runs that converged, ``None`` where none did
      (:func:`lmms.metrics.phase_convergence`).
    - ``switches_per_robot_hour``: :func:`phase_switch_rates`.
    """
    rows: list[dict[str, Any]] = []
    for res in results:
        red = res.scenario.tasks.names[0]
        stats = metrics.phase_stats(res)
        conv = metrics.phase_convergence(res)
        rates = phase_switch_rates(res)
        for i, (st, cv, rate) in enumerate(zip(stats, conv, rates, strict=True)):
            mean = st["robot_fraction_mean"][red]
            target = st["target"][red]
            rows.append({
                "history": int(res.scenario.controller.puck_history),
                "phase": i,
                "start": float(st["start"]),
                "end": float(st["end"]),
                "target_red": float(target),
                "robot_red_mean": finite(mean),
                "robot_red_std": finite(st["robot_fraction_std"][red]),
                "abs_error": finite(abs(mean - target)),
                "convergence_time": cv["convergence_time"],
                "convergence_time_mean": cv["convergence_time_mean"],
                "convergence_time_std": cv["convergence_time_std"],
                "converged_runs": int(cv["converged_runs"]),
                "switches_per_robot_hour": rate,
            })
    return rows


def summary_csv(rows: Sequence[dict[str, Any]]) -> str:
    """``summary.csv`` text: header :data:`SUMMARY_COLUMNS`; floats as their shortest exact
    repr (so that reading gives back the same numbers), integers as integers, ``None`` empty."""
    return tables.format_rows(rows, SUMMARY_COLUMNS, _INT_COLUMNS)


def read_summary_csv(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Rows of a ``summary.csv`` written by :func:`summary_csv`, typed like
    :func:`summary_rows` (ints, floats, ``None`` for empty). Raises ``ValueError`` naming the
    file if the header is not :data:`SUMMARY_COLUMNS`."""
    return tables.parse_rows(path, lambda header: SUMMARY_COLUMNS, _INT_COLUMNS)


# --------------------------------------------------------------------------------------------
# Claims
# --------------------------------------------------------------------------------------------


@dataclass
class Claim:
    """One of the paper's claims, judged on summary rows.

    ``verdict`` is "PASS", "FAIL" or "N/A" (not testable, e.g. one history length only);
    ``numbers`` is a one-line digest for a table; ``details`` the supporting lines.
    """

    number: int
    statement: str
    criterion: str
    verdict: str
    numbers: str
    details: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool | None:
        """True for PASS, False for FAIL, None for N/A."""
        return {"PASS": True, "FAIL": False}.get(self.verdict)


def _fmt_s(x: float | None, phase_len: float | None = None) -> str:
    if x is None or (isinstance(x, float) and math.isinf(x)):
        return f"never (> {phase_len:g} s)" if phase_len is not None else "never"
    return f"{x:.0f} s"


def _by_phase(rows: Sequence[dict[str, Any]]) -> dict[int, list[dict[str, Any]]]:
    out: dict[int, list[dict[str, Any]]] = {}
    for r in rows:
        out.setdefault(int(r["phase"]), []).append(r)
    for v in out.values():
        v.sort(key=lambda r: int(r["history"]))
    return dict(sorted(out.items()))


def _phase_label(r: dict[str, Any]) -> str:
    return (f"phase {int(r['phase'])} ({r['start']:g}-{r['end']:g} s, "
            f"red pucks {100 * r['target_red']:g} %)")


def whole_run_switch_rates(rows: Sequence[dict[str, Any]]) -> dict[int, float | None]:
    """Switches per robot-hour over the whole run per history length: the phases' rates
    weighted by phase length (equal to :func:`lmms.metrics.switches_per_robot_hour` when the
    alive count is constant and switch windows tile the phases). ``None`` if a phase has none.
    """
    acc: dict[int, list[tuple[float | None, float]]] = {}
    for r in rows:
        acc.setdefault(int(r["history"]), []).append(
            (r["switches_per_robot_hour"], float(r["end"]) - float(r["start"])))
    out: dict[int, float | None] = {}
    for h, parts in sorted(acc.items()):
        if any(v is None for v, _ in parts):
            out[h] = None
        else:
            total = sum(length for _, length in parts)
            out[h] = sum(v * length for v, length in parts) / total if total > 0 else None
    return out


def claim_stable(rows: Sequence[dict[str, Any]]) -> Claim:
    """Claim 1: a stable division of labour is reached in every phase for every history
    length. PASS iff every (history, phase) mean series converges; the distance of each steady
    state from the target (``abs_error``) is reported alongside."""
    statement = ("The transition function achieves a stable division of labor in all cases "
                 "(every history length, every phase).")
    criterion = ("every (history, phase) across-run mean series converges (convergence_time "
                 "not empty); the steady state's distance from the target is reported")
    rows = sorted(rows, key=lambda r: (int(r["history"]), int(r["phase"])))
    if not rows:
        return Claim(1, statement, criterion, "N/A", "no rows")
    never = [r for r in rows if r["convergence_time"] is None]
    errs = [(r["abs_error"], r) for r in rows if r["abs_error"] is not None]
    worst = max(errs, key=lambda x: x[0]) if errs else None
    mean_err = float(np.mean([e for e, _ in errs])) if errs else float("nan")
    verdict = "FAIL" if never else "PASS"
    numbers = f"{len(rows) - len(never)}/{len(rows)} mean series converged"
    if worst is not None:
        numbers += (f"; steady state off target by {mean_err:.3f} on average, at most "
                    f"{worst[0]:.3f} (H={worst[1]['history']}, phase {worst[1]['phase']})")
    details = []
    for r in rows:
        details.append(
            f"H={r['history']}, {_phase_label(r)}: steady {_num(r['robot_red_mean'])} "
            f"+- {_num(r['robot_red_std'])} (std across runs) vs target "
            f"{r['target_red']:g}, |error| {_num(r['abs_error'])}; mean series converged "
            f"after {_fmt_s(r['convergence_time'], r['end'] - r['start'])}; "
            f"{r['converged_runs']} runs converged on their own")
    if never:
        details.append("not converged: " + ", ".join(
            f"H={r['history']} phase {r['phase']}" for r in never))
    return Claim(1, statement, criterion, verdict, numbers, details)


def claim_slower(rows: Sequence[dict[str, Any]]) -> Claim:
    """Claim 2: convergence after a change slows as the history grows. PASS iff, in every
    phase that starts at a change (phase >= 1), the mean series' convergence time (empty =
    longer than the phase) does not fall as H grows and is longer at the largest H than at the
    smallest."""
    statement = ("The rate of convergence slows at larger history lengths (after each change "
                 "in the puck proportions).")
    criterion = ("in each phase after a change, convergence_time (empty counts as longer than "
                 "the phase) does not fall as H grows, and is longer at the largest H than at "
                 "the smallest")
    phases = {p: rs for p, rs in _by_phase(rows).items() if p >= 1}
    hs = sorted({int(r["history"]) for r in rows})
    if len(hs) < 2 or not phases:
        why = "needs two or more history lengths" if len(hs) < 2 else "no phase after a change"
        return Claim(2, statement, criterion, "N/A", why, [why])
    ok_all = True
    digest, details = [], []
    for p, rs in phases.items():
        ts = [math.inf if r["convergence_time"] is None else float(r["convergence_time"])
              for r in rs]
        mono = all(a <= b for a, b in zip(ts, ts[1:], strict=False))
        longer = ts[-1] > ts[0]
        ok = mono and longer
        ok_all &= ok
        plen = rs[0]["end"] - rs[0]["start"]
        seq = ", ".join(f"H={r['history']}: {_fmt_s(r['convergence_time'], plen)}" for r in rs)
        why = []
        if not mono:
            drops = [f"H={rs[i]['history']} -> H={rs[i + 1]['history']}"
                     for i in range(len(ts) - 1) if ts[i + 1] < ts[i]]
            why.append("falls at " + ", ".join(drops))
        if not longer:
            why.append(f"H={rs[-1]['history']} is not slower than H={rs[0]['history']}")
        details.append(f"{_phase_label(rs[0])}: {seq} -> {'ok' if ok else '; '.join(why)}")
        digest.append(f"phase {p}: " + " / ".join(_fmt_s(r["convergence_time"]) for r in rs))
    numbers = f"convergence time at H={'/'.join(map(str, hs))}: " + "; ".join(digest)
    return Claim(2, statement, criterion, "PASS" if ok_all else "FAIL", numbers, details)


def claim_switching(rows: Sequence[dict[str, Any]]) -> Claim:
    """Claim 3: shorter histories switch more often. PASS iff the whole-run switches per
    robot-hour (:func:`whole_run_switch_rates`) fall strictly as H grows. The per-phase rates
    are reported too, for information."""
    statement = ("The shorter the puck and robot history lengths, the more foraging state "
                 "changes occur.")
    criterion = ("switches per robot-hour over the whole run fall (strictly) as H grows; "
                 "per-phase rates for information")
    rates = whole_run_switch_rates(rows)
    hs = sorted(rates)
    if len(hs) < 2:
        why = "needs two or more history lengths"
        return Claim(3, statement, criterion, "N/A", why, [why])
    vals = [rates[h] for h in hs]
    if any(v is None for v in vals):
        why = "a phase has no whole switch window"
        return Claim(3, statement, criterion, "N/A", why, [why])
    ok = all(a > b for a, b in zip(vals, vals[1:], strict=False))
    numbers = "switches per robot-hour at H=" + "/".join(map(str, hs)) + ": " + " / ".join(
        f"{v:.2f}" for v in vals)
    details = ["whole run: " + ", ".join(f"H={h}: {rates[h]:.3f}" for h in hs)]
    if not ok:
        rises = [f"H={hs[i]} -> H={hs[i + 1]}" for i in range(len(hs) - 1)
                 if not vals[i] > vals[i + 1]]
        details.append("does not fall at " + ", ".join(rises))
    for _p, rs in _by_phase(rows).items():
        pv = [r["switches_per_robot_hour"] for r in rs]
        falls = all(a is not None and b is not None and a > b
                    for a, b in zip(pv, pv[1:], strict=False))
        details.append(f"{_phase_label(rs[0])}: " + ", ".join(
            f"H={r['history']}: {_num(r['switches_per_robot_hour'], 3)}" for r in rs)
            + (" (falls)" if falls else " (does not fall throughout)"))
    return Claim(3, statement, criterion, "PASS" if ok else "FAIL", numbers, details)


def claims(rows: Sequence[dict[str, Any]]) -> list[Claim]:
    """The paper's three claims of section V judged on ``rows`` (:func:`summary_rows` or
    :func:`read_summary_csv`): :func:`claim_stable`, :func:`claim_slower`,
    :func:`claim_switching`."""
    return [claim_stable(rows), claim_slower(rows), claim_switching(rows)]


def _num(x: float | None, digits: int = 3) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


# --------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------


DEFINITIONS_MD = """\
- **Phases**: the run is cut at each puck-proportion change; phase 0 starts at 0 s, phase 1 at
  the first change, phase 2 at the second.
- **Steady state** (`robot_red_mean`, `robot_red_std`): each run's fraction of robots foraging
  red averaged over the phase's last quarter; mean and std (ddof = 1) across runs.
  `abs_error` = |`robot_red_mean` - `target_red`|.
- **Converged / convergence time** (`convergence_time`, of the across-run mean series): the
  200-s trailing moving average of the across-run mean red robot fraction (samples inside the
  phase only) enters the band `robot_red_mean` +- 0.05 and stays in it until the end of the
  phase; the convergence time is the time of that last entry minus the phase's start. Empty:
  the series never converged (outside the band at the end of the phase). Note that the band
  is centred on the phase's own steady state, not on the target: accuracy is `abs_error`.
- **Per-run convergence** (`convergence_time_mean`, `convergence_time_std`,
  `converged_runs`): the same test on each run's own series with a 500-s window and a +-0.1
  band around the same steady state; mean and std over the runs that converged (empty where
  none did), and their count.
- **Switches per robot-hour** (`switches_per_robot_hour`): foraging-state changes in the 50-s
  windows inside the phase, per alive robot and hour, mean over runs. Claim 3 uses the
  whole-run rate (the phases' rates weighted by phase length).
"""


def claims_table(cl: Sequence[Claim]) -> str:
    """The claims as a Markdown table: number, claim, verdict, key numbers."""
    lines = ["| # | claim (paper, section V) | verdict | key numbers |",
             "|---|---|---|---|"]
    for c in cl:
        lines.append(f"| {c.number} | {c.statement} | **{c.verdict}** | {c.numbers} |")
    return "\n".join(lines) + "\n"


def report_markdown(rows: Sequence[dict[str, Any]], cl: Sequence[Claim], *,
                    scenario: Scenario | None = None, histories: Sequence[int] = (),
                    run_info: dict[str, Any] | None = None) -> str:
    """``report.md`` text: the study's parameters, the claims table and each claim's
    evidence, the per-(history, phase) table, the run's wall time and speed, and the
    definitions. ``run_info`` keys (all optional): ``wall_seconds`` (whole reproduce),
    ``simulation_seconds``, ``step_seconds``, ``env_ticks_per_second``,
    ``robot_ticks_per_second``, ``environments``, ``threads``, ``batches``, ``processes``;
    with ``executor`` = "dask": ``dask_pieces`` and ``cluster`` (``workers``, ``threads``,
    ``address``)."""
    info = dict(run_info or {})
    out = ["# Reproduction of Jones & Mataric (IROS 2003), section V", ""]
    if scenario is not None:
        sc = scenario
        ev = ", ".join(f"{100 * e.puck_fractions[0]:g} % at {e.time:g} s"
                       for e in sc.schedule.events)
        out += [
            f"- History lengths (puck = robot): {', '.join(map(str, histories))}",
            f"- Runs per history length: {sc.run.runs}; duration {sc.run.duration:g} s; "
            f"seed {sc.run.seed}",
            f"- {sc.robots.count} robots, {sc.pucks.count} pucks, arena {sc.arena.area:g} m^2",
            f"- Red pucks: {100 * sc.tasks.initial_puck_fractions[0]:g} % at 0 s, {ev}",
        ]
        if sc.run.duration != PAPER_DURATION:
            out.append(f"- Not the paper's 30 000-s schedule: the changes are at "
                       f"{', '.join(f'{e.time:g} s' for e in sc.schedule.events)} "
                       f"(shortened studies scale them to duration/3 and 2*duration/3)")
    if info:
        parts = []
        if "wall_seconds" in info:
            parts.append(f"wall time {info['wall_seconds']:.1f} s in all")
        if "simulation_seconds" in info:
            s = f"simulation {info['simulation_seconds']:.1f} s"
            if "step_seconds" in info:
                s += f" (of which stepping {info['step_seconds']:.1f} s; the rest is compile "
                s += "and set-up)"
            parts.append(s)
        if "env_ticks_per_second" in info:
            parts.append(f"{info['env_ticks_per_second']:,.0f} env-ticks/s")
        if "robot_ticks_per_second" in info:
            parts.append(f"{info['robot_ticks_per_second']:,.0f} robot-ticks/s")
        if "environments" in info:
            parts.append(f"{info['environments']} environments in "
                         f"{info.get('batches', 1)} batch(es)")
        if info.get("executor") == "dask":
            where = info.get("cluster") or {}
            parts.append(f"{info.get('dask_pieces', 0)} Dask piece(s) on "
                         f"{where.get('workers', 0)} worker(s), {where.get('threads', 0)} "
                         f"thread(s) in all, at {where.get('address', '-')}")
        elif info.get("processes", 1) > 1:
            parts.append(f"{info['processes']} single-threaded worker processes")
        elif "threads" in info:
            parts.append(f"{info['threads']} CPU threads")
        out.append("- Run: " + "; ".join(parts))
    out += ["", "## Claims", "", claims_table(cl)]
    for c in cl:
        out += [f"### Claim {c.number}: {c.verdict}", "", f"> {c.statement}", "",
                f"Test: {c.criterion}.", ""]
        out += [f"- {d}" for d in c.details]
        out.append("")
    out += ["## Per history length and phase", "",
            "| H | phase | start-end (s) | target red | robots red (mean +- std) | "
            "abs error | convergence (mean series) | per-run convergence (mean +- std, n) | "
            "switches / robot-hour |",
            "|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (int(r["history"]), int(r["phase"]))):
        pr = ("-" if r["convergence_time_mean"] is None else
              f"{r['convergence_time_mean']:.0f} +- {r['convergence_time_std']:.0f} s")
        out.append(
            f"| {r['history']} | {r['phase']} | {r['start']:g}-{r['end']:g} | "
            f"{r['target_red']:g} | {_num(r['robot_red_mean'])} +- {_num(r['robot_red_std'])} "
            f"| {_num(r['abs_error'])} | {_fmt_s(r['convergence_time'])} | {pr}, "
            f"{r['converged_runs']} runs | {_num(r['switches_per_robot_hour'], 2)} |")
    out += ["", "Figures: [fig1.png](fig1.png) (paper Fig. 1), [fig2.png](fig2.png) "
            "(paper Fig. 2). Numbers: [summary.csv](summary.csv); runs: the `H*/` result "
            "directories.", "", "## Definitions", "",
            f"The same definitions are in {README_DEFINITIONS}.", "", DEFINITIONS_MD]
    return "\n".join(out)


def write_report(path: str | os.PathLike[str], rows: Sequence[dict[str, Any]],
                 cl: Sequence[Claim] | None = None, **kwargs: Any) -> Path:
    """Write :func:`report_markdown` (claims from ``rows`` unless ``cl`` is given) to
    ``path`` atomically; ``kwargs`` go to :func:`report_markdown`. Returns the path."""
    cl = claims(rows) if cl is None else cl
    return atomic_write(path, report_markdown(rows, cl, **kwargs))


# --------------------------------------------------------------------------------------------
# The whole study
# --------------------------------------------------------------------------------------------


@dataclass
class ReproduceReport:
    """What :func:`reproduce` did: the Results (one per history length, ascending), the
    summary rows, the judged claims, the files written and the run's timing."""

    out: Path
    histories: list[int]
    results: list[Result]
    rows: list[dict[str, Any]]
    claims: list[Claim]
    run_info: dict[str, Any]
    files: list[Path]


def plan_study(histories: Sequence[int], runs: int = PAPER_RUNS,
               duration: float = PAPER_DURATION, seed: int = 0, threads: int = 0,
               backend: str = "cpu") -> tuple[Scenario, list[list[int]]]:
    """The validated study scenario (:func:`lmms.studies.common.study_scenario`) and its
    batches (:func:`plan_batches`), every batch checked by the resource guard
    (:func:`lmms.resources.check_fits`), so a study that cannot run is refused before its
    first batch starts. Raises :class:`ScenarioError` (one line)."""
    from lmms.runner import choose_driver

    hs = [int(h) for h in histories]
    sc = study_scenario(hs, runs, duration, seed, threads, backend)
    groups = plan_batches(sc, hs)
    for g in groups:
        check_fits(sc, [(h, h) for h in g], choose_driver(sc, len(g) * sc.run.runs))
    return sc, groups


def dask_pieces(sc: Scenario, groups: Sequence[Sequence[int]], threads: int) -> list[Piece]:
    """The Dask pieces of a study: its batches (``groups`` of history lengths, ascending)
    halved until there are at least ``threads`` (the cluster's worker threads) or each is one
    history length; each piece runs :func:`lmms.studies.sweep.run_batch` on ``sc`` made
    single-threaded. Every draw is keyed by (seed, run, ...), so a history length's Result
    does not depend on the piece it is in."""
    one = sc.with_run(threads=1)
    return [Piece("H=" + ",".join(map(str, g)), run_batch, (one, [(h, h) for h in g]),
                  tag=list(g)) for g in halve(groups, threads)]


def _reproduce_on_dask(sc: Scenario, groups: Sequence[Sequence[int]], out: Path, resume: bool,
                       scheduler: str | None, workers: int | None,
                       say: Callable[[str], None] | None, started: Callable[[], None]
                       ) -> tuple[list[list[Result]], dict[str, Any]]:
    """Run the study's history lengths as Dask pieces (:func:`dask_pieces`); with ``resume``,
    those whose result directory is complete are read back instead. ``started()`` is called
    once the cluster is up, before any piece runs; each piece's result directories are
    written as it finishes. Returns the batches (one list of Results per
    piece or read-back length, in no particular order) and what ran where."""
    done: dict[int, list[Result]] = {}
    if resume:
        for g in groups:
            for h in g:
                if (out / history_dir_name(h) / "summary.json").is_file():
                    done[h] = [Result.load(out / history_dir_name(h))]
    todo = [[h for h in g if h not in done] for g in groups]
    todo = [g for g in todo if g]
    got: dict[int, list[Result]] = {}
    count = {"planned": 0, "done": 0}

    def plan(threads: int) -> list[Piece]:
        started()
        pieces = dask_pieces(sc, todo, threads)
        count["planned"] = len(pieces)
        notify(say, f"Dask: {len(pieces)} piece(s) ({'; '.join(p.label for p in pieces)})"
               + (f", {len(done)} history length(s) read back" if done else ""))
        return pieces

    def finished(piece: Piece, value: tuple[list[Result], dict[str, Any]]) -> None:
        batch, where = value
        for h, res in zip(piece.tag, batch, strict=True):
            res.scenario.run.threads = sc.run.threads  # as the local executor records it
            res.save(out / history_dir_name(h))  # the unit a resumed study starts from
        got[piece.tag[0]] = batch
        count["done"] += 1
        notify(say, f"[{count['done']}/{count['planned']}] {piece.label}: "
               f"{float(batch[0].meta['wall_seconds']):.1f} s on {where['host']} "
               f"(pid {where['pid']})")

    cluster: dict[str, Any] = {}
    if todo:
        _, cluster = run_pieces(plan, scheduler=scheduler, workers=workers,
                                on_done=finished)
    info = {"executor": "dask", "cluster": cluster, "dask_pieces": count["planned"]}
    return list(got.values()) + list(done.values()), info


def reproduce(histories: Sequence[int] = PAPER_HISTORIES, runs: int = PAPER_RUNS,
              duration: float = PAPER_DURATION, seed: int = 0, threads: int = 0,
              out: str | os.PathLike[str] = "lmms-results/reproduce",
              progress: bool | None = None, backend: str = "cpu",
              on_batch: Callable[[list[int]], None] | None = None,
              checkpoint_every: float | None = None, resume: bool = False,
              executor: str = "local", scheduler: str | None = None,
              workers: int | None = None, say: Callable[[str], None] | None = None,
              ) -> ReproduceReport:
    """Run the paper's history-length study and write its outputs into ``out``.

    ``histories``: history lengths (puck = robot), sorted ascending here; ``runs``: runs per
    history length; ``duration``: seconds per run (shorter than 30 000 s: the changes move to
    duration/3 and 2*duration/3, see :func:`lmms.studies.common.study_events`); ``seed``:
    master seed; ``threads``: CPU threads (0 = all; results do not depend on it);
    ``progress``: progress bar (None = only on a terminal). Every history length and run is
    one environment of ONE batched world (:func:`lmms.runner.simulate_batch`) unless that
    would not fit in memory (:func:`plan_batches`). Bad input raises :class:`ScenarioError`
    before anything runs.

    Writes ``out/H<h>/`` (result directories), ``fig1.png``, ``fig2.png``, ``summary.csv`` and
    ``report.md``, each atomically. Returns a :class:`ReproduceReport`.

    ``checkpoint_every`` (simulated seconds; None: off): each batch writes checkpoints into
    ``out/.checkpoint/batch-<i>/`` and its result directories as soon as it finishes, and
    the study's arguments go to ``out/.checkpoint/study.json``. ``resume``: continue such a
    study: finished batches (their result directories complete) are read back, the batch it
    was in resumes from its last checkpoint; the outputs are those of an uninterrupted study.

    ``executor="dask"``: the history lengths are pieces (:func:`dask_pieces`) run as tasks
    on the Dask scheduler at ``scheduler`` or on a LocalCluster of ``workers`` single-threaded
    processes (:func:`lmms.studies.sweep.run_pieces`); every outcome but the timings is that
    of the local executor. Each piece's result directories are written as it comes back and
    the study's arguments go to ``out/.checkpoint/study.json``, so ``resume`` runs only the
    history lengths not finished (whichever executor started the study); in-simulation
    checkpoints are not taken (``checkpoint_every`` must be None). ``say``: the Dask path's
    progress lines (the pieces, then each as it finishes).
    """
    from lmms import checkpoint as ckp
    from lmms import plots
    from lmms.runner import simulate_batch

    t0 = time.perf_counter()
    hs = sorted(int(h) for h in histories)
    if len(set(hs)) != len(hs):
        raise ScenarioError(f"history lengths must be distinct, got {list(histories)}")
    if executor != "local":
        check_executor(executor, scheduler, workers)
        if checkpoint_every is not None:
            raise ScenarioError(CHECKPOINTS_ARE_LOCAL)
    sc, groups = plan_study(hs, runs, duration, seed, threads, backend)
    out = Path(out)
    ck_root = out / ckp.CHECKPOINT_DIR
    batches: list[list[Result]] = []
    dask_info: dict[str, Any] = {}
    if executor == "dask":
        def started() -> None:  # the cluster is up: from now on there is something to resume
            if not resume:
                ckp.write_study(ck_root, {
                    "command": "reproduce", "histories": hs, "runs": int(runs),
                    "duration": float(duration), "seed": int(seed), "backend": backend,
                    "checkpoint_every": None, "executor": executor})

        batches, dask_info = _reproduce_on_dask(sc, groups, out, resume, scheduler, workers,
                                                say, started)
    elif checkpoint_every is not None:
        study = {"command": "reproduce", "histories": hs, "runs": int(runs),
                 "duration": float(duration), "seed": int(seed), "backend": backend,
                 "checkpoint_every": float(checkpoint_every)}
        if not resume:
            ckp.write_study(ck_root, study)
    for i, g in enumerate(groups if executor == "local" else []):
        dirs = [out / history_dir_name(h) for h in g]
        if resume and all((d / "summary.json").is_file() for d in dirs):  # a finished piece
            batch = [Result.load(d) for d in dirs]
        else:
            if on_batch is not None:
                on_batch(g)
            label = "reproducing H=" + ",".join(map(str, g))
            ck = None if checkpoint_every is None else ckp.Checkpointing(
                ck_root / f"batch-{i}", checkpoint_every, extra={"command": "reproduce"})
            batch = simulate_batch(sc, [(h, h) for h in g], progress=progress, label=label,
                                   checkpoint=ck)
            if ck is not None:  # keep the finished piece: a resumed study skips it
                for d, res in zip(dirs, batch, strict=True):
                    res.save(d)
                ckp.remove(ck.directory)
        batches.append(batch)
    results: list[Result] = []
    sim_s = step_s = 0.0
    env_ticks = 0.0
    envs = 0
    threads_used = None
    processes_used = 1
    for batch in batches:
        m = batch[0].meta
        sim_s += float(m["wall_seconds"])
        step_s += float(m["step_seconds"])
        env_ticks += float(m["env_ticks_per_second"]) * float(m["step_seconds"])
        envs += int(m["environments"])
        threads_used = m.get("threads", threads_used)
        processes_used = m.get("processes", 1)
        results.extend(batch)
    results.sort(key=lambda r: int(r.scenario.controller.puck_history))  # Dask: any order
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    for h, res in zip(hs, results, strict=True):
        files.append(res.save(out / history_dir_name(h)))
    files.append(plots.fig1(results, out / "fig1.png"))
    files.append(plots.fig2(results, out / "fig2.png"))
    rows = summary_rows(results)
    files.append(atomic_write(out / "summary.csv", summary_csv(rows)))
    cl = claims(rows)
    info: dict[str, Any] = {
        "simulation_seconds": sim_s,
        "step_seconds": step_s,
        "env_ticks_per_second": env_ticks / step_s if step_s > 0 else math.nan,
        "robot_ticks_per_second": (env_ticks * sc.robots.count / step_s if step_s > 0
                                   else math.nan),
        "environments": envs,
        "batches": len(batches),
        "threads": threads_used,
        "processes": processes_used,
        **dask_info,
    }
    info = {"wall_seconds": time.perf_counter() - t0, **info}
    files.append(write_report(out / "report.md", rows, cl, scenario=sc, histories=hs,
                              run_info=info))
    ckp.remove(ck_root)
    return ReproduceReport(out=out, histories=hs, results=results, rows=rows, claims=cl,
                           run_info=info, files=files)


# --------------------------------------------------------------------------------------------
# Redrawing figures from saved results
# --------------------------------------------------------------------------------------------


def redraw(paths: Sequence[str | os.PathLike[str]],
           out: str | os.PathLike[str] | None = None) -> list[Path]:
    """Redraw ``fig1.png`` and ``fig2.png`` from saved results, without simulating.

    ``paths``: result directories and/or reproduce outputs (:func:`find_result_dirs`).
    ``out``: where to write (default: the common parent of the result directories, which is
    the reproduce directory for a reproduce output). Returns the two paths.
    """
    from lmms import plots

    dirs = find_result_dirs(paths)
    results = []
    for d in dirs:
        try:
            results.append(Result.load(d))
        except (ValueError, KeyError) as err:
            raise ScenarioError(f"{d}: cannot load result: {err}") from err
    if out is None:
        try:  # keep relative paths relative when they all are
            out = Path(os.path.commonpath([str(d.parent) for d in dirs]))
        except ValueError:  # a mix of absolute and relative paths
            out = Path(os.path.commonpath([str(d.resolve().parent) for d in dirs]))
    out = Path(out)
    return [plots.fig1(results, out / "fig1.png"), plots.fig2(results, out / "fig2.png")]

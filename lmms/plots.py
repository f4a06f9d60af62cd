"""The paper's figures, redrawn from Results.

- Fig. 1: fraction of red pucks and fraction of robots foraging red over time, one panel per
  history length, robots as mean +- 1 std across runs; when the swarm changes during the run
  (robot failures or additions), the events are marked and the alive robots drawn on a
  right-hand axis.
- Fig. 2: foraging-state changes summed over the previous ``switch_window`` (50 s) seconds,
  mean +- 1 std across runs, one series per history length.

Figures are built with :class:`matplotlib.figure.Figure` and a
:class:`~matplotlib.backends.backend_agg.FigureCanvasAgg` directly, never through pyplot or
``matplotlib.use``: no process-wide state is touched, so plotting is safe in a library, in
threads and beside an interactive session. ``build_fig*`` return the Figure (for tests and
notebooks); ``fig*`` also save it as PNG, atomically. The studies draw their own figures on
:func:`new_figure` and save them with :func:`save_png`.
"""

from __future__ import annotations

import io
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lmms.io import atomic_write
from lmms.metrics import mean_std
from lmms.result import Result
from lmms.rule import is_uniform, target_division
from lmms.scenario import EVENT_ACTIONS, ProportionChange

if TYPE_CHECKING:
    from matplotlib.figure import Figure

#: Error bars are drawn every this many seconds so that they stay readable (paper: sparse bars).
ERRORBAR_EVERY_S = 500.0
#: Resolution of saved figures, dots per inch.
DPI = 120


def _thin(times: np.ndarray, every: float, offset: float = 0.0) -> np.ndarray:
    """Indices of the first sample at or after ``offset + j * every`` (seconds), j = 0, 1, ..."""
    t = np.asarray(times, dtype=np.float64)
    if t.size == 0:
        return np.zeros(0, dtype=np.int64)
    if every <= 0:
        return np.arange(t.size)
    marks = np.arange(t[0] + offset, t[-1] + 1e-9, every)
    idx = np.searchsorted(t, marks - 1e-9, side="left")
    return np.unique(idx[idx < t.size])


def new_figure(width: float, height: float) -> Figure:
    """A Figure of ``width`` x ``height`` inches at :data:`DPI`, with an Agg canvas attached
    (no pyplot): what every figure of the package is drawn on."""
    # imported here: a command that draws nothing never pays for importing matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def save_png(fig: Figure, path: str | os.PathLike[str]) -> Path:
    """Render ``fig`` to PNG in memory, then write it atomically to ``path``."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI)
    return atomic_write(out, buf.getvalue())


def build_fig1(results: Sequence[Result], errorbar_every: float = ERRORBAR_EVERY_S) -> Figure:
    """Paper Fig. 1: red pucks and robots foraging red over time, one panel per Result.

    Each panel is titled "Puck and Robot History Length = H" (H = the Result's
    ``controller.puck_history``) and shows the across-run mean fraction of red (task 0) pucks as
    a line and the fraction of alive robots foraging red as a mean line with +- 1 std error bars
    (across runs) every ``errorbar_every`` seconds. Shared x axis in seconds; y in [0, 1].
    With unequal ``tasks.weights`` the target division of red (:func:`lmms.rule.
    target_division`) is drawn too (dotted). With K > 2 tasks, one line per task instead
    (:func:`_fig1_tasks`): each task's target division and its robot share with error bars,
    in the task's colour (``tasks.colours``).
    """
    if not results:
        raise ValueError("build_fig1 needs at least one Result")
    n = len(results)
    fig = new_figure(8.0, 1.0 + 2.3 * n)
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    for ax, res in zip(axes, results, strict=True):
        t = np.asarray(res.times, dtype=np.float64)
        red = res.scenario.tasks.names[0]
        if res.scenario.n_tasks > 2:
            _fig1_tasks(ax, res, t, errorbar_every)
            continue
        pucks, _ = mean_std(np.asarray(res.puck_fraction)[:, :, 0])
        robots, robots_std = mean_std(np.asarray(res.robot_fraction)[:, :, 0])
        idx = _thin(t, errorbar_every)
        runs = f"{res.runs} run" + ("" if res.runs == 1 else "s")
        ax.plot(t, pucks, color="tab:red", linestyle="--", linewidth=1.5, label=f"{red} pucks")
        weights = res.scenario.tasks.task_weights()
        if not is_uniform(weights):
            pf = np.asarray(res.puck_fraction, dtype=np.float64).mean(axis=0)
            tg = [target_division(row, weights)[0] for row in pf]
            ax.plot(t, tg, color="tab:red", linestyle=":", linewidth=1.5,
                    label=f"target {red} (weights {', '.join(f'{w:g}' for w in weights)})")
        ax.plot(t, robots, color="tab:blue", linewidth=0.8, alpha=0.7)
        ax.errorbar(
            t[idx],
            robots[idx],
            yerr=robots_std[idx],
            fmt="o",
            markersize=3,
            capsize=3,
            color="tab:blue",
            label=f"robots foraging {red} (mean ± 1 std, {runs})",
        )
        ax.set_title(f"Puck and Robot History Length = {res.scenario.controller.puck_history}")
        ax.set_ylim(0.0, 1.0)
        ax.set_ylabel(f"Fraction {red}")
        ax.grid(True, alpha=0.3)
        handles, labels = ax.get_legend_handles_labels()
        right = _swarm_events(ax, res, t)
        if right is None:
            ax.legend(loc="upper left", fontsize="small")
        else:  # on the twin axis, drawn last, so its line does not cross the legend
            h2, l2 = right.get_legend_handles_labels()
            right.legend(handles + h2, labels + l2, loc="lower left", fontsize="small")
    axes[-1].set_xlabel("Simulation Time (seconds)")
    fig.tight_layout()
    return fig


def _fig1_tasks(ax, res: Result, t: np.ndarray, errorbar_every: float) -> None:
    """Fig. 1 panel for K > 2 tasks: per task, its target division (dashed; the puck shares
    for equal weights) and the across-run mean share of robots foraging it with +- 1 std error
    bars, in the task's colour."""
    sc = res.scenario
    colours = sc.tasks.task_colours()
    pf = np.asarray(res.puck_fraction, dtype=np.float64).mean(axis=0)
    target = np.array([target_division(row, sc.tasks.task_weights()) for row in pf])
    idx = _thin(t, errorbar_every)
    runs = f"{res.runs} run" + ("" if res.runs == 1 else "s")
    for k, name in enumerate(sc.tasks.names):
        robots, robots_std = mean_std(np.asarray(res.robot_fraction)[:, :, k])
        ax.plot(t, target[:, k], color=colours[k], linestyle="--", linewidth=1.2,
                label=f"target {name}")
        ax.plot(t, robots, color=colours[k], linewidth=0.8, alpha=0.7)
        ax.errorbar(t[idx], robots[idx], yerr=robots_std[idx], fmt="o", markersize=3,
                    capsize=3, color=colours[k], label=f"robots on {name}")
    ax.set_title(f"Puck and Robot History Length = {sc.controller.puck_history}; "
                 f"{sc.n_tasks} tasks (mean ± 1 std, {runs})")
    ax.set_ylim(0.0, 1.0)
    ax.set_ylabel("Fraction of robots")
    ax.grid(True, alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    right = _swarm_events(ax, res, t)
    if right is None:
        ax.legend(loc="upper left", fontsize="small", ncol=2)
    else:
        h2, l2 = right.get_legend_handles_labels()
        right.legend(handles + h2, labels + l2, loc="upper left", fontsize="small", ncol=2)


def _swarm_events(ax, res: Result, t: np.ndarray) -> Any:
    """When the swarm changes during the run (failures, new robots), mark each such event
    with a dotted vertical line and draw the alive robots (mean over runs) on a right-hand
    axis, which is returned (None when the swarm never changes)."""
    alive = np.asarray(res.alive, dtype=np.float64)
    swarm = [ev for ev in res.scenario.schedule.events
             if not isinstance(ev, ProportionChange)]
    if not swarm and (alive.size == 0 or np.all(alive == alive.flat[0])):
        return None
    for ev in swarm:
        ax.axvline(float(ev.time), color="0.4", linestyle=":", linewidth=1.0)
        ax.annotate(EVENT_ACTIONS[type(ev)], (float(ev.time), 0.97),
                    xycoords=("data", "axes fraction"), ha="left", va="top",
                    fontsize="x-small", color="0.3", xytext=(3, 0), textcoords="offset points")
    right = ax.twinx()
    right.plot(t, alive.mean(axis=0), color="0.35", linewidth=1.2, drawstyle="steps-post",
               label="alive robots (mean over runs)")
    right.set_ylim(0.0, max(1.0, 1.1 * float(alive.max())))
    right.set_ylabel("Alive robots")
    return right


def build_fig2(results: Sequence[Result], errorbar_every: float = 2 * ERRORBAR_EVERY_S
               ) -> Figure:
    """Paper Fig. 2: foraging-state changes over the previous switch window, per history length.

    One panel per Result (stacked, shared axes so that the rates compare at a glance), titled
    "Puck and Robot History Length = H": the across-run mean of ``switches`` (all robots'
    changes summed over the previous ``switch_window`` seconds, 50 s in the paper) plotted at
    each window's end time, a light +- 1 std band, and +- 1 std error bars every
    ``errorbar_every`` seconds.
    """
    if not results:
        raise ValueError("build_fig2 needs at least one Result")
    n = len(results)
    fig = new_figure(8.0, 1.0 + 1.9 * n)
    axes = fig.subplots(n, 1, sharex=True, sharey=True, squeeze=False)[:, 0]
    windows = {float(res.scenario.run.switch_window) for res in results}
    window = f"{windows.pop():g} s" if len(windows) == 1 else "window"
    colours = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")
    for i, (ax, res) in enumerate(zip(axes, results, strict=True)):
        colour = colours[i % len(colours)]
        x = np.asarray(res.window_starts, dtype=np.float64) + float(res.scenario.run.switch_window)
        mean, std = mean_std(np.asarray(res.switches, dtype=np.float64))
        runs = f"{res.runs} run" + ("" if res.runs == 1 else "s")
        h = res.scenario.controller.puck_history
        ax.fill_between(x, np.maximum(mean - std, 0.0), mean + std, color=colour, alpha=0.15,
                        linewidth=0)
        ax.plot(x, mean, color=colour, linewidth=0.8, label=f"H = {h} (mean ± 1 std, {runs})")
        idx = _thin(x, errorbar_every)
        ax.errorbar(x[idx], mean[idx], yerr=std[idx], fmt="o", markersize=3, capsize=3,
                    color=colour)
        ax.set_title(f"Puck and Robot History Length = {h}")
        ax.set_ylabel(f"Changes per {window}")
        ax.set_ylim(bottom=0.0)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize="small")
    axes[-1].set_xlabel("Simulation Time (seconds)")
    fig.tight_layout()
    return fig


def fig1(
    results: Sequence[Result],
    path: str | os.PathLike[str],
    errorbar_every: float = ERRORBAR_EVERY_S,
) -> Path:
    """Draw paper Fig. 1 (:func:`build_fig1`) and save it as PNG at ``path``; returns the path."""
    return save_png(build_fig1(results, errorbar_every), path)


def fig2(
    results: Sequence[Result],
    path: str | os.PathLike[str],
    errorbar_every: float = 2 * ERRORBAR_EVERY_S,
) -> Path:
    """Draw paper Fig. 2 (:func:`build_fig2`) and save it as PNG at ``path``; returns the path."""
    return save_png(build_fig2(results, errorbar_every), path)

"""The two-task mean-field run: the coupling of a robot's task to the others' count, the
resume from the linear-noise settle run, and the stepping loop of every K (:func:`drive`:
the schedule's swarm events, the steady-state and, at K = 2, the modal fast-forward;
docs/explanation/mean-field.md, "Time").
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from lmms.models.common import ObservationModel, event_apply_time, schedule_phases, swarm_events
from lmms.models.ode.chain import SlotChain
from lmms.models.ode.cohort import Cohort
from lmms.models.ode.events import Mark, apply_event
from lmms.models.ode.lna import Snapshot, lna
from lmms.models.ode.modal import MODAL_EVERY, MODAL_ORDER, ModalForward
from lmms.scenario import Scenario

#: Steady-state fast-forward (:func:`drive`): once the share of every task has stayed
#: within :data:`FF_SHARE` (share of robots) and the switches per step within
#: :data:`FF_RATE` (relative) of their latest values for a window of the two histories'
#: spans (at least :data:`FF_MIN` observations), with full histories and no change since
#: the window began, the chain is at its fixed point to that precision and the steps up to
#: the next change (a puck-share phase, a swarm event, the end) repeat it. What it costs
#: (paper scenario, H = 10 / 30): the shares within 3e-4, the switches within 5e-5 relative
#: of stepping on; the tests allow twice the tolerances (tests/test_ode.py,
#: tests/test_ode_tasks.py). Why these: 10 / 15 % fewer steps than at 1e-4 / 1e-3, an error
#: a tenth of the 0.003 share the predictions are held to.
FF_SHARE = 5e-4
FF_RATE = 5e-3
FF_MIN = 20


def run_chain(sc: Scenario, om: ObservationModel, coupling: str = "lna", margin: int = 3,
              precise: bool | None = None, fast_forward: bool = True
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[Mark],
                         tuple[float, float | None, float, float | None]]:
    """Step the K = 2 chain through the run, applying each swarm event after the last step
    at or before its :func:`~lmms.models.common.event_apply_time` ``t'`` (step ``floor(t' /
    tau)``).

    ``coupling``: ``"lna"`` (the others' spread and drift from :func:`~lmms.models.ode.lna.
    lna`, kept only where the spread is at most binomial: above it the red count has an
    amplified collective mode a per-task offset cannot carry; its response runs are left out
    where the settle run tells it will be, :data:`~lmms.models.ode.lna.LNA_SKIP_DECAY`) or
    ``"fixed"`` (a total fixed at ``N n``). ``margin``, ``precise``: as
    :class:`~lmms.models.ode.chain.SlotChain`.
    ``fast_forward``: repeat the fixed point where the chain has settled (:data:`FF_SHARE`;
    ``False`` steps every observation, the reference).

    Returns step times (s), the red share after each step, cumulative expected switches,
    one :class:`~lmms.models.ode.events.Mark` per event applied and ``(kappa used,
    linear-noise kappa or None (fixed coupling, or its response runs left out), the robot
    history's drift inflation used, the settle run's decay per span or None)``.
    """
    chain = SlotChain(sc, om, margin, precise)
    pending = pending_events(sc)
    marks: list[Mark] = []
    tau = chain.tau
    phase = phases_per_step(sc, chain)
    kappa_lna = decay = None
    start = 1
    c_grid = np.zeros(chain.steps + 1)
    if coupling == "lna":
        est = lna(sc, om, margin, _common_steps(chain, phase, pending),
                  chain.dtype == np.float64, skip=True)
        kappa_lna = None if est.skipped else est.kappa
        decay = est.decay
        if kappa_lna is not None and kappa_lna <= 1.0:
            chain.kappa = kappa_lna
            chain.drift = est.drift_inflation(chain.n, chain.hr, chain.mu_r)
            chain.set_density(om, 0)
        if chain.kappa == 0.0 and chain.drift == 1.0 and est.settled is not None:
            start = _resume(chain, est.settled, c_grid)

    def apply_due(j: int) -> bool:
        done = False
        while pending and (j >= chain.steps or
                           int(math.floor(pending[0][0] / tau + 1e-9)) <= j):
            t_apply, _, ev = pending.pop(0)
            apply_event(chain, ev, j)
            marks.append(Mark(t_apply, j, float(chain.n_red[0]), chain.n, chain.pucks,
                              chain.mu_p, chain.mu_r))
            done = True
        return done

    drive(chain, sc, pending, apply_due, chain.n_list, c_grid, start, fast_forward)
    apply_due(chain.steps)
    return (chain.t_grid, np.asarray(chain.n_list), c_grid, marks,
            (chain.kappa, kappa_lna, chain.drift, decay))


def pending_events(sc: Scenario) -> list:
    """The swarm events of ``sc`` due before the run's end as ``(apply time (s), index,
    event)`` (:func:`~lmms.models.common.event_apply_time`), in the order they apply."""
    duration = float(sc.run.duration)
    pending = [(event_apply_time(sc, ev.time), k, ev) for k, ev in swarm_events(sc)]
    return sorted((p for p in pending if p[0] < duration), key=lambda p: (p[0], p[1]))


def phases_per_step(sc: Scenario, chain: SlotChain) -> np.ndarray:
    """The puck-share phase (:func:`~lmms.models.common.schedule_phases`) of every step of
    ``chain``."""
    return np.searchsorted(schedule_phases(sc)[0], chain.t_grid, side="right")


def drive(chain: SlotChain, sc: Scenario, pending: list, apply_due: Callable[[int], bool],
          series: list, c_grid: np.ndarray, start: int = 1, fast_forward: bool = True
          ) -> None:
    """Step ``chain`` (two or K tasks) from step ``start`` to its last, the swarm events
    ``pending`` (``(apply time, index, event)``, in order) applied by ``apply_due(j)``
    (True where one was) after step ``j``; ``c_grid[j]`` the cumulative expected switches
    after step ``j``. ``series``: the chain's list of shares after each step, which tells
    when it has settled: then (``fast_forward``) the fixed point is repeated up to the next
    change (:data:`FF_SHARE`); before that, for a one-cohort two-task chain, the approach to
    it is continued in one jump where its slowest modes alone are left
    (:class:`~lmms.models.ode.modal.ModalForward`, tried every
    :data:`~lmms.models.ode.modal.MODAL_EVERY` steps)."""
    tau = chain.tau
    phase = phases_per_step(sc, chain)
    spans = chain.span_p + chain.span_r
    window = max(int(math.ceil(spans)) + 2, FF_MIN) if math.isfinite(spans) else 0
    last_change = 0
    modal = ModalForward() if fast_forward and window and type(chain) is SlotChain \
        and chain.copies == 1 else None
    j = start
    while j <= chain.steps:
        if apply_due(j - 1) or phase[j] != phase[j - 1]:
            last_change = j - 1
        chain.step(j)
        c_grid[j] = chain.cum
        if not (fast_forward and window and chain.settled()):
            j += 1
            continue
        if modal is not None and modal.calm and len(chain.cohorts) == 1 and \
                j - window + MODAL_ORDER > last_change:
            modal.record(chain, j)
        if j - window < last_change:
            j += 1
            continue
        nxt = int(math.floor(pending[0][0] / tau + 1e-9)) if pending else chain.steps
        same = int(np.searchsorted(phase[j:], phase[j], side="right"))
        end = min(nxt, chain.steps, j + same - 1)
        if end > j and _steady(series, c_grid, j, window):
            rate = c_grid[j] - c_grid[j - 1]
            c_grid[j + 1:end + 1] = c_grid[j] + rate * np.arange(1, end - j + 1)
            chain.fast_forward(end - j)
            j = end
        elif end > j and modal is not None and j - window > last_change \
                and (j - last_change) % MODAL_EVERY == 0 \
                and modal.try_jump(chain, series, c_grid, j, end, window):
            j = end
        j += 1


def _common_steps(chain: SlotChain, phase: np.ndarray, pending: list) -> int:
    """How many leading steps of the run ``chain`` steps are those of the linear-noise
    estimate's settle run (the initial swarm and puck share, a fixed total): the steps
    before the first puck-share phase change and the first swarm event."""
    changed = np.flatnonzero(phase != phase[0])
    n = int(changed[0]) - 1 if len(changed) else chain.steps
    if pending:
        n = min(n, int(math.floor(pending[0][0] / chain.tau + 1e-9)))
    return max(n, 0)


def _resume(chain: SlotChain, snap: Snapshot, c_grid: np.ndarray) -> int:
    """Take the settle run's state after its step ``snap.at`` into ``chain`` (its dtype)
    where the two runs' entry shares agree up to there (else nothing is taken) and fill
    ``c_grid`` up to it; returns the first step still to take."""
    qp = chain.qp_task if chain.cond else chain.qp_new
    if snap.at < 1 or not np.array_equal(qp[:snap.at + 1], snap.qp):
        return 1
    c = chain.cohorts[0]
    for name in Cohort.__slots__:
        setattr(c, name, getattr(snap.cohort, name))
    c.w = snap.cohort.w.astype(chain.dtype)
    c.z = snap.cohort.z.astype(chain.dtype)
    c.n_red = snap.cohort.n_red.copy()
    chain.n_red = chain.red_share()
    chain.n_list = list(snap.n_list)
    chain.csum = list(snap.csum)
    chain.cum, chain.cum_prev = float(snap.cum[-1]), snap.cum_prev
    c_grid[:snap.at + 1] = snap.cum
    return snap.at + 1


def _steady(n_list: list, c_grid: np.ndarray, j: int, window: int) -> bool:
    """Whether the share (of each task) after steps ``j - window .. j`` stays within
    :data:`FF_SHARE` of its value after step ``j`` and the switches per step within
    :data:`FF_RATE` (relative) of the last step's."""
    n = np.asarray(n_list[j - window:j + 1])
    if np.abs(n - n[-1]).max() > FF_SHARE:
        return False
    inc = np.diff(c_grid[j - window:j + 1])
    return bool(np.abs(inc - inc[-1]).max() <= FF_RATE * max(abs(inc[-1]), 1e-300))

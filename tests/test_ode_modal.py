"""The modal fast-forward of the two-task mean-field chain (lmms.models.ode.modal): the
recurrence of a known damped oscillation, and the jump against stepping every observation;
the settle run's decay that leaves out the linear-noise response runs (lmms.models.ode.lna)."""

from __future__ import annotations

import numpy as np
import pytest

from lmms.models.common import ObservationModel
from lmms.models.ode import lna, modal
from lmms.models.ode import run as ode_run
from lmms.models.ode.chain import SlotChain
from lmms.models.ode.run import run_chain
from lmms.scenario import ProportionChange, Scenario


def _damped(r: float, w: float, n: int, y0: float = 0.3, amp: float = 0.05) -> np.ndarray:
    k = np.arange(n)
    return y0 + amp * r ** k * np.cos(w * k + 0.4) + 0.5 * amp * (0.6 * r) ** k


def test_recurrence_of_a_damped_oscillation() -> None:
    """Once the faster mode has died, the changes of ``y* + A r^k cos(w k + p)`` follow
    ``D_{k+1} = 2 r cos(w) D_k - r^2 D_{k-1}`` and its continuation is the series' own; with
    the faster mode alive, the order-3 recurrence holds (both modes), and the jump's state
    sum ``sum_k P[k]`` is the continuation's."""
    r, w = 0.98, 0.15
    y = _damped(r, w, 400)
    a1, a2 = modal.fit_recurrence([y[100:200]])
    assert a1 == pytest.approx(2 * r * np.cos(w), abs=1e-9)
    assert a2 == pytest.approx(-r * r, abs=1e-9)
    coef = np.array([a1, a2])
    assert modal.free_run_error(y[100:200], coef) < 1e-12
    np.testing.assert_allclose(modal.continuation(y[:200], coef, 200), y[200:], atol=1e-12)
    three = modal.fit_recurrence([y[:60]], 3)
    assert modal.free_run_error(y[:60], three) < 1e-12
    d = np.diff(y[:60])[::-1][:3]
    g = modal.powers(three, 100).sum(axis=0)
    assert y[59] + g @ d == pytest.approx(y[159], abs=1e-12)
    # a growing oscillation is no continuation to a fixed point; nor is a flat series
    assert modal.fit_recurrence([_damped(1.01, w, 200)]) is None
    assert modal.fit_recurrence([np.full(50, 0.3)]) is None


def _oscillating() -> Scenario:
    sc = Scenario.paper(20)
    sc.run.duration = 6000.0
    sc.schedule.events = [ProportionChange(3000.0, [0.8, 0.2])]
    return sc


def test_modal_jump_is_stepping_on(monkeypatch: pytest.MonkeyPatch) -> None:
    """With the steady fast-forward off, the modal jumps alone (here one per phase) give the
    shares within :data:`~lmms.models.ode.modal.MODAL_TOL` and the switches within
    :data:`~lmms.models.ode.modal.MODAL_RATE` (relative) of stepping every observation, with
    fewer steps; the state jumped to carries the next phase as stepping does."""
    sc = _oscillating()
    om = ObservationModel.from_scenario(sc)
    counted: list[int] = []
    jumps: list[tuple[int, int]] = []
    step, jump = SlotChain.step, modal.ModalForward.try_jump

    def counting(self: SlotChain, j: int) -> None:
        counted.append(j)
        step(self, j)

    def recording(self, chain, series, c_grid, j, end, window) -> bool:
        done = jump(self, chain, series, c_grid, j, end, window)
        if done:
            jumps.append((j, end))
        return done

    monkeypatch.setattr(SlotChain, "step", counting)
    monkeypatch.setattr(modal.ModalForward, "try_jump", recording)
    monkeypatch.setattr(ode_run, "_steady", lambda *a: False)
    _, n_ff, c_ff, _, _ = run_chain(sc, om, coupling="fixed")
    stepped = len(counted)
    _, n_all, c_all, _, _ = run_chain(sc, om, coupling="fixed", fast_forward=False)
    assert len(jumps) == 2 and jumps[0][1] < 450 < jumps[1][0]
    assert stepped < 0.7 * (len(counted) - stepped)
    assert np.abs(n_ff - n_all).max() < modal.MODAL_TOL
    assert abs(c_ff[-1] / c_all[-1] - 1) < modal.MODAL_RATE


def test_settle_decay_is_the_slowest_modes_decay_per_span() -> None:
    """A damped oscillation ``r^k cos(w k)`` (after its faster mode has died) decays by
    ``r^span`` over ``span`` steps; a settled series or one the recurrence cannot follow
    (noise) measures 0, so that the estimate is run."""
    r, span = 0.995, 60.0
    y = list(_damped(r, 0.05, 600))
    assert lna.settle_decay(y, span) == pytest.approx(r ** span, rel=1e-6)
    assert lna.settle_decay([0.3] * 200, span) == 0.0
    noise = 0.3 + 1e-4 * np.random.default_rng(5).standard_normal(200)
    assert lna.settle_decay(list(noise), span) == 0.0
    grows = list(_damped(1.002, 0.05, 600))
    assert lna.settle_decay(grows, span) == pytest.approx(1.002 ** span, rel=1e-6)


def test_response_runs_are_left_out_only_above_binomial() -> None:
    """The plain model at H = 60 (decay per span 0.83, from LNA_SKIP_DECAY to 1): the full
    estimate is above binomial (1.5, so it would be discarded), and with ``skip`` its
    response runs are left out: kappa inf, the same settle run (state and decay)."""
    sc = Scenario.paper(60)
    om = ObservationModel.from_scenario(sc)
    full = lna.lna(sc, om, keep=10)
    assert lna.LNA_SKIP_DECAY <= full.decay < 1.0 and full.kappa > 1.0 and not full.skipped
    quick = lna.lna(sc, om, keep=10, skip=True)
    assert quick.skipped and quick.kappa == np.inf and quick.decay == full.decay
    np.testing.assert_array_equal(quick.settled.cohort.w, full.settled.cohort.w)

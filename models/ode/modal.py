"""The modal fast-forward: where the two-task chain has settled into its slowest modes (a
damped oscillation, or two slow decays) on the way to a fixed point, the rest of the phase
is their continuation, taken in one jump instead of step by step (docs/explanation/
mean-field.md, "Time").

Near a fixed point the step is linear in the deviation from it, so once the faster modes
have died the changes from step to step, ``D_j = x_j - x_{j-1}``, follow a recurrence
``D_{j+1} = a_0 D_j + ... + a_{p-1} D_{j-p+1}`` (``p`` slow eigenvalues of the step's
Jacobian: ``p = 2`` one damped oscillation, more where a slow real mode or a second pair
is left) for every quantity that is linear in the state: the red share, the expected
switches per step and the state itself. The recurrence is fitted (least squares) on the
red share's and the switches' changes over the last :func:`~lmms.models.ode.run.drive`
window (the two histories' spans), the lowest order from 2 to :data:`MODAL_ORDER` that
holds: stable, and its free run from the window's first ``p + 1`` values reproduces the
whole window, the red share within :data:`MODAL_TOL` and the switches per step within
:data:`MODAL_RATE` (relative). Then the share, the switches and the state ``x_j + sum_k
D_{j+k}`` up to the next change are the recurrence's. Its constant-free form needs no
estimate of the fixed point (which the slow modes make ill-conditioned: ``1 - sum a_i =
prod (1 - l_i)``). Measured on the paper scenario (H = 10-45): the shares within 1e-4 and
the switches within 2e-4 (relative) of stepping every observation, with a third fewer steps
(tests/test_ode_modal.py)."""

from __future__ import annotations

from collections import deque

import numpy as np
from scipy.signal import lfilter, lfiltic

#: Free-run error over the fitted window at most this share of robots (red share) ...
MODAL_TOL = 1e-4
#: ... and this share of the last step's expected switches (switches per step).
MODAL_RATE = 1e-3
#: The largest modulus of the recurrence's eigenvalues (below: a decaying continuation).
MODAL_MAX_ROOT = 0.9995
#: No fit is tried (nor the states kept) while the red share's range over the window is
#: above this share of robots: a swing that large is not the linear approach to a fixed
#: point (the paper scenario at H >= 45, whose shares oscillate by tenths).
MODAL_CALM = 0.02
#: The highest order of the recurrence tried (a damped pair and two more modes).
MODAL_ORDER = 4
#: A fit is tried every this many eligible steps (each costs a least-squares fit and a free
#: run over the window: ~0.1 ms).
MODAL_EVERY = 5


def fit_recurrence(series: list[np.ndarray], order: int = 2,
                   weights: list[float] | None = None, tol: float | None = None
                   ) -> np.ndarray | None:
    """The recurrence ``D_{k+1} = sum_i a_i D_{k-i}`` (``i < order``) shared by the changes
    ``D`` of every series of ``series`` (least squares, each series' changes times its
    weight), as ``a`` ``(order,)``; None where it is degenerate, misses a weighted change by
    more than ``tol`` (a free run cannot do better than that) or is not stable (an
    eigenvalue of modulus :data:`MODAL_MAX_ROOT` or more)."""
    rows, rhs = [], []
    for y, wgt in zip(series, weights or [1.0] * len(series), strict=True):
        d = np.diff(np.asarray(y, dtype=np.float64)) * wgt
        if len(d) < 4 * order:
            return None
        rows.append(np.stack([d[order - 1 - i:len(d) - 1 - i] for i in range(order)], axis=1))
        rhs.append(d[order:])
    a, b = np.concatenate(rows), np.concatenate(rhs)
    if not np.any(b):
        return None
    coef, _, rank, _ = np.linalg.lstsq(a, b, rcond=None)
    if rank < order or (tol is not None and np.abs(a @ coef - b).max() > tol):
        return None
    if np.abs(np.roots(np.concatenate([[1.0], -coef]))).max() >= MODAL_MAX_ROOT:
        return None
    return coef


def _run(coef: np.ndarray, last: np.ndarray, steps: int) -> np.ndarray:
    """The changes ``D_{j+1} .. D_{j+steps}`` under the recurrence ``coef`` from the last
    ``order`` changes ``last`` (newest first): the recurrence as an all-pole filter with no
    input (``scipy.signal.lfilter``)."""
    a = np.concatenate([[1.0], -np.asarray(coef, dtype=np.float64)])
    zi = lfiltic([1.0], a, np.asarray(last, dtype=np.float64))
    return lfilter([1.0], a, np.zeros(steps), zi=zi)[0]


def powers(coef: np.ndarray, steps: int) -> np.ndarray:
    """``P`` ``(steps, order)``: ``D_{j+k} = sum_i P[k - 1, i] D_{j-i}`` under the
    recurrence ``coef`` (the first row of the companion matrix's ``k``-th power)."""
    p = len(coef)
    return np.stack([_run(coef, np.eye(p)[i], steps) for i in range(p)], axis=1)


def continuation(y: np.ndarray, coef: np.ndarray, steps: int) -> np.ndarray:
    """The values ``y_{j+1} .. y_{j+steps}`` after the series ``y`` (ending at ``y_j``)
    under the recurrence ``coef`` of its changes."""
    p = len(coef)
    d = np.diff(np.asarray(y[-p - 1:], dtype=np.float64))[::-1]      # D_j, D_{j-1}, ...
    return y[-1] + np.cumsum(_run(coef, d, steps))


def free_run_error(y: np.ndarray, coef: np.ndarray) -> float:
    """Largest error of the recurrence run from the first ``order + 1`` values of ``y``
    over the rest of it."""
    y = np.asarray(y, dtype=np.float64)
    p = len(coef)
    return float(np.abs(continuation(y[:p + 1], coef, len(y) - p - 1) - y[p + 1:]).max())


class ModalForward:
    """The last :data:`MODAL_ORDER` ``+ 1`` states of a one-cohort, one-copy two-task chain
    (:class:`~lmms.models.ode.chain.SlotChain`) and the jump of :meth:`try_jump`."""

    def __init__(self) -> None:
        self.states: deque = deque(maxlen=MODAL_ORDER + 1)
        #: whether the last try found the share within :data:`MODAL_CALM` (states are kept
        #: only then)
        self.calm = True

    def record(self, chain, j: int) -> None:
        """Keep the chain's state after step ``j``."""
        c = chain.cohorts[0]
        self.states.append((j, c.lo, c.hi, c.w.copy(), c.z.copy()))

    def try_jump(self, chain, series: list, c_grid: np.ndarray, j: int, end: int,
                 window: int) -> bool:
        """Jump ``chain`` from step ``j`` to step ``end`` (no change between them) where a
        recurrence fitted on the red share's and the switches' last ``window`` steps holds
        (module docstring; the lowest order that does, 2 to :data:`MODAL_ORDER`):
        ``series`` (the red share after every step) and ``c_grid`` (cumulative expected
        switches) are filled up to ``end``. Returns whether it jumped."""
        st = self.states
        y = np.asarray(series[j - window:j + 1], dtype=np.float64)
        self.calm = float(np.ptp(y)) <= MODAL_CALM
        if not self.calm:
            st.clear()
            return False
        if len(st) < MODAL_ORDER + 1 or st[-1][0] != j or st[0][0] != j - MODAL_ORDER or \
                any(x[1:3] != st[0][1:3] for x in st):
            return False
        s = np.diff(c_grid[j - window - 1:j + 1])            # switches per step
        tol_s = MODAL_RATE * max(abs(float(s[-1])), 1e-300)
        for order in range(2, MODAL_ORDER + 1):
            coef = fit_recurrence([y, s], order, [1.0, MODAL_TOL / tol_s], MODAL_TOL)
            if coef is not None and free_run_error(y, coef) <= MODAL_TOL \
                    and free_run_error(s, coef) <= tol_s:
                break
        else:
            return False
        steps = end - j
        n_next = continuation(y, coef, steps)
        s_next = continuation(s, coef, steps)
        g = powers(coef, steps).sum(axis=0)                  # x_end - x_j = sum_i g_i D_{j-i}
        c = chain.cohorts[0]
        w, z = st[-1][3].astype(np.float64), st[-1][4].astype(np.float64)
        for i in range(order):
            w += g[i] * (st[-1 - i][3] - st[-2 - i][3])
            z += g[i] * (st[-1 - i][4] - st[-2 - i][4])
        c.w = np.maximum(w, 0.0).astype(chain.dtype)
        c.z = np.maximum(z, 0.0).astype(chain.dtype)
        _land(chain, n_next, c_grid[j] + np.cumsum(s_next), c_grid, j)
        st.clear()
        return True


def _land(chain, n_next: np.ndarray, c_next: np.ndarray, c_grid: np.ndarray, j: int) -> None:
    """Finish a jump from step ``j``: the cohort's state renormalised (its mass columns
    and red share refreshed, as after a step), the red share and cumulative switches of the
    steps jumped over recorded."""
    c = chain.cohorts[0]
    s, h = chain.rows, chain.h
    total = float(c.w.sum(dtype=np.float64))
    c.w = c.w * c.w.dtype.type(1.0 / total)
    c.z = c.z * c.z.dtype.type(1.0 / total)
    c.z[:s, :, h] = c.w.sum(axis=2)
    c.z[s:, :, h] = c.w.sum(axis=1)
    c.n_red = np.array([float(c.w[0].sum(dtype=np.float64))])
    chain.n_red = chain.red_share()
    steps = len(n_next)
    chain.n_list.extend(n_next.tolist())
    chain.csum.extend((chain.csum[-1] + np.cumsum(n_next)).tolist())
    c_grid[j + 1:j + steps + 1] = c_next
    chain.cum = float(c_next[-1])
    chain.cum_prev = float(c_next[-2]) if steps > 1 else float(c_grid[j])

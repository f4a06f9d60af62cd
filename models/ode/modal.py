"""The modal fast-forward: where the two-task chain has settled into its slowest modes (a
damped oscillation, or two slow decays) on the way to a fixed point, the rest of the phase
is their continuation, taken in one jump instead of step by step (docs/explanation/
mean-field.md, "Time").

Near a fixed point the step is linear in the deviation from it, so once the faster modes
have died the changes from step to step, ``D_j = x_j - x_{j-1}``, follow a two-term
recurrence ``D_{j+1} = a1 D_j + a2 D_{j-1}`` (one complex pair or two real eigenvalues of
the step's Jacobian, ``a1 = l1 + l2``, ``a2 = -l1 l2``) for every quantity that is linear
in the state: the red share, the expected switches per step and the state itself. The
recurrence is fitted on the red share's last :data:`~lmms.models.ode.run.drive` window
(least squares) and kept only where it is stable and its free run from the window's first
two changes reproduces the whole window, the red share within :data:`MODAL_TOL` and the
switches per step within :data:`MODAL_RATE` (relative): then the share, the switches and
the state ``x_j + sum_k D_{j+k}`` up to the next change are the recurrence's. Its
constant-free form needs no estimate of the fixed point (which the slow modes make
ill-conditioned: ``1 - a1 - a2 = (1 - l1)(1 - l2)``).
"""

from __future__ import annotations

from collections import deque

import numpy as np

#: Free-run error over the fitted window at most this share of robots (red share) ...
MODAL_TOL = 5e-5
#: ... and this share of the last step's expected switches (switches per step).
MODAL_RATE = 5e-4
#: The largest modulus of the recurrence's eigenvalues (below: a decaying continuation).
MODAL_MAX_ROOT = 0.9995
#: A fit is tried every this many eligible steps (each costs a least-squares fit and a free
#: run over the window: ~0.1 ms).
MODAL_EVERY = 5


def fit_recurrence(y: np.ndarray) -> tuple[float, float] | None:
    """The two-term recurrence ``D_{k+1} = a1 D_k + a2 D_{k-1}`` of the changes ``D`` of the
    series ``y`` (least squares), or None where it is degenerate or not stable
    (:data:`MODAL_MAX_ROOT`)."""
    d = np.diff(np.asarray(y, dtype=np.float64))
    if len(d) < 8 or not np.any(d):
        return None
    a = np.stack([d[1:-1], d[:-2]], axis=1)
    coef, _, rank, _ = np.linalg.lstsq(a, d[2:], rcond=None)
    if rank < 2:
        return None
    a1, a2 = float(coef[0]), float(coef[1])
    if np.abs(np.roots([1.0, -a1, -a2])).max() >= MODAL_MAX_ROOT:
        return None
    return a1, a2


def powers(a1: float, a2: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """``(alpha_k, beta_k)`` for ``k = 1 .. steps``: ``D_{j+k} = alpha_k D_j + beta_k
    D_{j-1}`` under the recurrence (the first row of the companion matrix's ``k``-th
    power)."""
    alpha = np.empty(steps + 1)
    beta = np.empty(steps + 1)
    alpha[0], beta[0] = 1.0, 0.0
    am, bm = 0.0, 1.0          # the second row: D_{j+k-1}
    for k in range(1, steps + 1):
        alpha[k], am = a1 * alpha[k - 1] + a2 * am, alpha[k - 1]
        beta[k], bm = a1 * beta[k - 1] + a2 * bm, beta[k - 1]
    return alpha[1:], beta[1:]


def continuation(y: np.ndarray, a1: float, a2: float, steps: int) -> np.ndarray:
    """The values ``y_{j+1} .. y_{j+steps}`` after the series ``y`` (ending at ``y_j``)
    under the recurrence of its changes."""
    alpha, beta = powers(a1, a2, steps)
    return y[-1] + np.cumsum(alpha * (y[-1] - y[-2]) + beta * (y[-2] - y[-3]))


def free_run_error(y: np.ndarray, a1: float, a2: float) -> float:
    """Largest error of the recurrence run from the first three values of ``y`` over the
    rest of it."""
    y = np.asarray(y, dtype=np.float64)
    return float(np.abs(continuation(y[:3], a1, a2, len(y) - 3) - y[3:]).max())


class ModalForward:
    """The last three states of a one-cohort, one-copy two-task chain
    (:class:`~lmms.models.ode.chain.SlotChain`) and the jump of :meth:`try_jump`."""

    def __init__(self) -> None:
        self.states: deque = deque(maxlen=3)

    def record(self, chain, j: int) -> None:
        """Keep the chain's state after step ``j``."""
        c = chain.cohorts[0]
        self.states.append((j, c.lo, c.hi, c.w.copy(), c.z.copy()))

    def try_jump(self, chain, series: list, c_grid: np.ndarray, j: int, end: int,
                 window: int) -> bool:
        """Jump ``chain`` from step ``j`` to step ``end`` (no change between them) where the
        recurrence fitted on the red share's last ``window`` steps holds (module
        docstring): ``series`` (the red share after every step) and ``c_grid`` (cumulative
        expected switches) are filled up to ``end``. Returns whether it jumped."""
        if len(self.states) < 3 or self.states[0][0] != j - 2 or \
                any(s[1:3] != self.states[0][1:3] for s in self.states):
            return False
        y = np.asarray(series[j - window:j + 1], dtype=np.float64)
        fit = fit_recurrence(y)
        if fit is None or free_run_error(y, *fit) > MODAL_TOL:
            return False
        a1, a2 = fit
        s = np.diff(c_grid[j - window - 1:j + 1])            # switches per step
        scale = max(abs(float(s[-1])), 1e-300)
        if free_run_error(s, a1, a2) > MODAL_RATE * scale:
            return False
        steps = end - j
        n_next = continuation(y, a1, a2, steps)
        s_next = continuation(s, a1, a2, steps)
        alpha, beta = powers(a1, a2, steps)
        ga, gb = float(alpha.sum()), float(beta.sum())
        (_, _, _, w0, z0), (_, _, _, w1, z1), (_, _, _, w2, z2) = self.states
        c = chain.cohorts[0]
        w = w2 + ga * (w2 - w1) + gb * (w1 - w0)
        z = z2 + ga * (z2 - z1) + gb * (z1 - z0)
        c.w = np.maximum(w, 0.0).astype(chain.dtype)
        c.z = np.maximum(z, 0.0).astype(chain.dtype)
        _land(chain, n_next, c_grid[j] + np.cumsum(s_next), c_grid, j)
        self.states.clear()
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

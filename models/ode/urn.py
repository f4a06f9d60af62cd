"""The urn closure: a history's red count as an exchangeable urn, the dropped entry red
w.p. ``k / H`` (docs/explanation/mean-field.md, "The urn closure"). The K-task chain
(:mod:`lmms.models.ode.tasks`) pushes its own-colour counts with it; at K = 2 the slot
closure replaced it (an urn forgets the order of the entries and switches 15-25 % less than
the ring buffers it stands for). :func:`urn_repeat` also sets the repeat probability of the
slot closure's correlated entries.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from lmms.models.ode.tables import poisson_weights


def urn_push(h: int) -> tuple[np.ndarray, np.ndarray]:
    """``A(q) = A0 + q A1``: one push into a full history of ``h`` entries holding ``k`` red
    (``new = A @ old`` over ``k``), the new entry red w.p. ``q``, the dropped one red w.p.
    ``k/h``."""
    k = np.arange(h + 1)
    a0 = np.zeros((h + 1, h + 1))
    a1 = np.zeros((h + 1, h + 1))
    # stay: (1 - k/h)(1 - q) + (k/h) q ; up (k -> k+1): (1 - k/h) q ; down: (k/h)(1 - q)
    a0[k, k] = 1.0 - k / h
    a1[k, k] = 2.0 * k / h - 1.0
    a1[k[1:], k[:-1]] = 1.0 - k[:-1] / h
    a0[k[:-1], k[1:]] = k[1:] / h
    a1[k[:-1], k[1:]] = -k[1:] / h
    return a0, a1


def clump_push(a0: np.ndarray, a1: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray]:
    """One *clump* of pushes ``G(q) = G0 + q G1``: a fresh colour (red w.p. ``q``) pushed
    ``L`` times, ``L`` geometric with mean ``1 / (1 - c)`` (``P(L = l) = (1 - c) c^(l-1)``),
    from the single push ``A(q) = a0 + q a1`` (:func:`urn_push`): ``G0 = sum_l P(l) A(0)^l``,
    ``G1 = sum_l P(l) (A(1)^l - A(0)^l)``; the tail below 1e-10 is cut."""
    up, down = a0 + a1, a0
    pu, pd = up.copy(), down.copy()
    g_up, g_down = np.zeros_like(a0), np.zeros_like(a0)
    wl, total = 1.0 - c, 0.0
    while True:
        g_up += wl * pu
        g_down += wl * pd
        total += wl
        wl *= c
        if wl < 1e-10:
            break
        pu, pd = up @ pu, down @ pd
    return g_down / total, (g_up - g_down) / total


@lru_cache(maxsize=32)
def push_poly(h: int, mu: float, c: float = 0.0) -> np.ndarray:
    """Coefficients ``C[j]`` with ``M(q) = sum_j q^j C[j]``, where ``M(q) = sum_m pi_m A(q)^m``
    is the transition matrix of Poisson(mu) pushes into a full history (:func:`urn_push`).
    With a repeat probability ``c > 0`` (task-conditional model: successive entries
    correlated) the pushes come in clumps of one colour (:func:`clump_push`),
    Poisson(``mu (1 - c)``) clumps of mean size ``1 / (1 - c)``: still ``mu`` entries per
    observation, and the variance of a long history's content grows by ``(1 + c)/(1 - c)``,
    as for the DES's chain of repeats."""
    a0, a1 = urn_push(h)
    w = poisson_weights(mu)
    if c > 0.0:
        a0, a1 = clump_push(a0, a1, c)
        w = poisson_weights(mu * (1.0 - c))
    b = [np.eye(h + 1)]                      # coefficients of A(q)^m, degree 0..m
    c = [w[0] * b[0]]
    for m in range(1, len(w)):
        nb = [a0 @ b[0]]
        nb += [a0 @ b[j] + a1 @ b[j - 1] for j in range(1, m)]
        nb.append(a1 @ b[m - 1])
        b = nb
        c.append(np.zeros((h + 1, h + 1)))
        for j in range(m + 1):
            c[j] += w[m] * b[j]
    c_arr = np.stack(c)
    c_arr.setflags(write=False)
    return c_arr


def urn_inflation(h: int, mu: float, c: float) -> float:
    """Stationary variance of a full history's red count under the clumped urn pushes of
    :func:`push_poly` (``h`` entries, ``mu`` per observation, clump parameter ``c``, red
    share 1/2), over the binomial ``h / 4`` (a check of :func:`urn_repeat`)."""
    coef = push_poly(h, mu, c)
    m = np.tensordot(0.5 ** np.arange(len(coef)), coef, 1)
    a = m - np.eye(h + 1)
    a[-1, :] = 1.0
    b = np.zeros(h + 1)
    b[-1] = 1.0
    v = np.linalg.solve(a, b)
    k = np.arange(h + 1)
    mean = float(v @ k)
    return (float(v @ (k * k)) - mean * mean) / (h / 4.0)


def urn_repeat(c: float) -> float:
    """The clump parameter the urn closure needs for a ring buffer whose entries repeat the
    one before them w.p. ``c`` (the DES's chain): ``2 c / (1 + c)``. Why: the urn drops a
    random entry rather than the oldest, so a clump's copies leave at different times and add
    less spread; with clumps of geometric size ``L`` its stationary variance is about
    ``(E[L^2]/E[L] + 1) / 2 = 1 / (1 - c')`` times binomial, the ring buffer's
    ``E[L^2]/E[L] = (1 + c)/(1 - c)`` (long histories), and the two agree for
    ``c' = 2c / (1 + c)`` (checked with :func:`urn_inflation`: within 2 % for H = 10..100)."""
    return 2.0 * c / (1.0 + c) if c > 0.0 else 0.0



"""The foraging-state transition rule of Jones & Mataric (2003), Eq. 1-2.

This is the one Python definition of the rule. The stochastic (SimPy) and macroscopic
(scipy) models call it directly; the Taichi kernels carry a line-for-line ``ti.func`` copy
(``lmms.kernels.controller.switch_probability``) that the tests check against this one on a
grid of inputs.

For a robot foraging task ``k`` (K = 2):

    P(k -> other) = (R_k - P_k) * (1 - P_k)   if R_k > P_k, else 0

where ``R_k`` is the share of entries of colour ``k`` in its robot history and ``P_k`` the
share of colour ``k`` in its puck history. With k = red this is Eq. 2 (RR, RP); with
k = green it is Eq. 1 (GR, GP). A robot with an empty puck or robot history never switches.
"""

from __future__ import annotations

import numpy as np


def switch_probability(robot_share_own, puck_share_own):
    """Probability that a robot leaves its current task after an observation.

    ``robot_share_own``: share of the robot history showing the robot's own task (0..1).
    ``puck_share_own``: share of the puck history showing the robot's own puck type (0..1).
    Scalars or broadcastable arrays; returns the same shape (float64).
    Too many robots seen on my task relative to its pucks -> leave, more so when my pucks
    are scarce.
    """
    r = np.asarray(robot_share_own, dtype=np.float64)
    p = np.asarray(puck_share_own, dtype=np.float64)
    return np.where(r > p, (r - p) * (1.0 - p), 0.0)


def switch_probability_counts(robot_own: np.ndarray, robot_len: np.ndarray,
                              puck_own: np.ndarray, puck_len: np.ndarray) -> np.ndarray:
    """The rule applied to history counts: ``*_own`` entries of the own colour out of
    ``*_len`` entries. Empty histories (length 0) give probability 0."""
    robot_own = np.asarray(robot_own, dtype=np.float64)
    puck_own = np.asarray(puck_own, dtype=np.float64)
    rl = np.asarray(robot_len, dtype=np.float64)
    pl = np.asarray(puck_len, dtype=np.float64)
    ok = (rl > 0) & (pl > 0)
    r = np.divide(robot_own, rl, out=np.zeros(np.broadcast(robot_own, rl).shape), where=rl > 0)
    p = np.divide(puck_own, pl, out=np.zeros(np.broadcast(puck_own, pl).shape), where=pl > 0)
    return np.where(ok, switch_probability(r, p), 0.0)

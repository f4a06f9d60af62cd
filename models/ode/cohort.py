"""Cohorts of the mean-field chains: the robots that joined together (the initial swarm, or
one ``add`` event) share one distribution over task and history contents and one fill level
of their histories (docs/explanation/mean-field.md, "Schedule events")."""

from __future__ import annotations

import numpy as np


class Cohort:
    """Robots that joined together (the initial swarm, or one ``add`` event): their expected
    number ``weight``, the joint mass ``w`` ``(2E, n, n)`` and slot block ``z`` ``(4E, n, H +
    1)`` of one of them on the cells ``lo .. hi - 1`` (normalised to 1 per copy).

    All robots of a cohort have seen the same expected number of entries: ``e_p`` / ``e_r``
    at step ``j_base``, growing by ``mu_p`` / ``mu_r`` per observation since; ``lp``, ``lr``
    the history lengths after the last step (``min(H, round(expected entries))``).
    """

    __slots__ = ("weight", "w", "z", "lo", "hi", "e_p", "e_r", "j_base", "lp", "lr", "n_red")

    def __init__(self, weight: float, red_share: float, j_base: int, copies: int, h: int,
                 dtype) -> None:
        self.weight = weight
        self.w = np.tile(np.array([red_share, 1.0 - red_share], dtype=dtype),
                         copies).reshape(2 * copies, 1, 1)
        self.z = np.zeros((4 * copies, 1, h + 1), dtype=dtype)   # empty histories, no red
        self.z[:, 0, h] = np.tile(self.w[:, 0, 0], 2)
        self.lo, self.hi = 0, 1
        self.e_p = self.e_r = 0.0
        self.j_base = j_base
        self.lp = self.lr = 0
        self.n_red = np.full(copies, red_share)

    @classmethod
    def of_masses(cls, weight: float, masses: np.ndarray, j_base: int, h: int, dtype
                  ) -> Cohort:
        """A cohort with empty histories and the mass ``masses`` ``(rows,)`` per task row
        (the K-task chain's)."""
        c = cls(weight, 0.0, j_base, 1, h, dtype)
        m = np.asarray(masses, dtype=dtype)
        c.w = m.reshape(len(m), 1, 1).copy()
        c.z = np.zeros((2 * len(m), 1, h + 1), dtype=dtype)
        c.z[:, 0, h] = np.tile(m, 2)
        c.n_red = np.zeros(1)
        return c

    def lengths(self, j: int, hp: int, hr: int, mu_p: float, mu_r: float) -> tuple[int, int]:
        """History lengths after step ``j``."""
        d = j - self.j_base
        return (min(hp, round(self.e_p + d * mu_p)) if self.lp < hp else hp,
                min(hr, round(self.e_r + d * mu_r)) if self.lr < hr else hr)

    def rebase(self, j: int, mu_p: float, mu_r: float) -> None:
        """The entry rates change after step ``j``: fold the entries so far into the base."""
        d = j - self.j_base
        self.e_p += d * mu_p
        self.e_r += d * mu_r
        self.j_base = j

"""Schedule events applied between physics chunks, shared by every level of model.

A :class:`~lmms.scenario.ProportionChange` at time T sets the share of each puck type.
:func:`recolour_plan` decides which pucks change colour: the fewest possible (the surplus of
each over-represented type), chosen uniformly at random among the pucks of that type, and
handed to the under-represented types in random order. Positions do not change.
"""

from __future__ import annotations

import numpy as np


def target_counts(n: int, fractions) -> np.ndarray:
    """Integer counts summing to ``n`` nearest to ``n * fractions`` (largest remainder)."""
    raw = n * np.asarray(fractions, dtype=np.float64)
    counts = np.floor(raw + 1e-9).astype(np.int64)
    rem = int(n - counts.sum())
    if rem > 0:
        order = np.argsort(-(raw - counts), kind="stable")
        counts[order[:rem]] += 1
    return counts


def recolour_plan(types: np.ndarray, fractions, rng: np.random.Generator) -> np.ndarray:
    """New type array for one environment's pucks (``types``: (P,) ints, -1 = empty slot).

    Changes exactly sum(max(0, count_k - target_k)) pucks, the minimum possible.
    """
    types = np.asarray(types).copy()
    live = np.flatnonzero(types >= 0)
    k = len(fractions)
    target = target_counts(len(live), fractions)
    have = np.bincount(types[live], minlength=k)
    freed = []
    for t in range(k):
        surplus = have[t] - target[t]
        if surplus > 0:
            idx = live[types[live] == t]
            freed.append(rng.choice(idx, size=surplus, replace=False))
    if not freed:
        return types
    freed = rng.permutation(np.concatenate(freed))
    new = np.repeat(np.arange(k), np.maximum(0, target - have))
    types[freed] = new
    return types

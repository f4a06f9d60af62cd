"""Schedule events applied between physics chunks, shared by every level of model.

A :class:`~lmms.scenario.ProportionChange` at time T sets the share of each puck type.
:func:`recolour_plan` decides which pucks change colour: the fewest possible (the surplus of
each over-represented type), chosen uniformly at random among the pucks of that type, and
handed to the under-represented types in random order. Positions do not change.

The other events (:class:`~lmms.scenario.FailRobots`, :class:`~lmms.scenario.AddRobots`,
:class:`~lmms.scenario.SetPuckCount`) keep the puck shares; :func:`shares_in_force` gives the
shares each level aims at after every event, :func:`event_rng` the random stream an event's
choices (which robots fail, where new ones go) come from.
"""

from __future__ import annotations

import numpy as np

from lmms.scenario import ProportionChange, Scenario, source_counts_in_force

#: Random-stream tags: puck recolouring (kept from the first release, so results of
#: puck_fractions schedules never change) and every other event.
RECOLOUR_TAG = 0x5245434F
EVENT_TAG = 0x45564E54


def event_rng(seed: int, run: int, event_index: int, tag: int = EVENT_TAG) -> np.random.Generator:
    """The NumPy generator for event ``event_index``'s random choices in run ``run``: a pure
    function of (seed, run, tag, event), so any level, process split or thread count draws
    the same robots and spots."""
    return np.random.default_rng([int(seed), int(run), int(tag), int(event_index)])


def source_shares_in_force(sc: Scenario) -> list[list[list[float]]]:
    """With puck sources (``pucks.sources``): each source's puck-type shares at the start
    and after each event (``len(events) + 1`` entries of one list per source). A
    :class:`~lmms.scenario.ProportionChange` naming a ``source`` sets that source's shares,
    one naming none every source's; other events keep them. Empty lists without sources."""
    srcs = sc.pucks.sources
    now = [list(map(float, src.fractions or sc.tasks.initial_puck_fractions)) for src in srcs]
    out = [[list(f) for f in now]]
    names = [src.name for src in srcs]
    for ev in sc.schedule.events:
        if isinstance(ev, ProportionChange):
            for i, name in enumerate(names):
                if ev.source is None or ev.source == name:
                    now[i] = list(map(float, ev.puck_fractions))
        out.append([list(f) for f in now])
    return out


def shares_in_force(sc: Scenario) -> list[list[float]]:
    """The puck-type shares the schedule sets, at the start and after each event
    (``len(events) + 1`` lists): a :class:`~lmms.scenario.ProportionChange` sets new ones,
    every other event keeps the previous. With puck sources: the shares of all pucks, the
    sources' shares weighted by their counts in force (:func:`source_shares_in_force`,
    :func:`lmms.scenario.source_counts_in_force`)."""
    if sc.pucks.sources:
        out = []
        for c, f in zip(source_counts_in_force(sc), source_shares_in_force(sc), strict=True):
            counts = np.asarray(c, dtype=np.float64)
            out.append(list(map(float, counts @ np.asarray(f) / counts.sum())))
        return out
    out = [list(map(float, sc.tasks.initial_puck_fractions))]
    for ev in sc.schedule.events:
        out.append(list(map(float, ev.puck_fractions)) if isinstance(ev, ProportionChange)
                   else list(out[-1]))
    return out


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

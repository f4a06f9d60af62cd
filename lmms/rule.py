"""The foraging-state transition rule: Jones & Mataric (2003), Eq. 1-2, generalised to K tasks,
task weights and other decision functions. This module is the rule registry that every level
asks; nothing else defines a rule.

The decision after an observation
---------------------------------
A robot on task ``i`` holds a robot history (``R_j``: share of its entries showing task ``j``)
and a puck history (counts ``c_j`` of puck type ``j``). With task weights ``w`` (reward or cost
of foraging each type, ``tasks.weights``, default all 1) the robot's *target share* of type
``j`` is the weighted puck-history share

    T_j = w_j c_j / sum_k w_k c_k        (= P_j, the plain puck share, for equal weights).

1. **Leave**: with probability ``f(R_i, T_i)``, ``f`` the decision function (``controller.rule``;
   default :func:`jones2003`: ``(R_i - T_i)(1 - T_i)`` if ``R_i > T_i``, else 0 - the paper's
   Eq. 1-2 with ``T = P``).
2. **Where to**: task ``j != i`` with probability proportional to its deficit
   ``max(T_j - R_j, 0)``. Since ``sum_j T_j = sum_j R_j = 1``, a robot with ``R_i > T_i``
   always has some other task in deficit (the deficits sum to at least ``R_i - T_i``); should a
   custom rule leave when no task is in deficit, the new task is uniform over the other
   ``K - 1``. With ``K = 2`` the only other task is taken and no second draw is made, so this
   is exactly the paper's rule, draw for draw.

An empty puck or robot history (or an all-zero weighted puck history) never switches.

Fixed point: the expected flow out of ``i`` vanishes when every ``R_i = T_i`` (``f(x, x) = 0``
for the built-ins), so the division of labour aims at the target division
:func:`target_division`, ``T_i = w_i P_i / sum_k w_k P_k`` of the puck shares ``P``. (Finite
histories put the settled shares a few hundredths toward the even split, as at K = 2.)

Decision functions
------------------
A decision function maps (robot share of the own task, target share of the own task), arrays
in [0, 1], to leave probabilities in [0, 1]. Built-ins (:data:`RULES`): ``"jones2003"``,
``"linear"`` (leave w.p. the surplus ``max(R - T, 0)``) and ``"threshold"`` (a steep logistic
in the surplus, half at :data:`THRESHOLD_SURPLUS`, width :data:`THRESHOLD_WIDTH`; 0 without a
surplus). :func:`register_rule` adds a Python callable under a name that
``controller.rule`` may then hold; the DES and ODE call it, the kernels tabulate it exactly on
the histories' grid of shares (:func:`share_grid`, :func:`rule_table`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from fractions import Fraction
from functools import lru_cache

import numpy as np

#: A decision function: (robot share of the own task, target share of the own task) -> leave
#: probability; numpy arrays (broadcastable) in, float64 array out.
RuleFunction = Callable[[np.ndarray, np.ndarray], np.ndarray]

#: The paper's rule, the default of ``controller.rule``.
DEFAULT_RULE = "jones2003"
#: ``"threshold"``: surplus (R - T) at which the leave probability is one half.
THRESHOLD_SURPLUS = 0.1
#: ``"threshold"``: logistic width of the step, in share units (10-90 % over ~4.4 widths).
THRESHOLD_WIDTH = 0.02


def jones2003(robot_share_own, target_share_own) -> np.ndarray:
    """Paper Eq. 1-2: ``(R - T)(1 - T)`` if ``R > T``, else 0. Too many robots seen on my task
    relative to its pucks -> leave, more so when my pucks are scarce."""
    r = np.asarray(robot_share_own, dtype=np.float64)
    p = np.asarray(target_share_own, dtype=np.float64)
    return np.where(r > p, (r - p) * (1.0 - p), 0.0)


def linear(robot_share_own, target_share_own) -> np.ndarray:
    """Leave with probability equal to the surplus ``max(R - T, 0)`` (a linear response, as
    in the threshold-free models Lerman et al. 2006 discuss)."""
    r = np.asarray(robot_share_own, dtype=np.float64)
    p = np.asarray(target_share_own, dtype=np.float64)
    return np.clip(r - p, 0.0, 1.0)


def threshold(robot_share_own, target_share_own) -> np.ndarray:
    """A steep response threshold: ``1 / (1 + exp(-(R - T - s0) / w))`` for ``R > T`` (s0 =
    :data:`THRESHOLD_SURPLUS`, w = :data:`THRESHOLD_WIDTH`), 0 otherwise. Ignores small
    surpluses (fewer, later switches) and reacts almost surely to large ones."""
    r = np.asarray(robot_share_own, dtype=np.float64)
    p = np.asarray(target_share_own, dtype=np.float64)
    x = (r - p - THRESHOLD_SURPLUS) / THRESHOLD_WIDTH
    return np.where(r > p, 1.0 / (1.0 + np.exp(-np.clip(x, -700.0, 700.0))), 0.0)


#: The decision functions by name (``controller.rule``); :func:`register_rule` adds more.
RULES: dict[str, RuleFunction] = {"jones2003": jones2003, "linear": linear,
                                  "threshold": threshold}
#: Names of the built-in rules (they cannot be replaced).
BUILTIN_RULES: tuple[str, ...] = tuple(RULES)


def register_rule(name: str, fn: RuleFunction) -> str:
    """Make ``fn`` (robot share own, target share own) -> leave probability available as
    ``controller.rule = name`` at every level; returns ``name``. The function must accept numpy
    arrays and return probabilities in [0, 1] (checked on the shares' grid when used).
    Built-in names cannot be replaced. Worker processes (the embodied runner's) receive the
    tabulated rule, not the name, so a rule registered in a script works there too."""
    if not isinstance(name, str) or not name.strip():
        raise ValueError(f"rule name must be a non-empty string, got {name!r}")
    if name in BUILTIN_RULES:
        raise ValueError(f"rule {name!r} is built in and cannot be replaced")
    if not callable(fn):
        raise TypeError(f"rule {name!r}: {fn!r} is not callable")
    RULES[name] = fn
    _table_cache.clear()
    return name


def get_rule(name: str) -> RuleFunction:
    """The decision function registered as ``name`` (ValueError naming the known ones)."""
    fn = RULES.get(name)
    if fn is None:
        raise ValueError(f"controller.rule = {name!r}: unknown rule; known: "
                         f"{', '.join(map(repr, RULES))} (lmms.rule.register_rule adds one)")
    return fn


def is_uniform(weights: Sequence[float] | None) -> bool:
    """True when every weight equals the first (the plain puck shares are the target)."""
    return weights is None or len(set(float(w) for w in weights)) <= 1



def kernel_refusal(rule: str, weights: Sequence[float], k: int) -> str | None:
    """Why the embodied kernels cannot run decision rule ``rule`` with task ``weights`` and
    ``k`` tasks, or None when they can: they look a tabulated (non-default) rule up by the
    own type's count, which fixes the weighted target share only when there is one other
    type. The DES and ODE levels take any combination. (One message for the kernels' own
    check and the up-front one, :func:`lmms.resources.check_kernel_rule`.)"""
    if rule == DEFAULT_RULE or is_uniform(weights) or k == 2:
        return None
    return (f"controller.rule = {rule!r} with tasks.weights = {[float(w) for w in weights]!r} "
            f"and {k} tasks: the embodied kernels tabulate a rule on the own type's count, "
            "which decides the weighted target share only for K = 2 (use the default rule "
            f"{DEFAULT_RULE!r}, equal weights, or the DES / ODE levels)")

def target_division(puck_shares: Sequence[float], weights: Sequence[float] | None = None
                    ) -> list[float]:
    """The division of labour the rule aims at: ``T_i = w_i P_i / sum_k w_k P_k`` for puck
    shares ``P`` and weights ``w`` (default all 1: ``T = P``, returned unchanged). Shares that
    weigh nothing in total give ``P`` back."""
    p = [float(x) for x in puck_shares]
    if is_uniform(weights):
        return p
    w = [float(x) for x in weights]
    tot = sum(wi * pi for wi, pi in zip(w, p, strict=True))
    if tot <= 0:
        return p
    return [wi * pi / tot for wi, pi in zip(w, p, strict=True)]


# --------------------------------------------------------------------------------------------
# the rule on history counts


def switch_probability(robot_share_own, puck_share_own, rule: str = DEFAULT_RULE):
    """Probability that a robot leaves its task, from the own-task shares (0..1; scalars or
    broadcastable arrays, float64 out): the decision function ``rule`` (default the paper's)."""
    fn = jones2003 if rule == DEFAULT_RULE else get_rule(rule)
    return np.asarray(fn(robot_share_own, puck_share_own), dtype=np.float64)


def own_target_share(puck_own, puck_len, own_weight: float = 1.0, other_weight: float = 1.0):
    """Target share of the own type from ``puck_own`` of ``puck_len`` entries, the others all
    weighing ``other_weight`` (exact for K = 2, or equal weights):
    ``w c / (w c + w' (L - c))``; ``c / L`` exactly for equal weights; 0 for an empty or
    weightless history."""
    c = np.asarray(puck_own, dtype=np.float64)
    ln = np.asarray(puck_len, dtype=np.float64)
    if own_weight == other_weight:
        return np.divide(c, ln, out=np.zeros(np.broadcast(c, ln).shape), where=ln > 0)
    num = own_weight * c
    den = num + other_weight * (ln - c)
    return np.divide(num, den, out=np.zeros(np.broadcast(num, den).shape), where=den > 0)


def switch_probability_counts(robot_own: np.ndarray, robot_len: np.ndarray,
                              puck_own: np.ndarray, puck_len: np.ndarray, *,
                              rule: str = DEFAULT_RULE, own_weight: float = 1.0,
                              other_weight: float = 1.0) -> np.ndarray:
    """The leave probability on history counts: ``*_own`` entries of the own colour out of
    ``*_len`` entries; the puck history weighed with ``own_weight`` for the own type and
    ``other_weight`` for every other (K = 2, or equal weights). Empty histories (length 0)
    give probability 0."""
    robot_own = np.asarray(robot_own, dtype=np.float64)
    rl = np.asarray(robot_len, dtype=np.float64)
    pl = np.asarray(puck_len, dtype=np.float64)
    ok = (rl > 0) & (pl > 0)
    r = np.divide(robot_own, rl, out=np.zeros(np.broadcast(robot_own, rl).shape), where=rl > 0)
    p = own_target_share(puck_own, pl, own_weight, other_weight)
    prob = switch_probability(r, p) if rule == DEFAULT_RULE else switch_probability(r, p, rule)
    return np.where(ok, prob, 0.0)


def weighted_shares(counts: np.ndarray, weights: Sequence[float] | None = None) -> np.ndarray:
    """Target shares ``T_j = w_j c_j / sum_k w_k c_k`` of count vectors ``counts (..., K)``
    (all 0 where the weighted total is 0)."""
    c = np.asarray(counts, dtype=np.float64)
    if weights is not None and not is_uniform(weights):
        c = c * np.asarray(weights, dtype=np.float64)
    tot = c.sum(axis=-1, keepdims=True)
    return np.divide(c, tot, out=np.zeros(c.shape), where=tot > 0)


def destination_probabilities(robot_shares: np.ndarray, target_shares: np.ndarray,
                              task: int) -> np.ndarray:
    """Where a robot leaving ``task`` goes: ``(K,)`` probabilities proportional to the deficits
    ``max(T_j - R_j, 0)`` of the other tasks, uniform over them when none is in deficit; 0 for
    ``task`` itself."""
    r = np.asarray(robot_shares, dtype=np.float64)
    t = np.asarray(target_shares, dtype=np.float64)
    d = np.maximum(t - r, 0.0)
    d[task] = 0.0
    tot = d.sum()
    if tot > 0:
        return d / tot
    out = np.full(len(r), 1.0 / (len(r) - 1))
    out[task] = 0.0
    return out


def decision(robot_counts: np.ndarray, puck_counts: np.ndarray, task: int, *,
             rule: str = DEFAULT_RULE, weights: Sequence[float] | None = None
             ) -> tuple[float, np.ndarray | None]:
    """The whole decision for one robot on ``task`` with history count vectors
    ``robot_counts`` and ``puck_counts`` (K each): ``(leave probability, destination
    probabilities or None when it cannot leave)``."""
    rc = np.asarray(robot_counts, dtype=np.float64)
    lr = rc.sum()
    t = weighted_shares(puck_counts, weights)
    if lr <= 0 or t.sum() <= 0:
        return 0.0, None
    r = rc / lr
    p = float(switch_probability(r[task], t[task], rule))
    if p <= 0.0:
        return 0.0, None
    return p, destination_probabilities(r, t, task)


# --------------------------------------------------------------------------------------------
# tabulation for the kernels


@lru_cache(maxsize=16)
def share_grid(h: int) -> tuple[np.ndarray, np.ndarray]:
    """Every share a history of at most ``h`` entries can show, and where each count lands:
    ``(values, index)``, ``values`` the sorted distinct fractions ``k / l`` (``0 <= k <= l``,
    ``1 <= l <= h``; the Farey sequence of order ``h``) and ``index[l, k]`` (``(h+1, h+1)``,
    int32) the position of ``k / l`` in it (-1 where ``k > l`` or ``l = 0``). A rule of two
    shares tabulated on these values is exact for every count the histories can hold."""
    fr = sorted({Fraction(k, ln) for ln in range(1, h + 1) for k in range(ln + 1)})
    pos = {f: i for i, f in enumerate(fr)}
    index = np.full((h + 1, h + 1), -1, dtype=np.int32)
    for ln in range(1, h + 1):
        for k in range(ln + 1):
            index[ln, k] = pos[Fraction(k, ln)]
    values = np.array([float(f) for f in fr])
    for a in (values, index):
        a.setflags(write=False)
    return values, index


_table_cache: dict[tuple, np.ndarray] = {}


def rule_table(rule: str, hr: int, hp: int, weights: Sequence[float] | None = None
               ) -> np.ndarray:
    """Leave probabilities of ``rule`` on the share grids (:func:`share_grid`) of the robot
    history (``hr``) and the puck history (``hp``): ``(S, |grid_r|, |grid_p|)`` float64, ``S``
    = 1 for equal weights (the own target share is the puck-history share) or ``K`` = 2 rows,
    one per own task, whose target share weighs the two types. Checked to be probabilities."""
    w = None if is_uniform(weights) else tuple(float(x) for x in weights)
    key = (rule, hr, hp, w)
    tab = _table_cache.get(key)
    if tab is not None:
        return tab
    rv, _ = share_grid(hr)
    pv, _ = share_grid(hp)
    r = rv[:, None]
    if w is None:
        rows = [switch_probability(r, pv[None, :], rule)]
    else:
        if len(w) != 2:
            raise ValueError("a tabulated rule with unequal tasks.weights needs K = 2 (the "
                             "target share then depends on the own type's count alone)")
        rows = []
        for s in range(2):
            ws, wo = w[s], w[1 - s]
            t = ws * pv / (ws * pv + wo * (1.0 - pv))
            rows.append(switch_probability(r, np.where(pv > 0, t, 0.0)[None, :], rule))
    tab = np.stack([np.broadcast_to(x, (len(rv), len(pv))) for x in rows]).astype(np.float64)
    if not np.all(np.isfinite(tab)) or tab.min() < 0.0 or tab.max() > 1.0:
        raise ValueError(f"controller.rule = {rule!r}: must give probabilities in [0, 1] on "
                         f"every share, got values in [{np.nanmin(tab)!r}, {np.nanmax(tab)!r}]")
    tab.setflags(write=False)
    _table_cache[key] = tab
    return tab

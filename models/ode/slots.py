"""The slot closure: one robot's ring-buffer histories carried as a mass and the expected
colour of every slot per (row, red count) cell (docs/explanation/mean-field.md, "The slot
closure").

A *block* ``z`` ``(R, n, H + 1)`` holds, for ``R`` rows (a task of one copy of the chain and
one of its two histories) and the ``n`` cells ``k = lo .. lo + n - 1`` of a red count,
``z[r, k, i] = E[slot i red; row r, count k]`` for the slots ``i < H`` (slot 0 the newest)
and the mass ``z[r, k, H]`` of the cell. One push into a full ring buffer of ``h`` entries
drops slot ``h - 1`` (red w.p. ``d = z[., h - 1] / mass``), shifts the others, conditions
them on the dropped colour (means ``m_i + (d - x) delta_i``, ``delta_i = m_i (1 - m_i) /
sum_j m_j (1 - m_j)``) and adds the new entry (red w.p. ``q``). The red count moves by the
tridiagonal transition ``k -> k + 1`` (red in, green out), ``k -> k - 1`` (green in, red out)
whose coefficients :func:`push` returns, so that the caller moves the joint mass of the two
histories with them (both histories of all rows go through one call: the cost of a step is a
fixed number of array operations, whatever the number of rows).

The Poisson(``mu``) pushes of one observation are ``K = ceil(mu)`` sub-steps of none, one or
two successive pushes (:func:`substep_weights`): the count's mean and the probability of no
push are exact, its variance is ~0.8 ``mu``.
"""

from __future__ import annotations

import math

import numpy as np

from lmms.models.ode.tables import binom_pmf

#: The most entries one sub-step pushes on average.
SUB_MEAN = 1.0
#: Windows of at most this many cells move their joint mass with dense step operators (one
#: matrix product per push); wider ones with tridiagonal sweeps (fewer operations per cell).
DENSE_MAX = 40


def substeps(mu: float) -> int:
    """Sub-steps ``K`` for ``mu`` entries per observation: the fewest with ``mu / K`` at most
    :data:`SUB_MEAN` (at least 1)."""
    return max(int(math.ceil(mu / SUB_MEAN - 1e-9)), 1)


def substep_weights(mu: np.ndarray, k_max: int) -> np.ndarray:
    """``(k_max, 3, R)``: per sub-step and row the weights of no push, one push and two
    successive pushes. A row with ``mu`` entries per observation takes ``K =``
    :func:`substeps` sub-steps of mean ``lam = mu / K``: no push w.p. ``exp(-lam)`` (as
    Poisson), two w.p. ``lam - (1 - exp(-lam))`` (so that the mean is ``lam``), else one;
    its sub-steps past ``K`` push nothing (weights ``1, 0, 0``)."""
    mu = np.asarray(mu, dtype=np.float64)
    out = np.zeros((k_max, 3, len(mu)))
    out[:, 0, :] = 1.0
    for r, x in enumerate(mu):
        k = substeps(float(x))
        lam = x / k
        p0 = math.exp(-lam)
        p2 = lam - (1.0 - p0) if lam > 0 else 0.0
        out[:k, :, r] = (p0, 1.0 - p0 - p2, p2)
    return out


class Bounds:
    """Per-row constants of a block on the cells ``lo .. lo + n - 1`` for history lengths
    ``h`` ``(R,)`` in a block of ``slots`` slots (default ``max(h)``): the bounds of the
    dropped entry's red probability (a full history of ``k`` red must drop red where ``k =
    h``, cannot where ``k = 0``), the index of the oldest slot, and, where a row's length is
    below the block's, the mask of the slots a push keeps."""

    def __init__(self, lo: int, n: int, h: np.ndarray, dtype, slots: int | None = None
                 ) -> None:
        h = np.asarray(h)
        kk = (lo + np.arange(n, dtype=dtype))[None, :]
        self.d_lo = np.maximum(kk - (h[:, None] - 1), 0.0).astype(dtype)
        self.d_hi = np.broadcast_to(np.minimum(kk, 1.0), self.d_lo.shape).astype(dtype)
        self.slots = int(np.max(h)) if slots is None else int(slots)   # the block's slots
        self.uniform = bool(np.all(h == self.slots))
        self.tiny = np.finfo(dtype).tiny
        #: a slot profile's sum as a matrix-vector product (a BLAS call: 2-4x faster than a
        #: reduction over the short last axis)
        self.ones = np.ones(self.slots, dtype=dtype)
        self.oldest = (h - 1)[:, None, None]
        # slots 0 .. h - 2 are kept (shifted to 1 .. h - 1); slot h - 1 and beyond are not
        self.keep = None if self.uniform else (
            np.arange(self.slots - 1)[None, None, :] < (h - 1)[:, None, None]).astype(dtype)


def push(z: np.ndarray, b: Bounds, q: np.ndarray, rep: np.ndarray | None
         ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """One push into the full ring buffers of block ``z`` ``(R, n, H + 1)`` (module
    docstring) with a fresh entry red w.p. ``q`` ``(R, 1)``; with ``rep`` ``(R, 1)`` the
    entry repeats the newest slot's colour w.p. ``rep`` instead (task-conditional model).

    Returns the block after the push and the count's transition coefficients ``(stay, up,
    down)`` ``(R, n)`` (mass at ``k`` stays, moves to ``k + 1``, to ``k - 1``; mass moved past
    the window is dropped, the caller pads it), which move the joint mass with it.

    The kept slots after a green drop are ``x_g = rest + d u`` and after a red one ``x_g -
    u`` (``u`` the conditioning term: the kept slots' mass moved per unit of dropped colour);
    the mass moving up (red in, green out) carries ``P = up x_g``, the mass moving down
    ``Q = down (x_g - u)``, the mass staying the rest, so that the kept slots of cell ``k``
    become ``rest - P - Q + P[k - 1] + Q[k + 1]`` (the transition's own sweep and the red
    drop's correction in one: ``stay = 1 - up - down`` and ``qd + down = d``).
    """
    hh = z.shape[2] - 1
    m = z[:, :, hh]
    msafe = np.maximum(m, 1e-30)
    last = z[:, :, hh - 1] if b.uniform else np.take_along_axis(z, b.oldest, 2)[:, :, 0]
    d = last / msafe
    np.maximum(d, b.d_lo, out=d)
    np.minimum(d, b.d_hi, out=d)
    if rep is not None:
        qz = z[:, :, 0] / msafe
        np.maximum(qz, 0.0, out=qz)
        np.minimum(qz, 1.0, out=qz)
        qz *= rep
        qz += (1.0 - rep) * q
    else:
        qz = q
    qd = qz * d
    up = qz - qd
    dn = d - qd
    st = 1.0 - up - dn
    # the kept slots 0 .. h - 2 and, in the dropped slot's place, the mass: it moves with the
    # transition as a slot that no drop conditions (its variance term is (m - m) m = 0), so
    # that one pass moves the slots and the mass column
    rest = z[:, :, :hh].copy()
    rest[:, :, hh - 1] = m
    if b.keep is not None:
        rest[:, :, :hh - 1] *= b.keep
    # u_i = m v_i / sum_j v_j with v_i = m_i (1 - m_i), m_i = rest_i / m the slot means
    # clipped to [0, 1]: rest_i (m - rest_i) is m^2 v_i, and negative exactly where the
    # clip would make v_i zero
    u = np.subtract(m[:, :, None], rest)
    u *= rest
    np.maximum(u, 0.0, out=u)
    s = np.matmul(u, b.ones)
    np.maximum(s, b.tiny, out=s)
    u *= (m / s)[:, :, None]
    xg = u * d[:, :, None]
    xg += rest                                        # kept slots after a green drop
    qv = np.subtract(xg, u, out=u)                    # ... after a red drop
    qv *= dn[:, :, None]                              # Q: carried down
    xg *= up[:, :, None]                              # P: carried up
    out = np.empty_like(z)
    o = out[:, :, 1:]                                 # slots 1 .. h - 1 and the mass
    np.subtract(rest, xg, out=o)
    o -= qv
    o[:, 1:] += xg[:, :-1]
    o[:, :-1] += qv[:, 1:]
    np.multiply(qd, m, out=out[:, :, 0])              # slot 0: red in, red or green out
    out[:, 1:, 0] += xg[:, :-1, hh - 1]
    return out, (st, up, dn)


def tri(x: np.ndarray, coef: tuple[np.ndarray, np.ndarray, np.ndarray], axis: int
        ) -> np.ndarray:
    """The transition with coefficients ``coef`` (:func:`push`) applied to ``x`` along its
    cell ``axis`` (1 or 2 of a 3-d array whose axis 0 is the row)."""
    st, up, dn = coef
    if axis == 1:
        out = st[:, :, None] * x
        out[:, 1:] += up[:, :-1, None] * x[:, :-1]
        out[:, :-1] += dn[:, 1:, None] * x[:, 1:]
    else:
        out = st[:, None, :] * x
        out[:, :, 1:] += up[:, None, :-1] * x[:, :, :-1]
        out[:, :, :-1] += dn[:, None, 1:] * x[:, :, 1:]
    return out


def dense(coef: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    """The transition with coefficients ``coef`` as matrices ``T`` ``(R, n, n)``, ``new = T @
    old`` over the cells (the diagonal, the sub-diagonal ``k + 1, k`` and the
    super-diagonal ``k - 1, k`` of each, as strided slices of the flat matrix)."""
    st, up, dn = coef
    r, n = st.shape
    t = np.zeros((r, n * n), dtype=st.dtype)
    t[:, ::n + 1] = st
    t[:, n::n + 1] = up[:, :-1]
    t[:, 1::n + 1] = dn[:, 1:]
    return t.reshape(r, n, n)


def fill(z: np.ndarray, count: int, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``count`` pushes into ring buffers that do not drop yet (all rows of ``z`` gain
    ``count`` entries): ``k -> k + Bin(count, q_r)`` per row; the slots move ``count``
    places older and the new slots ``0 .. count - 1`` hold ``i / count`` of the mass that
    got ``i`` red. ``z`` must have ``count`` spare cells at the top and its last ``count``
    slots empty. Returns the block and the transition matrices ``(R, n, n)`` (for the joint
    mass)."""
    r, n, hp1 = z.shape
    hh = hp1 - 1
    pmf = np.stack([binom_pmf(count, float(x)) for x in np.ravel(q)])        # (R, count + 1)
    f = np.zeros((r, n, n))
    g = np.zeros((r, n, n))
    k = np.arange(n)
    for i in range(count + 1):
        f[:, k[i:], k[:n - i]] = pmf[:, i:i + 1]
        g[:, k[i:], k[:n - i]] = pmf[:, i:i + 1] * (i / count)
    f = f.astype(z.dtype)
    g = g.astype(z.dtype)
    out = np.zeros_like(z)
    out[:, :, count:hh] = np.matmul(f, z[:, :, :hh - count])
    out[:, :, :count] = np.matmul(g, z[:, :, hh:hh + 1])
    out[:, :, hh] = np.matmul(f, z[:, :, hh:hh + 1])[:, :, 0]
    return out, f


def observe(z: np.ndarray, lo: int, h: int, q: np.ndarray, mu: np.ndarray,
            rep: np.ndarray | None = None) -> np.ndarray:
    """One observation's pushes into the full ring buffers (``h`` entries) of block ``z``
    on the cells ``lo ..``, without a joint mass: per row ``r`` Poisson(``mu_r``) entries red
    w.p. ``q_r`` as :func:`substeps` sub-steps (module docstring). Returns the block."""
    mu = np.asarray(mu, dtype=np.float64)
    r = z.shape[0]
    b = Bounds(lo, z.shape[1], np.full(r, h), z.dtype)
    qq = np.asarray(q, dtype=z.dtype).reshape(r, 1)
    k = max(substeps(float(mu.max())), 1)
    wts = substep_weights(mu, k).astype(z.dtype)[:, :, :, None, None]
    for i in range(k):
        z1 = push(z, b, qq, rep)[0]
        z2 = push(z1, b, qq, rep)[0]
        z = wts[i, 0] * z + wts[i, 1] * z1 + wts[i, 2] * z2
    return z

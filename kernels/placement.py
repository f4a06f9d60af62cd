"""Initial placement of robots and pucks (NumPy, at reset only).

Robots are non-overlapping discs inside the wall; pucks are uniform on the free floor, clear
of the robots and of each other. Every draw comes from a NumPy generator keyed by (seed, run
id, purpose), so a reset is reproducible and independent of the other environments.
"""

import math

import numpy as np

from lmms import arena
from lmms.schedule import target_counts

#: ``what`` keys of :func:`placement_rng`
ROBOTS = 1
PUCKS = 2


def placement_rng(seed: int, run: int, what: int) -> np.random.Generator:
    """The generator for one environment's placement of ``what`` (ROBOTS or PUCKS)."""
    return np.random.default_rng([int(seed), int(run), 0x504C4143, what])


def split_types(n: int, fractions) -> np.ndarray:
    """Types for n entities: the first round(f_0 n) get type 0, and so on (largest remainder
    rounding so the counts add up to n)."""
    counts = target_counts(n, fractions)
    return np.repeat(np.arange(len(counts), dtype=np.int32), counts)


def uniform_disc(g: np.random.Generator, n: int, radius: float):
    """n points uniform in the disc of ``radius`` (m) around the origin: (x, y) arrays."""
    r = radius * np.sqrt(g.random(n))
    a = g.uniform(0.0, 2.0 * math.pi, n)
    return r * np.cos(a), r * np.sin(a)


class Region:
    """Free floor of an arena with walls or obstacles (:mod:`lmms.arena`): candidates are
    drawn uniformly in the disc of ``radius`` (a circular arena) or in the floor's bounding
    box, and kept where every wall and obstacle surface is at least ``clear`` m away."""

    def __init__(self, geom, clear: float, radius: float | None = None):
        self.geom = geom
        self.clear = float(clear)
        self.radius = radius

    def sample(self, g: np.random.Generator, n: int):
        """n candidate points (x, y arrays)."""
        if self.radius is not None:
            return uniform_disc(g, n, self.radius)
        return arena.sample_box(self.geom, g, n)

    def free(self, x, y) -> np.ndarray:
        """Which candidates lie on the free floor at the clearance."""
        return arena.free_mask(self.geom, x, y, self.clear)


def place_discs(g: np.random.Generator, n: int, radius: float, body_r: float,
                region: Region | None = None):
    """n non-overlapping discs of radius ``body_r``, uniformly inside a disc of ``radius``
    (or on ``region``'s free floor)."""
    return random_sequential_adsorption(g, n, radius, 2.0 * body_r, (), region)


def place_free(g: np.random.Generator, n: int, radius: float, ox, oy, clear: float,
               self_clear: float = 0.0, more=(), region: Region | None = None):
    """n uniform points in a disc (or on ``region``'s free floor), each at least ``clear``
    from every (ox, oy) and ``self_clear`` from each other; ``more``: further
    (ox, oy, clear) obstacle sets."""
    return random_sequential_adsorption(
        g, n, radius, self_clear, ((np.asarray(ox), np.asarray(oy), clear), *more), region)


def random_sequential_adsorption(g, n, radius, d_self, obstacles, region=None):
    """Random sequential adsorption in batches: candidates uniform in the disc (or drawn and
    filtered by ``region``), kept if at least ``d_self`` from every point kept before (and
    earlier in their batch) and at least ``d`` from every point of each obstacle set
    (ox, oy, d) in ``obstacles``. O(n log n) with k-d trees."""
    from scipy.spatial import cKDTree

    others = [(cKDTree(np.column_stack([ox, oy])), d) for ox, oy, d in obstacles
              if len(ox) and d > 0]
    xs = np.empty(0)
    ys = np.empty(0)
    # The points kept so far are indexed in two trees: ``old`` over the first ``n_old`` and a
    # small one over the rest, rebuilt each batch; ``old`` is rebuilt only when the rest
    # outgrows a quarter of it. A candidate is tested against both, which is the same test
    # as against one tree over all (no kept point within d_self), so the placement is
    # unchanged; rebuilding one tree over every kept point each batch took ~60 % of placing
    # 2.5 million pucks (14 s).
    old = None
    n_old = 0
    tries = 0
    while len(xs) < n:
        need = n - len(xs)
        batch = max(64, min(2 * need, 200_000))
        tries += batch
        if tries > 200 * n + 10_000:
            raise RuntimeError(f"could not place {n} discs without overlap (arena too full)")
        if region is None:
            cx, cy = uniform_disc(g, batch, radius)
        else:
            cx, cy = region.sample(g, batch)
        # large batches query on every core (each point's answer is independent of the split)
        workers = -1 if batch >= 50_000 else 1
        pts = np.column_stack([cx, cy])
        ok = np.ones(batch, dtype=bool) if region is None else region.free(cx, cy)
        for tree, d_other in others:
            ok &= np.isinf(tree.query(pts, distance_upper_bound=d_other, workers=workers)[0])
        if d_self > 0 and len(xs):
            if 4 * (len(xs) - n_old) > n_old:
                old = cKDTree(np.column_stack([xs, ys]))
                n_old = len(xs)
            ok &= np.isinf(old.query(pts, distance_upper_bound=d_self, workers=workers)[0])
            if len(xs) > n_old:
                recent = cKDTree(np.column_stack([xs[n_old:], ys[n_old:]]))
                ok &= np.isinf(recent.query(pts, distance_upper_bound=d_self, workers=workers)[0])
        if d_self > 0:
            # within the batch, a candidate loses to any earlier candidate too close to it
            for a, b in sorted(cKDTree(pts).query_pairs(d_self)):
                if ok[a]:
                    ok[b] = False
        idx = np.flatnonzero(ok)[:need]
        xs = np.concatenate([xs, cx[idx]])
        ys = np.concatenate([ys, cy[idx]])
    return xs, ys

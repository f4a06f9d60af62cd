"""Arena geometry as data: the scenario's ``[arena]`` turned into wall capsules and a grid.

Every arena is a set of *capsules* (a segment with a radius: a wall of some thickness, a disc
obstacle is a capsule of zero length) plus, for the paper's default, a circular outer wall. A
closed boundary (a rectangle or polygon arena's outline, a rectangle obstacle's outline) is a
chain of zero-radius capsules whose edges also flag *parity*: a point is inside such a region
when a ray from it crosses an odd number of its edges, which is how the floor inside a polygon
arena and the solid inside a rectangle obstacle are told apart.

The kernels read this as data (:mod:`lmms.kernels.walls`): the capsules, and a uniform grid of
cells each listing the capsules within reach of it (the largest query radius: sonar reach,
collision reach, puck clearance), so a point query scans one cell and the number of obstacles
does not add to a robot-tick's cost. Each cell also holds a reference point whose floor/solid
status the host computed exactly; a kernel finds a point's status from it by counting the
parity edges that the short segment between them crosses (all of them are in the cell's list).

A floor plan image (``shape = "map"``) becomes the same data: the boundary of its light
pixels, pixel sides merged into runs (:func:`map_edges`), as zero-radius parity capsules.
Puck sources (``[[pucks.sources]]``) are regions the respawn draws from
(:class:`SourceRegion`: a disc, a parallelogram, or a polygon's bounding box filtered by the
even-odd rule), six numbers and a few edges each in the kernels' source fields.

Plain Python and NumPy (no Taichi; matplotlib only to read a floor plan): :mod:`lmms.scenario`
validates with it, the kernels and the memory guard size their fields from it,
:mod:`lmms.render` draws it.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import asdict, dataclass

import numpy as np

#: arena shapes ("map": a floor plan from an image, ``arena.map``)
SHAPES = ("circle", "rectangle", "polygon", "map")
#: a floor plan's pixel is a wall when its luminance (0 black .. 1 white) is below this, it
#: is opaque (alpha above it) and grey (not coloured)
MAP_DARK = 0.5
#: a floor plan's pixel is coloured (floor, whatever its luminance: it marks a region, a puck
#: source by colour) when its channels spread more than this (0 .. 1)
MAP_COLOURED = 0.2
#: obstacle kinds
OBSTACLE_KINDS = ("disc", "rectangle", "wall")
#: the wall grid has at most about this many cells (coarser cells above)
MAX_CELLS = 1 << 20
#: a floor plan may have at most this many wall edges (merged pixel runs)
MAX_MAP_EDGES = 50_000
#: distances below this (m) count as touching in the host-side checks
EPS = 1e-9


@dataclass(frozen=True)
class Geometry:
    """One arena as capsules (host side, float64).

    ``caps``: (C, 5) rows ax, ay, bx, by, radius (m); ``parity``: (C,) 1 where the capsule is
    an edge of a closed boundary (arena outline, rectangle obstacle); ``circle``: the radius
    of the circular outer wall (m), or None for a rectangle or polygon arena; ``bound``: the
    radius of a disc around the origin holding the whole arena (m; the grids' extent);
    ``bbox``: (x0, y0, x1, y1) of the floor (m); ``area``: the floor's area without the
    obstacles' (m^2; obstacles assumed not to overlap, as validation demands of rectangles);
    ``outline``: the arena outline's vertices ((n, 2), empty for a circle), for drawing."""

    caps: np.ndarray
    parity: np.ndarray
    circle: float | None
    bound: float
    bbox: tuple[float, float, float, float]
    area: float
    outline: np.ndarray

    @property
    def walls(self) -> bool:
        """Is there anything beyond the paper's empty circle (a code switch of the kernels)?"""
        return len(self.caps) > 0


def rect_corners(cx: float, cy: float, w: float, h: float, angle_deg: float) -> np.ndarray:
    """(4, 2) corners, m, of a ``w`` x ``h`` rectangle centred at (cx, cy), turned by
    ``angle_deg`` counter-clockwise (in order, counter-clockwise)."""
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    loc = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
    return np.column_stack([cx + loc[:, 0] * c - loc[:, 1] * s,
                            cy + loc[:, 0] * s + loc[:, 1] * c])


def _edges(vertices: np.ndarray) -> np.ndarray:
    """(n, 4) edges ax, ay, bx, by of a closed polygon."""
    v = np.asarray(vertices, dtype=float)
    return np.column_stack([v, np.roll(v, -1, axis=0)])


def _shoelace(v: np.ndarray) -> float:
    x, y = v[:, 0], v[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


class MapError(ValueError):
    """A floor plan image that cannot be read or holds no floor (the message says why)."""


def read_map(path: str) -> np.ndarray:
    """The floor plan image at ``path`` as a (rows, columns) bool array, True where a pixel
    is a wall (dark: luminance below :data:`MAP_DARK`, opaque, and grey: channels spread at
    most :data:`MAP_COLOURED`); row 0 is the image's top. Read with matplotlib (imported
    here only: the package does not need it otherwise). Raises :class:`MapError` for a
    missing or unreadable file."""
    rgb, lum, alpha = _map_pixels(path)
    coloured = rgb.max(axis=-1) - rgb.min(axis=-1) > MAP_COLOURED
    return (lum < MAP_DARK) & (alpha > MAP_DARK) & ~coloured


def map_colour_mask(path: str, colour) -> np.ndarray:
    """(rows, columns) bool array of the floor plan's opaque pixels of ``colour`` (an RGB
    triple in 0..1, compared at 8 bits a channel): a puck source by colour
    (``pucks.sources[i].colour``)."""
    rgb, _, alpha = _map_pixels(path)
    want = np.round(np.asarray(colour, dtype=float)[:3] * 255.0)
    return (np.round(rgb * 255.0) == want).all(axis=-1) & (alpha > MAP_DARK)


def map_colours(path: str) -> list[str]:
    """The distinct colours (``#rrggbb``) of the floor plan's coloured opaque pixels, most
    frequent first: what a source by colour may name."""
    rgb, _, alpha = _map_pixels(path)
    coloured = (rgb.max(axis=-1) - rgb.min(axis=-1) > MAP_COLOURED) & (alpha > MAP_DARK)
    px = np.round(rgb[coloured] * 255.0).astype(int)
    if not len(px):
        return []
    vals, counts = np.unique(px, axis=0, return_counts=True)
    return ["#{:02x}{:02x}{:02x}".format(*v) for v in vals[np.argsort(-counts, kind="stable")]]


def _map_pixels(path: str):
    """(rgb (rows, cols, 3), luminance, alpha) of the image at ``path``, 0..1 floats (read
    once per file version)."""
    import os

    try:
        st = os.stat(path)
    except OSError as err:
        raise MapError(f"cannot be read: {err.strerror or err}") from None
    return _read_map(os.fspath(path), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=8)
def _read_map(path: str, mtime_ns: int, size: int):
    """:func:`_map_pixels`, cached by the file's path, time and size."""
    import matplotlib.image

    try:
        img = np.asarray(matplotlib.image.imread(path))
    except FileNotFoundError:
        raise MapError(f"cannot be read: no such file {path!r}") from None
    except Exception as err:  # PIL / matplotlib raise many kinds for a bad image
        raise MapError(f"cannot be read as an image: {type(err).__name__}: {err}") from None
    if img.dtype.kind in "ui":
        img = img.astype(float) / float(np.iinfo(img.dtype).max)
    img = img.astype(float)
    if img.ndim == 2:
        lum, alpha = img, np.ones_like(img)
    elif img.ndim == 3 and img.shape[2] in (1, 2, 3, 4):
        c = img.shape[2]
        rgb = img[..., :3] if c >= 3 else np.repeat(img[..., :1], 3, axis=2)
        lum = rgb @ np.array([0.299, 0.587, 0.114])
        alpha = img[..., c - 1] if c in (2, 4) else np.ones(img.shape[:2])
    else:
        raise MapError(f"is not a grey or colour image (array of shape {img.shape})")
    if img.ndim == 2:
        rgb = np.repeat(img[..., None], 3, axis=2)
    for a in (rgb, lum, alpha):
        a.setflags(write=False)  # shared by every caller of the cache
    return rgb, lum, alpha


def map_edges(wall: np.ndarray, res: float) -> np.ndarray:
    """The boundary of a floor plan's floor (its light pixels, ``~wall``) as (n, 4)
    segments ax, ay, bx, by (m): every pixel side between a floor pixel and a wall pixel or
    the image's border, runs along a row or column merged into one segment. The image is
    centred on the origin, ``res`` m a pixel, row 0 at the top (largest y). A point is on the
    floor exactly when a ray from it crosses an odd number of them (the even-odd rule)."""
    floor = np.pad(~np.asarray(wall, dtype=bool), 1, constant_values=False)
    rows, cols = wall.shape
    out = []

    def runs(flags):
        # (start, end) index pairs of the True runs of a 1-D bool array
        d = np.diff(np.concatenate([[0], flags.astype(np.int8), [0]]))
        return zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True)

    x0, y0 = -0.5 * cols * res, 0.5 * rows * res
    # horizontal sides: between padded rows j and j + 1 (image row j - 1 and j)
    hz = floor[:-1, 1:-1] != floor[1:, 1:-1]
    for j in range(rows + 1):
        y = y0 - j * res
        for a, b in runs(hz[j]):
            out.append((x0 + a * res, y, x0 + b * res, y))
    vt = floor[1:-1, :-1] != floor[1:-1, 1:]
    for i in range(cols + 1):
        x = x0 + i * res
        for a, b in runs(vt[:, i]):
            out.append((x, y0 - a * res, x, y0 - b * res))
    return np.asarray(out, dtype=float).reshape(-1, 4)


def outline_of(arena) -> np.ndarray:
    """The arena outline's vertices ((n, 2), m), empty for the circle; a floor plan's: the
    image's rectangle."""
    if arena.shape == "map":
        rows, cols = read_map(arena.map).shape
        return rect_corners(0.0, 0.0, cols * float(arena.map_resolution),
                            rows * float(arena.map_resolution), 0.0)
    if arena.shape == "rectangle":
        return rect_corners(0.0, 0.0, float(arena.width), float(arena.height), 0.0)
    if arena.shape == "polygon":
        return np.asarray(arena.vertices, dtype=float).reshape(-1, 2)
    return np.zeros((0, 2))


def circle_radius(arena) -> float:
    """The circular arena's radius, m, from its area."""
    return math.sqrt(float(arena.area) / math.pi)


def _obstacle_caps(ob) -> tuple[list, list, float]:
    """(capsule rows, parity flags, area m^2) of one obstacle."""
    if ob.kind == "disc":
        return [[ob.x, ob.y, ob.x, ob.y, ob.radius]], [0], math.pi * ob.radius ** 2
    if ob.kind == "rectangle":
        e = _edges(rect_corners(ob.x, ob.y, ob.width, ob.height, ob.angle_deg))
        return [list(r) + [0.0] for r in e], [1] * 4, ob.width * ob.height
    (ax, ay), (bx, by) = ob.start, ob.end
    r = 0.5 * ob.thickness
    length = math.hypot(bx - ax, by - ay)
    return [[ax, ay, bx, by, r]], [0], length * ob.thickness + math.pi * r * r


def _key(arena) -> str:
    return json.dumps(asdict(arena), sort_keys=True)


def build(arena) -> Geometry:
    """The :class:`Geometry` of a (validated) ``ArenaConfig`` (cached by its contents)."""
    return _build(_key(arena))


def _outline_extent(outline: np.ndarray) -> tuple[float, tuple[float, float, float, float]]:
    """An outline's (V, 2) vertices' farthest distance from the origin, m, and its bounding
    box (x0, y0, x1, y1), m."""
    bound = float(np.max(np.hypot(outline[:, 0], outline[:, 1])))
    bbox = (float(outline[:, 0].min()), float(outline[:, 1].min()),
            float(outline[:, 0].max()), float(outline[:, 1].max()))
    return bound, bbox


@functools.lru_cache(maxsize=32)
def _build(key: str) -> Geometry:
    d = json.loads(key)
    arena = _Obj(d)
    caps, parity = [], []
    outline = outline_of(arena)
    if arena.shape == "circle":
        R = circle_radius(arena)
        circle, bound, bbox, area = R, R, (-R, -R, R, R), float(arena.area)
    elif arena.shape == "map":
        wall = read_map(arena.map)
        res = float(arena.map_resolution)
        for row in map_edges(wall, res):
            caps.append(list(row) + [0.0])
            parity.append(1)
        circle = None
        bound, bbox = _outline_extent(outline)
        area = float((~wall).sum()) * res * res
    else:
        for row in _edges(outline):
            caps.append(list(row) + [0.0])
            parity.append(1)
        circle = None
        bound, bbox = _outline_extent(outline)
        area = _shoelace(outline)
    for ob in arena.obstacles:
        rows, flags, a = _obstacle_caps(_Obj(ob))
        caps += rows
        parity += flags
        area -= a
    caps_a = np.asarray(caps, dtype=float).reshape(-1, 5)
    return Geometry(caps=caps_a, parity=np.asarray(parity, dtype=np.int32), circle=circle,
                    bound=bound, bbox=bbox, area=max(area, 0.0), outline=outline)


class _Obj:
    """Attribute access to a plain dict (the cached build works from JSON)."""

    def __init__(self, d):
        self.__dict__.update(d)


# ------------------------------------------------------------------ host-side geometry


def point_segment_d2(px, py, ax, ay, bx, by):
    """Squared distance (m^2) from points (px, py) to segments a-b (NumPy broadcasting)."""
    dx, dy = bx - ax, by - ay
    L2 = dx * dx + dy * dy
    t = np.where(L2 > 0, ((px - ax) * dx + (py - ay) * dy) / np.where(L2 > 0, L2, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    ex, ey = px - (ax + t * dx), py - (ay + t * dy)
    return ex * ex + ey * ey


def floor_parity(geom: Geometry, x, y) -> np.ndarray:
    """Is each point (x, y) on the floor as far as the closed boundaries go (inside a
    rectangle or polygon arena's outline, outside every rectangle obstacle)? Even-odd rule
    with a ray to +x; a circle arena starts from "floor"."""
    x = np.asarray(x, dtype=float)[..., None]
    y = np.asarray(y, dtype=float)[..., None]
    e = geom.caps[geom.parity == 1]
    if len(e) == 0:
        return np.ones(np.shape(x)[:-1], dtype=bool)
    ax, ay, bx, by = e[:, 0], e[:, 1], e[:, 2], e[:, 3]
    straddle = (ay > y) != (by > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = ax + (y - ay) * (bx - ax) / (by - ay)
    n = np.sum(straddle & (x < xc), axis=-1)
    odd = (n % 2) == 1
    return odd if geom.circle is None else ~odd


def clearance(geom: Geometry, x, y) -> np.ndarray:
    """Distance (m) from each point to the nearest wall or obstacle surface (capsules and
    the circular wall), in chunks so memory stays bounded."""
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    out = np.full(len(x), np.inf)
    if geom.circle is not None:
        out = geom.circle - np.hypot(x, y)
    c = geom.caps
    if len(c):
        step = max(1, 4_000_000 // len(c))
        for lo in range(0, len(x), step):
            px, py = x[lo:lo + step, None], y[lo:lo + step, None]
            d = np.sqrt(point_segment_d2(px, py, c[:, 0], c[:, 1], c[:, 2], c[:, 3])) - c[:, 4]
            out[lo:lo + step] = np.minimum(out[lo:lo + step], d.min(axis=1))
    return out


def near_walls(geom: Geometry, x, y, clear: float) -> np.ndarray:
    """Is some capsule's surface nearer than ``clear`` m to each point (x, y)? Each capsule
    tests only the points in its bounding box widened by its radius and ``clear`` (found in
    the points sorted by x), so thousands of obstacles cost little."""
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    hit = np.zeros(len(x), dtype=bool)
    if not len(geom.caps) or not len(x):
        return hit
    order = np.argsort(x, kind="stable")
    xs = x[order]
    for ax, ay, bx, by, r in geom.caps:
        m = r + clear
        lo = np.searchsorted(xs, min(ax, bx) - m, "left")
        hi = np.searchsorted(xs, max(ax, bx) + m, "right")
        if lo >= hi:
            continue
        idx = order[lo:hi]
        yy = y[idx]
        idx = idx[(yy >= min(ay, by) - m) & (yy <= max(ay, by) + m)]
        if len(idx):
            hit[idx] |= point_segment_d2(x[idx], y[idx], ax, ay, bx, by) < m * m
    return hit


def free_mask(geom: Geometry, x, y, clear: float) -> np.ndarray:
    """Are points (x, y) on the floor with every wall and obstacle at least ``clear`` m
    away (the placement rule of robots and pucks)?"""
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    ok = floor_parity(geom, x, y) & ~near_walls(geom, x, y, clear)
    if geom.circle is not None:
        ok &= geom.circle - np.hypot(x, y) >= clear
    return ok


def sample_box(geom: Geometry, g: np.random.Generator, n: int):
    """n points uniform in the floor's bounding box (the candidates placement filters)."""
    x0, y0, x1, y1 = geom.bbox
    return g.uniform(x0, x1, n), g.uniform(y0, y1, n)


def free_area(geom: Geometry, clear: float, n: int = 256) -> float:
    """Floor area (m^2) at least ``clear`` from every wall and obstacle, by counting an
    n x n lattice of cell centres over the bounding box (about 0.4 % of the box per row
    of cells at n = 256): what the fit checks of validation use."""
    x0, y0, x1, y1 = geom.bbox
    hx, hy = (x1 - x0) / n, (y1 - y0) / n
    gx, gy = np.meshgrid(x0 + hx * (np.arange(n) + 0.5), y0 + hy * (np.arange(n) + 0.5))
    return float(free_mask(geom, gx, gy, clear).sum()) * hx * hy


# ------------------------------------------------------------------ validation


def _cross(ox, oy, ax, ay, bx, by):
    return (ax - ox) * (by - oy) - (ay - oy) * (bx - ox)


def segments_cross(a, b) -> np.ndarray:
    """(len(a), len(b)) flags: does segment a_i properly cross or touch segment b_j?
    Rows are ax, ay, bx, by."""
    a = np.asarray(a, dtype=float)[:, None, :]
    b = np.asarray(b, dtype=float)[None, :, :]
    d1 = _cross(b[..., 0], b[..., 1], b[..., 2], b[..., 3], a[..., 0], a[..., 1])
    d2 = _cross(b[..., 0], b[..., 1], b[..., 2], b[..., 3], a[..., 2], a[..., 3])
    d3 = _cross(a[..., 0], a[..., 1], a[..., 2], a[..., 3], b[..., 0], b[..., 1])
    d4 = _cross(a[..., 0], a[..., 1], a[..., 2], a[..., 3], b[..., 2], b[..., 3])
    return (d1 * d2 <= 0) & (d3 * d4 <= 0)


def polygon_problem(vertices) -> str | None:
    """Why ``vertices`` is not a simple polygon (fewer than 3 vertices, no area, or two
    edges crossing), or None."""
    v = np.asarray(vertices, dtype=float).reshape(-1, 2)
    n = len(v)
    if n < 3:
        return f"needs at least 3 vertices, got {n}"
    e = _edges(v)
    hit = segments_cross(e, e)
    for i in range(n):
        for j in range(i + 1, n):
            if j == i + 1 or (i == 0 and j == n - 1):
                continue  # neighbours share a vertex
            if hit[i, j]:
                return f"is self-intersecting (edges {i} and {j} cross)"
    if _shoelace(v) <= EPS:
        return "encloses no area"
    return None


def _inside_arena(geom: Geometry, x, y, tol: float = 1e-6) -> np.ndarray:
    """Points on the arena's floor or within ``tol`` m of its outline (obstacles ignored)."""
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if geom.circle is not None:
        return np.hypot(x, y) <= geom.circle + tol
    e = _edges(geom.outline)
    out = Geometry(caps=np.column_stack([e, np.zeros(len(e))]), parity=np.ones(len(e), int),
                   circle=None, bound=geom.bound, bbox=geom.bbox, area=0.0,
                   outline=geom.outline)
    near = np.sqrt(point_segment_d2(x[:, None], y[:, None], e[:, 0], e[:, 1], e[:, 2],
                                    e[:, 3])).min(axis=1) <= tol
    return floor_parity(out, x, y) | near


def outline_geometry(arena) -> Geometry:
    """The :class:`Geometry` of the arena's outline alone (no obstacles)."""
    d = asdict(arena)
    d["obstacles"] = []
    return _build(json.dumps(d, sort_keys=True))


def obstacle_problem(arena, i: int, geom: Geometry | None = None) -> str | None:
    """Why ``arena.obstacles[i]`` is not inside the arena (or overlaps an earlier rectangle
    obstacle, which the even-odd rule cannot tell apart), or None. A disc's centre must be
    on the floor; a wall's ends on the floor or on the outline (walls may meet the outer
    wall); a rectangle wholly inside the arena, apart from every other rectangle.
    ``geom``: :func:`outline_geometry` (computed when not given)."""
    geom = outline_geometry(arena) if geom is None else geom
    ob = arena.obstacles[i]
    if ob.kind == "disc":
        pts = np.array([[ob.x, ob.y]])
    elif ob.kind == "wall":
        pts = np.array([ob.start, ob.end], dtype=float)
    else:
        pts = rect_corners(ob.x, ob.y, ob.width, ob.height, ob.angle_deg)
    if not _inside_arena(geom, pts[:, 0], pts[:, 1]).all():
        return "lies (partly) outside the arena"
    if ob.kind == "rectangle":
        mine = _edges(pts)
        if geom.circle is None and segments_cross(mine, _edges(geom.outline)).any():
            return "crosses the arena's outline"
        for j, other in enumerate(arena.obstacles[:i]):
            if other.kind != "rectangle":
                continue
            theirs = rect_corners(other.x, other.y, other.width, other.height,
                                   other.angle_deg)
            og = Geometry(caps=np.column_stack([_edges(theirs), np.zeros(4)]),
                          parity=np.ones(4, int), circle=None, bound=0.0, bbox=(0, 0, 0, 0),
                          area=0.0, outline=theirs)
            mg = Geometry(caps=np.column_stack([mine, np.zeros(4)]), parity=np.ones(4, int),
                          circle=None, bound=0.0, bbox=(0, 0, 0, 0), area=0.0, outline=pts)
            if (segments_cross(mine, _edges(theirs)).any()
                    or floor_parity(og, pts[:1, 0], pts[:1, 1]).any()
                    or floor_parity(mg, theirs[:1, 0], theirs[:1, 1]).any()):
                return f"overlaps arena.obstacles[{j}] (rectangles may not overlap)"
    return None


# ------------------------------------------------------------------ the kernels' grid


@dataclass(frozen=True)
class WallGrid:
    """The capsules binned into a G x G grid of ``cell`` m laid over the square
    [-bound, bound]^2 (the same origin as the puck and robot grids): ``start`` (G*G + 1)
    offsets into ``idx`` (the capsule indices of each cell, in index order); ``ref`` (G*G, 2)
    each cell's reference point and ``ref_floor`` (G*G,) its parity status (1: floor)."""

    G: int
    cell: float
    n_caps: int
    start: np.ndarray
    idx: np.ndarray
    ref: np.ndarray
    ref_floor: np.ndarray


def grid_cell_size(geom: Geometry, reach: float) -> float:
    """The wall grid's cell size, m: the largest query reach, coarser where the arena
    would need more than :data:`MAX_CELLS` cells."""
    return float(max(reach, 2.0 * geom.bound / math.sqrt(MAX_CELLS), 1e-3))


def grid_side(geom: Geometry, reach: float) -> int:
    """Cells along the wall grid's side."""
    return max(1, int(math.ceil(2.0 * geom.bound / grid_cell_size(geom, reach))))


def bin_walls(geom: Geometry, reach: float) -> WallGrid:
    """Bin every capsule into each cell its centreline comes within ``radius + reach`` m of
    (``reach``: the largest distance from a query point at which a capsule can matter), so
    that a point query scans its own cell only; each cell's reference point is its centre,
    moved where it lies within 1e-4 cell of a parity edge, so float32 rounding in the kernels
    cannot misjudge which side of an edge it is on."""
    cell = grid_cell_size(geom, reach)
    G = grid_side(geom, reach)
    B = geom.bound
    c = geom.caps
    lists: list[list[int]] = [[] for _ in range(G * G)]
    for k, (ax, ay, bx, by, r) in enumerate(c):
        m = r + reach
        ix0 = max(0, int(math.floor((min(ax, bx) - m + B) / cell)))
        ix1 = min(G - 1, int(math.floor((max(ax, bx) + m + B) / cell)))
        iy0 = max(0, int(math.floor((min(ay, by) - m + B) / cell)))
        iy1 = min(G - 1, int(math.floor((max(ay, by) + m + B) / cell)))
        iy, ix = np.mgrid[iy0:iy1 + 1, ix0:ix1 + 1]
        # the cell's nearest point to the segment is within m: test the cell's centre against
        # the segment's distance minus half the cell's diagonal (a superset, which is enough)
        cx = -B + (ix + 0.5) * cell
        cy = -B + (iy + 0.5) * cell
        d = np.sqrt(point_segment_d2(cx, cy, ax, ay, bx, by))
        keep = d <= m + cell * math.sqrt(0.5) + 1e-6
        for cid in (iy[keep] * G + ix[keep]).ravel():
            lists[int(cid)].append(k)
    counts = np.array([len(v) for v in lists], dtype=np.int64)
    start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
    idx = np.array([k for v in lists for k in v], dtype=np.int32)
    iy, ix = np.divmod(np.arange(G * G), G)
    ref = np.column_stack([-B + (ix + 0.5) * cell, -B + (iy + 0.5) * cell])
    edges = c[geom.parity == 1]
    if len(edges):
        for tries in range(8):
            d = np.sqrt(point_segment_d2(ref[:, :1], ref[:, 1:], edges[:, 0], edges[:, 1],
                                         edges[:, 2], edges[:, 3])).min(axis=1)
            bad = d < 1e-4 * cell
            if not bad.any():
                break
            ref[bad] += np.array([0.1237, 0.0713]) * cell * (tries + 1) / 8
    ref_floor = floor_parity(geom, ref[:, 0], ref[:, 1]).astype(np.int32)
    return WallGrid(G=G, cell=cell, n_caps=len(c), start=start, idx=idx, ref=ref,
                    ref_floor=ref_floor)


def walls_grid(arena, reach: float) -> WallGrid:
    """:func:`bin_walls` of a (validated) ``ArenaConfig``, cached by its contents."""
    return _walls_grid(_key(arena), float(reach))


@functools.lru_cache(maxsize=16)
def _walls_grid(key: str, reach: float) -> WallGrid:
    return bin_walls(_build(key), reach)


# ------------------------------------------------------------------ puck sources

#: puck source region shapes (``pucks.sources[i].shape``; "colour": the floor plan's pixels
#: of ``pucks.sources[i].colour``)
SOURCE_SHAPES = ("rectangle", "disc", "polygon", "colour")
#: the kernels' region kinds: a disc, a parallelogram (a rectangle, turned), a polygon (drawn
#: in its bounding box and kept by the even-odd rule)
SOURCE_DISC, SOURCE_BOX, SOURCE_POLYGON = 0, 1, 2
#: most puck sources a scenario may have (the kernels' source fields have this many slots)
MAX_SOURCES = 16
#: fallback cells of one respawn target (a source, or the whole floor): at most this many
FALLBACK_CELLS = 1024
#: the fallback lattices tried, cells along the target's longer side (finer until it has
#: cells, and while it has at most FALLBACK_CELLS)
FALLBACK_SIDES = (32, 64, 128, 256, 512)
#: a fallback cell's centre is at least this much (m) inside every bound it must keep (wall
#: clearance, region, circle), so float32 rounding in the kernels cannot misjudge it
FALLBACK_MARGIN = 1e-3


@dataclass(frozen=True)
class SourceRegion:
    """One puck source's region as the kernels draw from it (host side, float64).

    A respawn draws (u1, u2) uniform in [0, 1)^2 and maps it to a point: a disc
    (``kind`` :data:`SOURCE_DISC`): ``centre`` + ``radius`` sqrt(u1) (cos, sin)(2 pi u2);
    otherwise ``origin`` + u1 ``a`` + u2 ``b`` (a rectangle exactly; a polygon's bounding box,
    kept where the point is inside ``edges`` by the even-odd rule). ``area``: the region's
    area (m^2); ``outline``: its corners for drawing ((n, 2); a disc's: 64 points)."""

    kind: int
    origin: tuple[float, float]
    a: tuple[float, float]
    b: tuple[float, float]
    radius: float
    edges: np.ndarray
    area: float
    outline: np.ndarray

    def floats(self) -> list[float]:
        """The six numbers of the kernels' ``src_f`` row: the centre and radius of a disc
        (then zeros), else origin, a, b."""
        if self.kind == SOURCE_DISC:
            return [self.origin[0], self.origin[1], self.radius, 0.0, 0.0, 0.0]
        return [*self.origin, *self.a, *self.b]

    def point(self, u1, u2):
        """The points (x, y arrays, m) that draws (u1, u2) map to (NumPy twin of the
        kernels' :meth:`lmms.kernels.walls.WallsMixin.source_point`, in float64)."""
        u1 = np.asarray(u1, dtype=float)
        u2 = np.asarray(u2, dtype=float)
        if self.kind == SOURCE_DISC:
            r = self.radius * np.sqrt(u1)
            ang = 2.0 * math.pi * u2
            return self.origin[0] + r * np.cos(ang), self.origin[1] + r * np.sin(ang)
        return (self.origin[0] + u1 * self.a[0] + u2 * self.b[0],
                self.origin[1] + u1 * self.a[1] + u2 * self.b[1])

    def inside(self, x, y) -> np.ndarray:
        """Which points lie in the region (a polygon: the even-odd rule; the others are
        inside by construction of :meth:`point`, and tested exactly here)."""
        x = np.asarray(x, dtype=float).ravel()
        y = np.asarray(y, dtype=float).ravel()
        if self.kind == SOURCE_DISC:
            return np.hypot(x - self.origin[0], y - self.origin[1]) <= self.radius + EPS
        if self.kind == SOURCE_POLYGON:
            g = Geometry(caps=np.column_stack([self.edges, np.zeros(len(self.edges))]),
                         parity=np.ones(len(self.edges), np.int32), circle=None, bound=0.0,
                         bbox=(0, 0, 0, 0), area=0.0, outline=self.outline)
            return floor_parity(g, x, y)
        # the parallelogram's own coordinates in [0, 1]
        det = self.a[0] * self.b[1] - self.a[1] * self.b[0]
        dx, dy = x - self.origin[0], y - self.origin[1]
        s = (dx * self.b[1] - dy * self.b[0]) / det
        t = (self.a[0] * dy - self.a[1] * dx) / det
        return (s >= -EPS) & (s <= 1 + EPS) & (t >= -EPS) & (t <= 1 + EPS)


def source_region(src, arena=None) -> SourceRegion:
    """The :class:`SourceRegion` of a ``SourceConfig`` (shape and sizes already checked;
    ``arena``: the ``ArenaConfig``, needed for a region by colour of its floor plan). A
    region by colour is a polygon region: the boundary of its pixels (:func:`map_edges`),
    drawn in their bounding box and kept by the even-odd rule."""
    if src.shape == "colour":
        return _colour_region(arena.map, float(arena.map_resolution), src.colour)
    if src.shape == "disc":
        ang = np.linspace(0.0, 2.0 * math.pi, 64, endpoint=False)
        outline = np.column_stack([src.x + src.radius * np.cos(ang),
                                   src.y + src.radius * np.sin(ang)])
        return SourceRegion(SOURCE_DISC, (float(src.x), float(src.y)), (0.0, 0.0), (0.0, 0.0),
                            float(src.radius), np.zeros((0, 4)),
                            math.pi * float(src.radius) ** 2, outline)
    if src.shape == "rectangle":
        c = rect_corners(src.x, src.y, src.width, src.height, src.angle_deg)
        return SourceRegion(SOURCE_BOX, (float(c[0, 0]), float(c[0, 1])),
                            (float(c[1, 0] - c[0, 0]), float(c[1, 1] - c[0, 1])),
                            (float(c[3, 0] - c[0, 0]), float(c[3, 1] - c[0, 1])), 0.0,
                            np.zeros((0, 4)), float(src.width) * float(src.height), c)
    v = np.asarray(src.vertices, dtype=float).reshape(-1, 2)
    x0, y0 = v.min(axis=0)
    x1, y1 = v.max(axis=0)
    return SourceRegion(SOURCE_POLYGON, (float(x0), float(y0)), (float(x1 - x0), 0.0),
                        (0.0, float(y1 - y0)), 0.0, _edges(v), _shoelace(v), v)


def colour_rgb(colour: str) -> tuple[float, float, float]:
    """An RGB triple (0..1) of a colour name or ``#rrggbb`` (matplotlib's names); raises
    ValueError for anything else."""
    from matplotlib.colors import to_rgb

    return tuple(float(c) for c in to_rgb(colour))


@functools.lru_cache(maxsize=32)
def _colour_region(path: str, res: float, colour: str) -> SourceRegion:
    mask = map_colour_mask(path, colour_rgb(colour))
    rows, cols = mask.shape
    edges = map_edges(~mask, res)
    iy, ix = np.nonzero(mask)
    x0 = -0.5 * cols * res + ix.min() * res
    x1 = -0.5 * cols * res + (ix.max() + 1) * res
    y1 = 0.5 * rows * res - iy.min() * res
    y0 = 0.5 * rows * res - (iy.max() + 1) * res
    box = rect_corners(0.5 * (x0 + x1), 0.5 * (y0 + y1), x1 - x0, y1 - y0, 0.0)
    return SourceRegion(SOURCE_POLYGON, (x0, y0), (x1 - x0, 0.0), (0.0, y1 - y0), 0.0, edges,
                        float(mask.sum()) * res * res, box)


def source_free(geom: Geometry, region: SourceRegion, clear: float, n: int = 128):
    """(free floor m^2, share of the drawn region) of a source: the region's points on the
    floor with every wall and obstacle at least ``clear`` m away (and inside the circle's
    wall clearance), counted on an n x n lattice of draws (u1, u2) (the draws are uniform in
    area, so the count is the area's share). What validation refuses a source by."""
    u = (np.arange(n) + 0.5) / n
    u1, u2 = np.meshgrid(u, u)
    x, y = region.point(u1.ravel(), u2.ravel())
    ok = region.inside(x, y) & free_mask(geom, x, y, clear)
    share = float(ok.mean())
    drawn = region.area if region.kind != SOURCE_POLYGON else abs(region.a[0] * region.b[1])
    return share * drawn, share


# ------------------------------------------------------------------ respawn fallback


@dataclass(frozen=True)
class Fallback:
    """Where a respawn goes when none of its draws found free floor: ``centres`` (n, 2) of
    lattice cells of ``cell`` (w, h) m whose centres lie on the target's free floor (at
    the pucks' clearance plus :data:`FALLBACK_MARGIN`, inside the region and the circle's
    clearance); the kernels pick one at random and jitter the spot over its cell, keeping
    the centre where the jittered spot is not free. So a respawned puck is never left in a
    wall, however small the target's free share of what its draws cover."""

    centres: np.ndarray
    cell: tuple[float, float]


def _fallback_lattice(geom: Geometry, clear: float, box, n: int, region, lim):
    """Free lattice centres (x, y arrays) of an n-cell-a-side (longer side) lattice over
    ``box``, and the cell's sides (m)."""
    x0, y0, x1, y1 = box
    w, h = x1 - x0, y1 - y0
    side = max(w, h) / n
    nx, ny = max(1, int(math.ceil(w / side))), max(1, int(math.ceil(h / side)))
    cw, ch = w / nx, h / ny
    gx, gy = np.meshgrid(x0 + cw * (np.arange(nx) + 0.5), y0 + ch * (np.arange(ny) + 0.5))
    x, y = gx.ravel(), gy.ravel()
    m = FALLBACK_MARGIN
    ok = free_mask(geom, x, y, clear + m)
    for dx, dy in ((-m, 0.0), (m, 0.0), (0.0, -m), (0.0, m)):
        ok &= floor_parity(geom, x + dx, y + dy)
        if region is not None:
            ok &= region.inside(x + dx, y + dy)
    if lim is not None:
        ok &= np.hypot(x, y) <= lim - m
    return x[ok], y[ok], (cw, ch)


def fallback(geom: Geometry, clear: float, region: SourceRegion | None = None,
             lim: float | None = None) -> Fallback:
    """The :class:`Fallback` of a respawn target: a source's ``region`` (None: the whole
    floor), at the pucks' clearance ``clear`` m, inside ``lim`` m of the centre in the
    paper's circle. The finest lattice of :data:`FALLBACK_SIDES` with at most
    :data:`FALLBACK_CELLS` free cells (or, where even the coarsest has more, that one's
    cells evenly thinned out); no cells where no lattice finds free floor."""
    x0, y0, x1, y1 = geom.bbox
    if region is not None:
        o = region.outline
        x0, y0 = max(x0, float(o[:, 0].min())), max(y0, float(o[:, 1].min()))
        x1, y1 = min(x1, float(o[:, 0].max())), min(y1, float(o[:, 1].max()))
        if region.kind == SOURCE_DISC:  # the drawn outline is inside the circle: widen it
            r, (cx, cy) = region.radius, region.origin
            x0, y0 = max(geom.bbox[0], cx - r), max(geom.bbox[1], cy - r)
            x1, y1 = min(geom.bbox[2], cx + r), min(geom.bbox[3], cy + r)
    best = None
    if x1 > x0 and y1 > y0:
        for n in FALLBACK_SIDES:
            x, y, cell = _fallback_lattice(geom, clear, (x0, y0, x1, y1), n, region, lim)
            if len(x) > FALLBACK_CELLS:
                if best is None:
                    keep = np.linspace(0, len(x) - 1, FALLBACK_CELLS).round().astype(int)
                    best = (x[keep], y[keep], cell)
                break
            if len(x):
                best = (x, y, cell)
    if best is None:
        return Fallback(np.zeros((0, 2)), (0.0, 0.0))
    return Fallback(np.column_stack(best[:2]), best[2])


def fallbacks(arena, sources, clear: float, lim: float | None) -> list[Fallback]:
    """The :class:`Fallback` of every source of ``sources`` (``SourceConfig`` list), in
    order, then of the whole floor: the respawn targets of the kernels
    (:meth:`lmms.kernels.pucks.PucksMixin.respawn`). Cached by their contents."""
    key = json.dumps([asdict(src) for src in sources], sort_keys=True)
    return _fallbacks(_key(arena), key, float(clear), None if lim is None else float(lim))


@functools.lru_cache(maxsize=16)
def _fallbacks(arena_key: str, sources_key: str, clear: float, lim: float | None):
    geom = _build(arena_key)
    arena = _Obj(json.loads(arena_key))
    regions = [source_region(_Obj(d), arena) for d in json.loads(sources_key)]
    return [fallback(geom, clear, r, lim) for r in regions] + [fallback(geom, clear, None, lim)]

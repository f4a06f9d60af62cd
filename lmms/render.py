"""Pictures of the arena from recorded frames: snapshots (PNG, SVG, PDF) and GIF animations.

Two views of one :class:`~lmms.recorder.Frame`:

- **discs** (up to :data:`DENSITY_ABOVE` robots): the wall, pucks as dots in their type's
  colour, robots as discs in their task's colour with a black heading tick, failed (STOPPED)
  robots grey; optionally each active robot's camera cone and its recent trail. Robots and
  pucks are drawn at their true size or at a minimum size on screen, whichever is larger,
  so that a 0.3 m robot stays visible in a 20 m arena.
- **density** (larger swarms): one map per task of active robots per m^2 and one per type
  of pucks per m^2, on the same arena axes (shared limits), robots on one colour scale and
  pucks on another, so that a million-robot world is still one readable picture.

Every panel's title gives the time and the shares (robots on each task, pucks of each type)
as the Result's samples count them. Figures are drawn on :func:`lmms.plots.new_figure`
(no pyplot); GIFs use matplotlib's :class:`~matplotlib.animation.PillowWriter` (Pillow is
a dependency of matplotlib: no external binaries). Files are written atomically.
"""

from __future__ import annotations

import io
import math
import os
import secrets
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING

import numpy as np

from lmms import arena as arena_geometry
from lmms.io import atomic_write
from lmms.kernels.status import ACTIVE, STOPPED
from lmms.plots import DPI, new_figure
from lmms.recorder import Frame
from lmms.scenario import Scenario

if TYPE_CHECKING:
    from matplotlib.figure import Figure

def _mpl() -> SimpleNamespace:
    """matplotlib's pieces this module draws with, imported on first use: a command that draws
    nothing (``lmms --help``, ``lmms run``) never pays for importing matplotlib."""
    from matplotlib import colors
    from matplotlib.cm import ScalarMappable
    from matplotlib.collections import LineCollection, PatchCollection
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Wedge

    return SimpleNamespace(colors=colors, ScalarMappable=ScalarMappable,
                           LineCollection=LineCollection, PatchCollection=PatchCollection,
                           Figure=Figure, Line2D=Line2D, Circle=Circle, Wedge=Wedge)


#: Above this many robots (the scenario's count) the "auto" view draws density maps.
DENSITY_ABOVE = 5000
#: Views :func:`build_snapshot` and :class:`GifRenderer` accept.
VIEWS = ("auto", "discs", "density")
#: Snapshot suffixes (matplotlib formats) and the animation suffix.
SNAPSHOT_SUFFIXES = (".png", ".svg", ".pdf")
ANIMATION_SUFFIXES = (".gif",)

#: Colours of failed robots, the wall and the floor.
FAILED_COLOUR = "#9a9a9a"
WALL_COLOUR = "#222222"
FLOOR_COLOUR = "#f4f2ec"
#: Smallest drawn diameters on screen, points: robots, pucks.
MIN_ROBOT_PT = 5.5
MIN_PUCK_PT = 2.6
#: Opacity of camera cones and trails.
CONE_ALPHA = 0.10
TRAIL_ALPHA = 0.55
#: Width (inches) of one disc-view panel; the density view uses DENSITY_PANEL_IN per map.
PANEL_IN = 4.2
DENSITY_PANEL_IN = 2.6
#: Target robots per density cell, and the bounds on cells across the arena.
DENSITY_ROBOTS_PER_CELL = 40
DENSITY_BINS = (24, 200)

_NAMED = {"red": "tab:red", "green": "tab:green", "blue": "tab:blue", "orange": "tab:orange",
          "purple": "tab:purple", "brown": "tab:brown", "pink": "tab:pink",
          "grey": "tab:gray", "gray": "tab:gray", "olive": "tab:olive", "cyan": "tab:cyan"}
_CYCLE = ("tab:blue", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive",
          "tab:cyan")


def task_colours(names: Sequence[str]) -> list[str]:
    """A colour per task: the task's own name where it is a colour (``red`` -> tab:red),
    otherwise the next unused colour of a fixed cycle."""
    out, used = [], set()
    for n in names:
        key = str(n).lower()
        c = _NAMED.get(key) or (key if _mpl().colors.is_color_like(key) else None)
        out.append(c)
        if c:
            used.add(c)
    spare = [c for c in _CYCLE if c not in used]
    return [c if c else spare.pop(0) if spare else "tab:gray" for c in out]


def _shade(colour: str, amount: float) -> tuple[float, float, float]:
    """``colour`` mixed toward black (amount > 0) or white (amount < 0)."""
    rgb = np.array(_mpl().colors.to_rgb(colour))
    target = 0.0 if amount > 0 else 1.0
    return tuple(rgb + (target - rgb) * abs(amount))


def arena_radius(sc: Scenario) -> float:
    """Radius (m) of the scenario's circular arena; for a rectangle or polygon, of the disc
    around the origin that holds it (what the view frames)."""
    if sc.arena.shape == "circle":
        return math.sqrt(float(sc.arena.area) / math.pi)
    return float(sc.arena.radius)


def choose_view(sc: Scenario, view: str = "auto") -> str:
    """``view`` with "auto" resolved: "density" above :data:`DENSITY_ABOVE` robots."""
    if view not in VIEWS:
        raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
    if view != "auto":
        return view
    return "density" if sc.robots.count > DENSITY_ABOVE else "discs"


def shares_title(frame: Frame, sc: Scenario) -> str:
    """``t = 500 s · robots on red 0.35 · red pucks 0.30`` (every task after the first
    follows from the others when there are two, so only the first is named then)."""
    names = list(sc.tasks.names)
    robots, pucks = frame.task_shares(len(names))
    shown = names[:1] if len(names) == 2 else names
    parts = [f"t = {frame.time:g} s"]
    parts += [f"robots on {n} {robots[k]:.2f}" for k, n in enumerate(shown)]
    parts += [f"{n} pucks {pucks[k]:.2f}" for k, n in enumerate(shown)]
    return " · ".join(parts)


# ------------------------------------------------------------------------------ disc view


def _arena_axes(ax, R: float, sc: Scenario | None = None) -> None:
    """Equal-aspect axes framing the arena, the floor and the wall (and, for an arena with
    walls, :func:`_draw_walls`); ticks in metres. ``ax.patches[0]`` is the floor (callers
    clip cones and density maps to it)."""
    ax.set_aspect("equal")
    pad = 1.03 * R
    ax.set_xlim(-pad, pad)
    ax.set_ylim(-pad, pad)
    if sc is not None and sc.arena.shape != "circle":
        from matplotlib.patches import Polygon

        outline = arena_geometry.outline_of(sc.arena)
        ax.add_patch(Polygon(outline, closed=True, facecolor=FLOOR_COLOUR, edgecolor="none",
                             zorder=0))
        ax.add_patch(Polygon(outline, closed=True, facecolor="none", edgecolor=WALL_COLOUR,
                             linewidth=2.0, zorder=5))
    else:
        ax.add_patch(_mpl().Circle((0, 0), R, facecolor=FLOOR_COLOUR, edgecolor="none",
                                   zorder=0))
        ax.add_patch(_mpl().Circle((0, 0), R, facecolor="none", edgecolor=WALL_COLOUR,
                                   linewidth=2.0, zorder=5))
    if sc is not None and sc.arena.shape == "map":
        _draw_map(ax, sc)
    if sc is not None and sc.arena.obstacles:
        _draw_walls(ax, sc, R)
    if sc is not None and sc.pucks.sources:
        _draw_sources(ax, sc)
    ax.tick_params(labelsize=7, length=2)
    ax.xaxis.set_major_formatter("{x:g}")
    ax.yaxis.set_major_formatter("{x:g} m")
    for s in ax.spines.values():
        s.set_visible(False)


def _draw_walls(ax, sc: Scenario, R: float) -> None:
    """The obstacles, in the wall's colour: discs, rectangles, and walls as lines as thick
    as they are (at least a point)."""
    from matplotlib.patches import Polygon

    ppm = _points_per_metre(ax, R)
    for ob in sc.arena.obstacles:
        if ob.kind == "disc":
            ax.add_patch(_mpl().Circle((ob.x, ob.y), ob.radius, facecolor=WALL_COLOUR,
                                       edgecolor="none", zorder=5))
        elif ob.kind == "rectangle":
            corners = arena_geometry.rect_corners(ob.x, ob.y, ob.width, ob.height,
                                                   ob.angle_deg)
            ax.add_patch(Polygon(corners, closed=True, facecolor=WALL_COLOUR,
                                 edgecolor="none", zorder=5))
        else:
            ax.plot([ob.start[0], ob.end[0]], [ob.start[1], ob.end[1]], color=WALL_COLOUR,
                    linewidth=max(1.0, ob.thickness * ppm), solid_capstyle="round", zorder=5)


def _draw_map(ax, sc: Scenario) -> None:
    """A floor plan's wall pixels (``arena.map``) in the wall's colour, over its floor."""
    from matplotlib.colors import to_rgba

    wall = arena_geometry.read_map(sc.arena.map)
    rgba = np.zeros(wall.shape + (4,))
    rgba[wall] = to_rgba(WALL_COLOUR)
    x0, y0, x1, y1 = arena_geometry.build(sc.arena).bbox
    ax.imshow(rgba, extent=(x0, x1, y0, y1), origin="upper", interpolation="nearest",
              zorder=4)


def _draw_sources(ax, sc: Scenario) -> None:
    """Each puck source's region (``pucks.sources``) as a dashed outline (a region by
    colour: its pixels' boundary) in the colour of its most common puck type at the start,
    with its name."""
    from matplotlib.patches import Polygon

    colours = task_colours(sc.tasks.names)
    for src in sc.pucks.sources:
        region = arena_geometry.source_region(src, sc.arena)
        shares = src.fractions or sc.tasks.initial_puck_fractions
        colour = colours[int(np.argmax(shares))]
        if src.shape == "colour":  # its pixels' boundary, not its bounding box
            from matplotlib.collections import LineCollection

            ax.add_collection(LineCollection(region.edges.reshape(-1, 2, 2), colors=colour,
                                             linestyles=(0, (4, 3)), linewidths=1.0, zorder=6))
        else:
            ax.add_patch(Polygon(region.outline, closed=True, facecolor="none",
                                 edgecolor=colour, linestyle=(0, (4, 3)), linewidth=1.0,
                                 zorder=6))
        cx, cy = region.outline.mean(axis=0)
        ax.text(cx, cy, src.name, color=colour, fontsize=7, ha="center", va="center",
                alpha=0.8, zorder=6)


def _points_per_metre(ax, R: float) -> float:
    """Screen points per metre of data on ``ax`` (from the axes' size on the figure)."""
    fig = ax.figure
    while not isinstance(fig, _mpl().Figure):  # an axes on a subfigure: its root figure
        fig = fig.figure
    w_in = ax.get_position().width * fig.get_figwidth()
    h_in = ax.get_position().height * fig.get_figheight()
    return 72.0 * min(w_in, h_in) / (2.06 * R)


def draw_discs(ax, frame: Frame, sc: Scenario, *, cones: bool = False,
               trail: Sequence[Frame] = ()) -> None:
    """Draw ``frame`` robot by robot on ``ax``: wall, pucks, robots (task colour, heading,
    failed grey), optionally camera cones (``cones``) and the path through the earlier
    frames ``trail`` (oldest first; the robots' positions then, joined to now)."""
    R = arena_radius(sc)
    _arena_axes(ax, R, sc)
    cols = task_colours(sc.tasks.names)
    ppm = _points_per_metre(ax, R)
    active = frame.status == ACTIVE
    failed = frame.status == STOPPED
    shown = active | failed
    if cones:
        half = 0.5 * float(sc.sensors.camera_fov_deg)
        rng = float(sc.sensors.camera_range)
        idx = np.flatnonzero(active)
        deg = np.degrees(frame.heading[idx])
        wedges = [_mpl().Wedge((frame.x[i], frame.y[i]), rng, d - half, d + half)
                  for i, d in zip(idx, deg, strict=True)]
        face = [_mpl().colors.to_rgba(cols[frame.task[i]], CONE_ALPHA) for i in idx]
        pc = _mpl().PatchCollection(wedges, facecolors=face, edgecolors="none", zorder=1)
        ax.add_collection(pc)
        pc.set_clip_path(ax.patches[0])  # the camera does not see through the wall
    if len(trail):
        pts = np.stack([np.stack([f.x, f.y], -1) for f in trail]
                       + [np.stack([frame.x, frame.y], -1)], axis=1)  # (N, T, 2)
        idx = np.flatnonzero(shown)
        lc = _mpl().LineCollection(pts[idx], colors=[_mpl().colors.to_rgba(
            cols[frame.task[i]] if active[i] else FAILED_COLOUR, TRAIL_ALPHA) for i in idx],
            linewidths=0.9, zorder=2)
        ax.add_collection(lc)
    # pucks: the true 8 cm would vanish on screen, so a minimum size (darker shade)
    pd_pt = max(float(sc.pucks.diameter) * ppm, MIN_PUCK_PT)
    for k, c in enumerate(cols):
        sel = frame.puck_type == k
        ax.scatter(frame.puck_x[sel], frame.puck_y[sel], s=pd_pt ** 2, marker="s",
                   color=_shade(c, 0.25), linewidths=0, zorder=3)
    # robots: discs of at least MIN_ROBOT_PT, a heading tick from the centre to the rim
    rd_pt = max(float(sc.robots.diameter) * ppm, MIN_ROBOT_PT)
    face = np.array([_mpl().colors.to_rgb(FAILED_COLOUR)] * len(frame.x))
    for k, c in enumerate(cols):
        face[active & (frame.task == k)] = _mpl().colors.to_rgb(c)
    ax.scatter(frame.x[shown], frame.y[shown], s=rd_pt ** 2, c=face[shown],
               edgecolors="black", linewidths=0.5, zorder=4)
    r_m = 0.5 * rd_pt / ppm * 1.25  # tick length in metres: a little past the drawn rim
    hx, hy = np.cos(frame.heading), np.sin(frame.heading)
    seg = np.stack([np.stack([frame.x, frame.y], -1),
                    np.stack([frame.x + r_m * hx, frame.y + r_m * hy], -1)], axis=1)[shown]
    ax.add_collection(_mpl().LineCollection(seg, colors="black", linewidths=0.9, zorder=4.5))
    ax.set_title(shares_title(frame, sc), fontsize=8.5)


def disc_legend_handles(sc: Scenario, *, cones: bool = False,
                        failed: bool = True) -> list:
    """Legend entries of the disc view: robots per task, failed robots, pucks per type,
    camera cones (when drawn)."""
    cols = task_colours(sc.tasks.names)
    h = [_mpl().Line2D([], [], marker="o", linestyle="", markersize=7, markerfacecolor=c,
                markeredgecolor="black", markeredgewidth=0.5, label=f"robot on {n}")
         for n, c in zip(sc.tasks.names, cols, strict=True)]
    if failed:
        h.append(_mpl().Line2D([], [], marker="o", linestyle="", markersize=7,
                        markerfacecolor=FAILED_COLOUR, markeredgecolor="black",
                        markeredgewidth=0.5, label="failed robot"))
    h += [_mpl().Line2D([], [], marker="s", linestyle="", markersize=4, color=_shade(c, 0.25),
                 label=f"{n} puck") for n, c in zip(sc.tasks.names, cols, strict=True)]
    if cones:
        h.append(_mpl().Wedge((0, 0), 1, 60, 120, facecolor=_mpl().colors.to_rgba("0.3", 0.25),
                       edgecolor="none", label="camera cone"))
    return h


# ------------------------------------------------------------------------------ density view


def density_bins(sc: Scenario) -> int:
    """Cells across the arena's diameter for the density maps: about
    :data:`DENSITY_ROBOTS_PER_CELL` robots per cell, within :data:`DENSITY_BINS`."""
    cells = sc.robots.count / DENSITY_ROBOTS_PER_CELL  # cells inside the circle
    b = int(round(math.sqrt(cells * 4.0 / math.pi)))
    return int(min(max(b, DENSITY_BINS[0]), DENSITY_BINS[1]))


def density_maps(frame: Frame, sc: Scenario, bins: int | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(robots, pucks, edges): per-task maps of ACTIVE robots and per-type maps of pucks,
    each ``(K, bins, bins)`` in objects per m^2 (index [k, iy, ix]; cells outside the wall
    NaN), and the common cell edges (m)."""
    R = arena_radius(sc)
    b = bins or density_bins(sc)
    edges = np.linspace(-R, R, b + 1)
    cell = (edges[1] - edges[0]) ** 2
    mid = 0.5 * (edges[1:] + edges[:-1])
    if sc.arena.is_default:
        outside = np.hypot(*np.meshgrid(mid, mid)) > R
    else:  # off the floor: outside the outline or inside an obstacle
        gx, gy = np.meshgrid(mid, mid)
        geom = arena_geometry.build(sc.arena)
        outside = ~arena_geometry.free_mask(geom, gx, gy, 0.0).reshape(gx.shape)
    K = len(sc.tasks.names)

    def maps(x, y, kind, sel):
        out = np.empty((K, b, b))
        for k in range(K):
            m = sel & (kind == k)
            h, _, _ = np.histogram2d(y[m], x[m], bins=(edges, edges))
            out[k] = h / cell
            out[k][outside] = np.nan
        return out

    robots = maps(frame.x, frame.y, frame.task, frame.status == ACTIVE)
    pucks = maps(frame.puck_x, frame.puck_y, frame.puck_type, frame.puck_type >= 0)
    return robots, pucks, edges


def _density_scale(maps: np.ndarray) -> float:
    """Top of a colour scale: the 99th percentile of the non-empty cells (a few crowded
    cells, e.g. along the wall, must not wash out the rest)."""
    v = maps[np.isfinite(maps) & (maps > 0)]
    return float(np.percentile(v, 99)) if v.size else 1.0


def draw_density(axes: Sequence, frame: Frame, sc: Scenario, *, bins: int | None = None,
                 scales: tuple[float, float] | None = None) -> None:
    """Draw ``frame`` as density maps on ``axes`` (2K of them: robots on each task, then
    pucks of each type). ``scales``: tops of the robot and puck colour scales (per m^2;
    default from this frame)."""
    R = arena_radius(sc)
    names = list(sc.tasks.names)
    cols = task_colours(names)
    robots, pucks, edges = density_maps(frame, sc, bins)
    vr, vp = scales or (_density_scale(robots), _density_scale(pucks))
    panels = [(robots[k], vr, c, f"robots on {n}") for k, (n, c) in
              enumerate(zip(names, cols, strict=True))]
    panels += [(pucks[k], vp, c, f"{n} pucks") for k, (n, c) in
               enumerate(zip(names, cols, strict=True))]
    for ax, (m, vmax, c, label) in zip(axes, panels, strict=True):
        _arena_axes(ax, R, sc)
        cmap = _mpl().colors.LinearSegmentedColormap.from_list(
            label, ["white", _shade(c, 0.35)]).with_extremes(bad=(0.0, 0.0, 0.0, 0.0))
        im = ax.imshow(m, origin="lower", extent=(edges[0], edges[-1], edges[0], edges[-1]),
                       cmap=cmap, vmin=0.0, vmax=vmax, interpolation="nearest", zorder=1)
        im.set_clip_path(ax.patches[0])
        ax.set_title(label, fontsize=10)
        ax.tick_params(labelsize=8)


# ------------------------------------------------------------------------------ figures


def trail_frames(frames: Sequence[Frame], at: Frame, seconds: float) -> list[Frame]:
    """The frames of ``frames`` within ``seconds`` before ``at`` (oldest first)."""
    return [f for f in frames if at.time - seconds - 1e-9 <= f.time < at.time]


def build_snapshot(frames: Sequence[Frame], sc: Scenario, *, cones: bool = False,
                   trails: float = 0.0, history: Sequence[Frame] = (),
                   view: str = "auto") -> Figure:
    """One figure of the arena at each frame of ``frames``: in the disc view one panel per
    frame (up to three a row) and a legend below; in the density view one row of maps per
    frame with colour bars in objects per m^2. ``trails`` (s): draw each robot's path over
    that long before each frame, from the frames in ``history`` (ignored in the density
    view, as are ``cones``)."""
    if not frames:
        raise ValueError("build_snapshot needs at least one frame")
    if choose_view(sc, view) == "density":
        return _density_figure(frames, sc)
    n = len(frames)
    ncol = min(n, 3)
    nrow = math.ceil(n / ncol)
    fig = new_figure(PANEL_IN * ncol, PANEL_IN * nrow + 0.55)
    fig.subplots_adjust(left=0.06, right=0.98, top=1 - 0.30 / (PANEL_IN * nrow + 0.55),
                        bottom=0.55 / (PANEL_IN * nrow + 0.55), wspace=0.12, hspace=0.15)
    axes = fig.subplots(nrow, ncol, squeeze=False).ravel()
    for ax, f in zip(axes, frames, strict=False):
        draw_discs(ax, f, sc, cones=cones,
                   trail=trail_frames(history, f, trails) if trails > 0 else ())
    for ax in axes[n:]:
        ax.set_visible(False)
    failed = any((f.status == STOPPED).any() for f in frames)
    handles = disc_legend_handles(sc, cones=cones, failed=failed)
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8,
               frameon=False, handletextpad=0.3, columnspacing=1.2)
    return fig


def _density_figure(frames: Sequence[Frame], sc: Scenario) -> Figure:
    """Density view: a row of 2K maps per frame, one colour scale for robots and one for
    pucks over the whole figure."""
    n = len(frames)
    fig = new_figure(*density_size(sc, n))
    allr, allp = zip(*[density_maps(f, sc)[:2] for f in frames], strict=True)
    scales = (_density_scale(np.stack(allr)), _density_scale(np.stack(allp)))
    subs = fig.subfigures(n, 1, squeeze=False)[:, 0]
    for sub, f in zip(subs, frames, strict=True):
        density_row(sub, f, sc, scales)
    return fig


def density_size(sc: Scenario, rows: int = 1) -> tuple[float, float]:
    """Figure size (inches) of the density view with ``rows`` frames."""
    K = len(sc.tasks.names)
    return DENSITY_PANEL_IN * 2 * K + 1.3, (DENSITY_PANEL_IN + 0.55) * rows


def density_row(container, frame: Frame, sc: Scenario,
                scales: tuple[float, float] | None = None) -> None:
    """One frame's density maps on ``container`` (a Figure or SubFigure): robots on each
    task, a colour bar, pucks of each type, a colour bar; the time and shares above. The
    bars are grey (darker: denser) because each map has its own task's colour on the same
    scale."""
    K = len(sc.tasks.names)
    gs = container.add_gridspec(1, 2 * K + 3, width_ratios=[1] * K + [0.07, 0.62] + [1] * K
                                + [0.07], left=0.06, right=0.94, top=0.84, bottom=0.05,
                                wspace=0.06)
    robots_ax = [container.add_subplot(gs[0, k]) for k in range(K)]
    pucks_ax = [container.add_subplot(gs[0, K + 2 + k]) for k in range(K)]
    if scales is None:
        r, p, _ = density_maps(frame, sc)
        scales = (_density_scale(r), _density_scale(p))
    draw_density(robots_ax + pucks_ax, frame, sc, scales=scales)
    for ax in robots_ax[1:] + pucks_ax[1:]:
        ax.tick_params(labelleft=False, left=False)
    grey = _mpl().colors.LinearSegmentedColormap.from_list("density", ["white", "0.2"])
    for col, vmax, label in ((K, scales[0], "robots / m²"), (2 * K + 2, scales[1],
                                                              "pucks / m²")):
        cax = container.add_subplot(gs[0, col])
        sm = _mpl().ScalarMappable(norm=_mpl().colors.Normalize(0.0, vmax), cmap=grey)
        cb = container.colorbar(sm, cax=cax)
        cb.set_label(label, fontsize=9)
        cb.ax.tick_params(labelsize=7.5)
    container.suptitle(shares_title(frame, sc), fontsize=11)


def save_figure(fig: Figure, path: str | os.PathLike[str]) -> Path:
    """Save ``fig`` atomically in the format its suffix names (one of
    :data:`SNAPSHOT_SUFFIXES`)."""
    out = Path(path)
    fmt = out.suffix.lower().lstrip(".")
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=DPI)
    out.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(out, buf.getvalue())


class GifRenderer:
    """Draws frames into an animated GIF one at a time (pass :meth:`add` as a
    :class:`~lmms.recorder.Recorder`'s ``on_frame``), so that no more than the trail's
    frames are held in memory.

    ``shown``: the ticks that become GIF frames; other frames only extend the trails
    (``trails`` seconds of them are kept). ``fps``: GIF frames per second. The file appears
    at ``path`` (atomically) on :meth:`finish`. ``density_scales``: tops of the robot and
    puck colour scales of the density view (per m^2; default: from the first frame).
    """

    def __init__(self, sc: Scenario, path: str | os.PathLike[str], shown: Sequence[int], *,
                 cones: bool = False, trails: float = 0.0, view: str = "auto",
                 fps: float = 10.0, density_scales: tuple[float, float] | None = None):
        from matplotlib.animation import PillowWriter

        self.sc, self.path, self.cones, self.trails = sc, Path(path), cones, float(trails)
        self.shown = set(int(t) for t in shown)
        self.view = choose_view(sc, view)
        self.n_frames = 0
        self._scales = density_scales
        self._recent: deque[Frame] = deque()
        if self.view == "density":
            self.fig = new_figure(*density_size(sc))
        else:
            self.fig = new_figure(PANEL_IN + 0.8, PANEL_IN + 0.8)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # PIL picks the format by suffix: the temp file must end in .gif too
        self._tmp = self.path.parent / f".{self.path.name}.{os.getpid()}.{secrets.token_hex(4)}.gif"
        self._writer = PillowWriter(fps=fps)
        self._writer.setup(self.fig, str(self._tmp), dpi=DPI)

    def add(self, frame: Frame) -> None:
        """Take one recorded frame: draw it as a GIF frame if its tick is shown; keep it
        for the trails."""
        while self._recent and self._recent[0].time < frame.time - self.trails - 1e-9:
            self._recent.popleft()
        if frame.tick in self.shown:
            self._draw(frame, list(self._recent))
            self._writer.grab_frame()
            self.n_frames += 1
        if self.trails > 0 and self.view == "discs":
            self._recent.append(frame)

    def _draw(self, frame: Frame, trail: list[Frame]) -> None:
        fig = self.fig
        fig.clear()
        if self.view == "density":
            if self._scales is None:  # one colour scale for the whole animation: no flicker
                r, p, _ = density_maps(frame, self.sc)
                self._scales = (_density_scale(r), _density_scale(p))
            density_row(fig, frame, self.sc, self._scales)
            return
        fig.subplots_adjust(left=0.08, right=0.98, top=0.93, bottom=0.15)
        ax = fig.subplots()
        draw_discs(ax, frame, self.sc, cones=self.cones, trail=trail)
        handles = disc_legend_handles(self.sc, cones=self.cones,
                                      failed=bool((frame.status == STOPPED).any()))
        fig.legend(handles=handles, loc="lower center", ncol=math.ceil(len(handles) / 2),
                   fontsize=7.5, frameon=False, handletextpad=0.3, columnspacing=1.0)

    def finish(self) -> Path:
        """Write the GIF (atomically replacing ``path``); returns the path."""
        try:
            if self.n_frames == 0:
                raise ValueError("no frame was drawn: nothing to write")
            self._writer.finish()
            os.replace(self._tmp, self.path)
        finally:
            if self._tmp.exists():
                self._tmp.unlink()
        return self.path

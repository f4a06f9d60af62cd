"""Every Taichi field of a world, as data: name, type and named dimensions, in allocation order.

The one description of a world's memory: :class:`lmms.kernels.state.StateMixin` allocates
exactly these fields, and :func:`lmms.resources.world_fields` sizes them for the memory guard
before any Taichi field exists (this module is plain Python: no Taichi import). A dimension is
a fixed length or a name that :func:`dims` resolves, from the world's shape plan
(:mod:`lmms.kernels.shapes`), to a (capacity, logical size) pair. Fields one driver does not
use get one slot per dimension (the names ending in ``r`` are the robot-parallel driver's,
in ``e`` the env-parallel driver's, in ``w`` those of a world with walls or puck sources).
"""

from __future__ import annotations

from lmms.arena import FALLBACK_CELLS, MAX_SOURCES
from lmms.kernels.shapes import ShapePlan

#: env-parallel neighbour lists: at most this many neighbours per robot (else a full scan)
NEIGHBOURS_ENV = 16
#: parallel blocks of the prefix sums (:meth:`lmms.kernels.grids.GridsMixin.scan_cells`)
SCAN_BLOCKS = 64
#: m_totals slots and m_intervals slots (:mod:`lmms.kernels.sampling`)
N_TOTALS = 4 + 16 * 35
N_INTERVAL_STATS = 3

#: bytes per element of each field type
ITEMSIZE = {"f32": 4, "i32": 4, "i8": 1, "i64": 8}

_EN = ("E", "N")
_EP = ("E", "P")

#: (attribute, type, dimensions), in allocation order; K and the sample slots are resolved
#: by :func:`dims` as "K" and "SLOTS"
FIELDS: tuple[tuple[str, str, tuple], ...] = (
    # environments: run ids, history lengths, tick
    ("run_id", "i32", ("E",)), ("hp", "i32", ("E",)), ("hr", "i32", ("E",)),
    ("tick", "i32", ("E",)),
    # robots: pose (heading as a unit vector), the tick's candidate pose and task
    ("rx", "f32", _EN), ("ry", "f32", _EN), ("head_cos", "f32", _EN),
    ("head_sin", "f32", _EN), ("cand_x", "f32", _EN), ("cand_y", "f32", _EN),
    ("cand_cos", "f32", _EN), ("cand_sin", "f32", _EN), ("task", "i32", _EN),
    ("next_task", "i32", _EN), ("alive", "i32", _EN),
    ("rid", "i32", _EN),  # robot id held by each memory slot
    ("perm", "i32", _EN),
    ("odo", "f32", _EN),  # odometry since the last observation, m
    ("accept", "i32", _EN),
    ("nb_cnt", "i32", ("Ee", "Ne")), ("nb_list", "i32", ("Ee", "Ne", "NBe")),
    ("beh", "i32", _EN), ("avoid_dir", "i32", _EN),
    ("wphase", "i32", _EN),  # wandering: 0 straight, 1 arc
    ("wtimer", "f32", _EN),  # wandering: s left in the phase
    ("wrate", "f32", _EN),  # wandering: turn rate of the arc, rad/s
    ("last_obs", "i32", _EN),  # tick of the last observation, -1: none yet
    # histories: ring buffers, heads, lengths, running counts per colour
    ("ph_buf", "i8", ("E", "N", "HP")), ("ph_head", "i32", _EN), ("ph_len", "i32", _EN),
    ("ph_cnt", "i32", ("E", "N", "K")),
    ("rh_buf", "i8", ("E", "N", "HR")), ("rh_head", "i32", _EN), ("rh_len", "i32", _EN),
    ("rh_cnt", "i32", ("E", "N", "K")),
    # pucks: position, type (-1: empty slot), lowest robot id grasping it this tick (N: none)
    ("px", "f32", _EP), ("py", "f32", _EP), ("ptype", "i32", _EP), ("pclaim", "i32", _EP),
    # puck grid, keyed by (type, cell), with sorted copies of positions
    ("g_start", "i32", ("E", "KG2+1")), ("g_fill", "i32", ("E", "KG2")),
    ("g_idx", "i32", _EP), ("g_x", "f32", _EP), ("g_y", "f32", _EP),
    ("g_slot", "i32", _EP),  # each puck's slot in g_idx; -1: none (overflow)
    ("g_dirty", "i32", ("E",)),
    # robot grid
    ("rg_start", "i32", ("E", "RG2+1")), ("rg_fill", "i32", ("E", "RG2")),
    ("rg_idx", "i32", _EN),
    ("rg_on", "i32", ("E",)),  # always 1: "rebuild this environment's robot grid"
    ("scan_sum", "i32", ("E", SCAN_BLOCKS)),
    # robot-parallel driver: the next tick's robot-grid counts, the overflow grid, the
    # tick's claimed pucks, flags for the whole tick, a sample's counts
    ("rg_cnt", "i32", ("Er", "RG2r")), ("o_list", "i32", ("Er", "OLr")),
    ("o_n", "i32", ("Er",)),  # pucks put on the list (may exceed OL: then a full sort)
    ("o_changed", "i32", ("Er",)),  # the list changed since build_overflow
    ("o_start", "i32", ("Er", "KOG2+1r")), ("o_fill", "i32", ("Er", "KOG2r")),
    ("o_idx", "i32", ("Er", "OLr")), ("o_x", "f32", ("Er", "OLr")),
    ("o_y", "f32", ("Er", "OLr")),
    ("claims", "i32", ("Er", "CLr")),  # pucks claimed this tick, in arbitrary order
    ("n_claims", "i32", ("Er",)),
    # [0]: the most claims of any environment this tick; [1]: some environment needs a full
    # puck-grid sort this tick (the bounds of the consume and sort loops)
    ("tick_flags", "i32", (2,)),
    ("s_acc", "i32", ("Er", "2K+1r")),
    # the in-tick full sort's scratch (GridsMixin.merge_puck_grids_parallel)
    ("m_start", "i32", ("Er", "KG2+1r")), ("m_idx", "i32", ("Er", "Pr")),
    ("m_x", "f32", ("Er", "Pr")), ("m_y", "f32", ("Er", "Pr")),
    # 1 if no body is within collision reach this tick (found by the sonar's loop)
    ("move_free", "i8", ("Er", "Nr")),
    # scratch for permuting robots (robot-parallel driver)
    ("tmp_f", "f32", ("Er", "Nr")), ("tmp_i", "i32", ("Er", "Nr")),
    ("tmp_h", "i8", ("Er", "Nr", "Hr")), ("tmp_k", "i32", ("Er", "Nr", "Kr")),
    # walls and obstacles (lmms.kernels.walls; one slot each for the paper's empty circle):
    # capsules (segment a-b, radius; 1: an edge of a closed boundary), the wall grid's cell
    # lists, and each cell's reference point with its floor status
    ("w_ax", "f32", ("WC",)), ("w_ay", "f32", ("WC",)), ("w_bx", "f32", ("WC",)),
    ("w_by", "f32", ("WC",)), ("w_r", "f32", ("WC",)), ("w_par", "i32", ("WC",)),
    ("w_start", "i32", ("WG2+1",)), ("w_idx", "i32", ("WL",)),
    ("w_refx", "f32", ("WG2",)), ("w_refy", "f32", ("WG2",)), ("w_floor", "i32", ("WG2",)),
    # metrics (lmms.kernels.sampling)
    ("m_samp", "i32", ("E", "S", "SLOTS")), ("acc_collected", "i32", ("E", "K")),
    ("m_switches", "i32", ("E", "W")), ("m_totals", "i64", ("E", N_TOTALS)),
    ("m_intervals", "i64", ("E", N_INTERVAL_STATS)),
    # puck sources (lmms.kernels.walls; one slot each for the paper's empty circle, last so
    # that the fields above keep their places): how many, each one's region kind, its six
    # numbers, its first puck slot (and the end), its first polygon edge (and the end), and
    # the polygon edges
    ("src_n", "i32", (1,)), ("src_kind", "i32", ("SRC",)), ("src_f", "f32", ("SRC", 6)),
    ("src_lo", "i32", ("SRC+1",)), ("src_e", "i32", ("SRC+1",)), ("se_f", "f32", ("SE", 4)),
    # robots per task in each puck source's region (then in none) at each sample
    # (lmms.kernels.sampling; one slot for a world without walls)
    ("m_reg", "i32", ("Ew", "Sw", "REGw")),
    # the respawn's fallback cells (lmms.arena.fallbacks): their centres, each target's
    # first cell (and the end: the sources in order, then the whole floor), its cells' sides
    ("fb_x", "f32", ("FBw",)), ("fb_y", "f32", ("FBw",)), ("fb_lo", "i32", ("SRC+2",)),
    ("fb_h", "f32", ("SRC+1", 2)),
)


def dims(plan: ShapePlan, driver: str, K: int) -> dict[str, tuple[int, int]]:
    """Every named dimension of :data:`FIELDS` as (capacity, logical size) for a world of
    this shape plan, driver ("env" or "robot") and K tasks."""
    robot = driver == "robot"
    env = driver == "env"
    one = (1, 1)

    def both(fn):
        return (fn(plan.cap), fn(plan.size))

    def fixed(n):
        return (n, n)

    d = {
        "E": both(lambda s: s.E), "N": both(lambda s: s.N), "P": both(lambda s: s.P),
        "HP": both(lambda s: s.HP), "HR": both(lambda s: s.HR), "S": both(lambda s: s.S),
        "W": both(lambda s: s.W), "K": fixed(K), "SLOTS": fixed(3 * K + 1),
        "KG2": both(lambda s: K * s.G * s.G), "KG2+1": both(lambda s: K * s.G * s.G + 1),
        "RG2": both(lambda s: s.RG * s.RG), "RG2+1": both(lambda s: s.RG * s.RG + 1),
        "WC": both(lambda s: s.WC), "WL": both(lambda s: s.WL),
        "WG2": both(lambda s: s.WG * s.WG), "WG2+1": both(lambda s: s.WG * s.WG + 1),
        "SRC": both(lambda s: s.SRC), "SRC+1": both(lambda s: s.SRC + 1),
        "SRC+2": both(lambda s: s.SRC + 2),
        "SE": both(lambda s: s.SE),
    }
    robot_only = {
        "Er": both(lambda s: s.E), "Nr": both(lambda s: s.N), "Pr": both(lambda s: s.P),
        "Hr": both(lambda s: max(s.HP, s.HR)), "Kr": fixed(K),
        "RG2r": both(lambda s: s.RG * s.RG), "OLr": both(lambda s: s.OL),
        "KOG2r": both(lambda s: K * s.OG * s.OG),
        "KOG2+1r": both(lambda s: K * s.OG * s.OG + 1),
        "KG2+1r": both(lambda s: K * s.G * s.G + 1), "CLr": both(lambda s: s.CL),
        "2K+1r": fixed(2 * K + 1),
    }
    env_only = {"Ee": both(lambda s: s.E), "Ne": both(lambda s: s.N),
                "NBe": fixed(NEIGHBOURS_ENV)}
    walls = plan.cap.REG > 1  # a world with walls or puck sources
    walls_only = {"Ew": both(lambda s: s.E), "Sw": both(lambda s: s.S),
                  "REGw": both(lambda s: s.REG * K),
                  "FBw": fixed((MAX_SOURCES + 1) * FALLBACK_CELLS)}
    d.update({k: (v if walls else one) for k, v in walls_only.items()})
    d.update({k: (v if robot else one) for k, v in robot_only.items()})
    d.update({k: (v if env else one) for k, v in env_only.items()})
    return d


def resolve(named: dict[str, tuple[int, int]], shape) -> tuple[tuple[int, ...],
                                                               tuple[int, ...]]:
    """(capacity shape, logical shape) of a field's dimensions."""
    cap = tuple(d if isinstance(d, int) else named[d][0] for d in shape)
    size = tuple(d if isinstance(d, int) else named[d][1] for d in shape)
    return cap, size

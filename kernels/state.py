"""The world's Taichi fields, their allocation, state I/O and the robots' memory order.

Struct of arrays with a leading environment axis (as in VMAS): robots ``(E, N)``, pucks
``(E, P)``, histories ``(E, N, H)``. All fields of one world live in one SNode tree, freed by
:meth:`World.close` (a process has a limited number of trees).

The robot-parallel driver keeps robots in memory in spatial order (re-sorted every few
ticks); slot i then holds robot ``rid[e, i]``. Everything that depends on identity (random
streams, tie-breaks, sighting order) uses ``rid``, so the order in memory never changes a
result; :meth:`StateMixin.state` and friends put robots back in id order first.
"""

import numpy as np
import taichi as ti
from taichi.lang.util import to_numpy_type

from lmms.kernels import layout, sampling, shapes
from lmms.kernels.params import I32, Param

_DTYPE_BYTES = {ti.f32: 4, ti.i32: 4, ti.i8: 1, ti.i64: 8}
_DTYPES = {"f32": ti.f32, "i32": ti.i32, "i8": ti.i8, "i64": ti.i64}

# State-dict keys -> field attributes, in packing order: robot floats, robot ints, puck
# floats, puck ints. ``hc``/``hs`` are the heading's unit vector (cos, sin).
ROBOT_FLOAT_KEYS = (("rx", "rx"), ("ry", "ry"), ("hc", "head_cos"), ("hs", "head_sin"),
                    ("odo", "odo"), ("wtimer", "wtimer"), ("wrate", "wrate"))
ROBOT_INT_KEYS = (("task", "task"), ("alive", "alive"), ("wphase", "wphase"),
                  ("avoid_dir", "avoid_dir"), ("beh", "beh"), ("accept", "accept"),
                  ("last_obs", "last_obs"))
PUCK_FLOAT_KEYS = (("px", "px"), ("py", "py"))
PUCK_INT_KEYS = (("ptype", "ptype"),)
_PACKS = ((ROBOT_FLOAT_KEYS, np.float32), (ROBOT_INT_KEYS, np.int32),
          (PUCK_FLOAT_KEYS, np.float32), (PUCK_INT_KEYS, np.int32))
HISTORY_KEYS = ("ph_buf", "ph_head", "ph_len", "ph_cnt", "rh_buf", "rh_head", "rh_len",
                "rh_cnt")


@ti.func
def _unflat(i, shape: ti.template()):
    """The index (a vector) of flat row-major position ``i`` in a field of ``shape``."""
    if ti.static(len(shape) == 1):
        return ti.Vector([i])
    elif ti.static(len(shape) == 2):
        return ti.Vector([i // shape[1], i % shape[1]])
    else:
        return ti.Vector([i // (shape[1] * shape[2]), (i // shape[2]) % shape[1],
                          i % shape[2]])


class StateMixin:
    """Field allocation, state I/O and permutation. Mixed into :class:`World`."""

    # the logical sizes (:mod:`lmms.kernels.shapes`): what the kernels loop over, read at run
    # time, so that fields sized by size classes compile once for every size in the class
    E = Param(I32, doc="environments")
    N = Param(I32, doc="robot slots per environment (robots, and room for added ones)")
    P = Param(I32, doc="puck slots per environment")
    HPmax = Param(I32, doc="the widest puck history of the batch")
    HRmax = Param(I32, doc="the widest robot history of the batch")
    S = Param(I32, doc="samples per run, t = 0 included")
    W = Param(I32, doc="switch windows per run")
    G = Param(I32, doc="puck grid: cells along a side")
    G2 = Param(I32, doc="puck grid: cells (G^2)")
    RG = Param(I32, doc="robot grid: cells along a side (a multiple of TILE)")
    OG = Param(I32, doc="overflow grid: cells along a side")
    OG2 = Param(I32, doc="overflow grid: cells (OG^2)")
    OL = Param(I32, doc="overflow list: pucks it holds before a full sort")

    # ------------------------------------------------------------------ shapes

    def _plan_shapes(self) -> None:
        """The shape plan (:func:`lmms.kernels.shapes.world_plan`, which the memory guard
        uses too): logical sizes as run-time parameters, capacities for the fields, and the
        named dimensions of :data:`lmms.kernels.layout.FIELDS`."""
        p = self.plan = shapes.world_plan(
            self.sc, self.E, self.HPmax, self.HRmax, self.N, self.P,
            overflow_min=self.overflow_min, exact=self._exact_shapes)
        z = p.size
        assert (z.E, z.N, z.P, z.S, z.W) == (self.E, self.N, self.P, self.S, self.W)
        self.G, self.RG, self.OG, self.OL = z.G, z.RG, z.OG, z.OL
        self.G2, self.OG2 = z.G * z.G, z.OG * z.OG
        self.cap = p.cap
        self._configure_grid_cells(p)
        self._configure_wall_grid(p)
        #: named dimensions: (capacity, logical size)
        self._dims = layout.dims(p, self.driver, self.K)

    # ------------------------------------------------------------------ allocation

    def _allocate(self) -> None:
        """Every field of the world (:data:`lmms.kernels.layout.FIELDS`, the parameters, the
        rule's table), in one SNode tree."""
        self._fb = ti.FieldsBuilder()
        self._nbytes = 0
        self._logical = {}
        self._fdims = {}
        self._io_order = []
        self._alloc_params()
        for name, dtype, dims in layout.FIELDS:
            setattr(self, name, self._field(_DTYPES[dtype], dims))
        self._alloc_rule()
        self._tree = self._fb.finalize()
        del self._fb
        self._group_io()
        self._closed = False
        self._ticks_since_sort = 0
        # every field but the parameters', for :meth:`_reset_fields`
        self._zero_list = [v for k, v in sorted(vars(self).items())
                           if isinstance(v, ti.Field) and k not in ("prm_f", "prm_i")]
        self._finish_params()
        self._fill_rule()
        self._fill_walls()
        self._fill_field(self.rg_on, 1)
        # what a permutation of the robots moves (robot-parallel driver)
        self._perm_f = [self.rx, self.ry, self.head_cos, self.head_sin, self.odo, self.wtimer,
                        self.wrate]
        self._perm_i = [self.task, self.alive, self.wphase, self.avoid_dir, self.beh,
                        self.accept, self.last_obs, self.rid, self.ph_head, self.ph_len,
                        self.rh_head, self.rh_len]
        self._perm_h = [self.ph_buf, self.rh_buf]
        self._perm_k = [self.ph_cnt, self.rh_cnt]
        # what state() / load_state() pack
        self._frf = [getattr(self, a) for _, a in ROBOT_FLOAT_KEYS]
        self._fri = [getattr(self, a) for _, a in ROBOT_INT_KEYS]
        self._fpf = [getattr(self, a) for _, a in PUCK_FLOAT_KEYS]
        self._fpi = [getattr(self, a) for _, a in PUCK_INT_KEYS]

    def _field(self, dtype, dims, counted: bool = True):
        """A dense field in this world's tree. ``dims``: each an int (a fixed length) or the
        name of a dimension of the shape plan (:meth:`_plan_shapes`), which sizes the field
        by its capacity and records its logical shape (:meth:`logical`). ``counted``: its
        bytes count in :meth:`nbytes` (the layout's fields; not the parameters' or the
        rule table's, which the memory guard leaves out too)."""
        cap, size = self._resolve(dims)
        if counted:
            self._nbytes += int(np.prod(cap)) * _DTYPE_BYTES[dtype]
        x = ti.field(dtype)
        self._fb.dense(ti.ij if len(cap) == 2 else (ti.i if len(cap) == 1 else ti.ijk),
                       cap).place(x)
        self._logical[id(x)] = size
        self._fdims[id(x)] = tuple(dims)
        self._io_order.append(x)
        return x

    # ------------------------------------------------------------------ field I/O

    #: fields per I/O group (Taichi warns when a static loop unrolls more than 32 times)
    IO_GROUP = 24

    def _group_io(self) -> None:
        """Bin the world's fields by dtype into groups of at most :data:`IO_GROUP` for the
        I/O kernels (:meth:`logical`, :meth:`store`).

        Why: ``Field.to_numpy`` / ``from_numpy`` compile (or load from the offline cache) one
        kernel per field, ~0.1-0.2 s each, in every program; a world has ~70 fields, and a
        snapshot, a checkpoint or a test reads many of them. These kernels serve every field
        of a group, chosen by a run-time index: a handful of kernels per engine."""
        by_dtype: dict = {}
        for f in self._io_order:
            by_dtype.setdefault(f.dtype, []).append(f)
        self._io_groups, self._io_index = [], {}
        for fs in by_dtype.values():
            for k in range(0, len(fs), self.IO_GROUP):
                group = tuple(fs[k:k + self.IO_GROUP])
                for q, f in enumerate(group):
                    self._io_index[id(f)] = (len(self._io_groups), q)
                self._io_groups.append(group)

    def _io_slot(self, f):
        """(group, index in it, flat size, NumPy dtype) of field ``f`` for the I/O kernels,
        or None when they cannot serve it (not a world field, or too large for an i32
        index): then Taichi's own ``to_numpy`` / ``from_numpy`` does."""
        where = self._io_index.get(id(f)) if hasattr(self, "_io_index") else None
        n = int(np.prod(f.shape))
        if where is None or n >= 2**31:
            return None
        return self._io_groups[where[0]], where[1], n, to_numpy_type(f.dtype)

    @ti.kernel
    def _io_get(self, fields: ti.template(), q: ti.i32, n: ti.i32,
                out: ti.types.ndarray(ndim=1)):
        # field ``fields[q]`` in row-major order into ``out`` (its capacity, flat)
        for i in range(n):
            for k in ti.static(range(len(fields))):
                if q == k:
                    out[i] = fields[k][_unflat(i, ti.static(fields[k].shape))]

    @ti.kernel
    def _io_set(self, fields: ti.template(), q: ti.i32, n: ti.i32,
                src: ti.types.ndarray(ndim=1), fill: ti.i32):
        # ``src`` (the capacity of ``fields[q]``, flat, row-major) into the field; with
        # ``fill`` = 1, ``src[0]`` into every slot (the same kernel zeroes a world's fields)
        for i in range(n):
            for k in ti.static(range(len(fields))):
                if q == k:
                    fields[k][_unflat(i, ti.static(fields[k].shape))] = src[i * (1 - fill)]

    def _read_field(self, f) -> np.ndarray:
        """Field ``f`` (its whole capacity) as NumPy."""
        slot = self._io_slot(f)
        if slot is None:
            return f.to_numpy()
        group, q, n, dt = slot
        out = np.empty(n, dt)
        self._io_get(group, q, n, out)
        return out.reshape(f.shape)

    def _write_field(self, f, a: np.ndarray) -> None:
        """Write ``a`` (field ``f``'s capacity shape) into ``f``."""
        slot = self._io_slot(f)
        if slot is None:
            f.from_numpy(np.ascontiguousarray(a))
            return
        group, q, n, dt = slot
        self._io_set(group, q, n, np.ascontiguousarray(a, dt).reshape(n), 0)

    def _fill_field(self, f, value) -> None:
        """Every slot of field ``f`` := ``value`` (through the I/O kernels when they serve
        ``f``: no kernel of its own)."""
        slot = self._io_slot(f)
        if slot is None:
            f.fill(value)
            return
        group, q, n, dt = slot
        self._io_set(group, q, n, np.full(1, value, dt), 1)

    def _reset_fields(self) -> None:
        """Every field as a newly allocated one holds it (zeros; ``rg_on`` 1): a world
        handed over from the pool starts exactly like a new one."""
        # one launch a field, of the I/O kernels the world has anyway (a kernel of their own
        # would be one more to compile or load for every engine in every program)
        for f in self._zero_list:
            self._fill_field(f, 0)
        self._fill_field(self.rg_on, 1)

    def _resolve(self, dims) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """(capacity shape, logical shape) of named dimensions (:meth:`_field`)."""
        return layout.resolve(self._dims, dims)

    def logical(self, f) -> np.ndarray:
        """Field ``f``'s logical part (what the world uses of its capacity) as NumPy."""
        return self._read_field(f)[tuple(slice(0, n) for n in self._logical[id(f)])]

    def store(self, f, a) -> None:
        """Write ``a`` (the logical shape of field ``f``) into ``f``; spare slots get 0."""
        a = np.asarray(a)
        if a.shape != self._logical[id(f)]:
            raise ValueError(f"array of shape {a.shape} for a field of logical shape "
                             f"{self._logical[id(f)]}")
        if a.shape == tuple(f.shape):
            self._write_field(f, a)
            return
        full = np.zeros(f.shape, a.dtype)
        full[tuple(slice(0, n) for n in a.shape)] = a
        self._write_field(f, full)

    # ------------------------------------------------------------------ state I/O

    def state(self) -> dict:
        """Copy of the world's state as NumPy arrays: robots (E, N) by robot id, pucks
        (E, P), ``tick`` (E,). ``hc``, ``hs`` are the heading's unit vector; ``heading``
        (rad) is derived from it."""
        self._to_logical()
        E, N, P = self.E, self.N, self.P
        shapes = ((E, N), (E, N), (E, P), (E, P))
        arrays = [np.zeros(shp + (len(keys),), dt)
                  for (keys, dt), shp in zip(_PACKS, shapes, strict=True)]
        tk = np.zeros(E, np.int32)
        self._get_state(*arrays, tk)
        st = {}
        for (keys, _), arr in zip(_PACKS, arrays, strict=True):
            for k, (name, _attr) in enumerate(keys):
                st[name] = arr[..., k].copy()
        st["tick"] = tk
        st["heading"] = np.arctan2(st["hs"], st["hc"])
        return st

    def load_state(self, st: dict) -> None:
        """Write back a state dict (all keys of :meth:`state`, or a subset). Positions in m.
        A ``heading`` entry (rad) that differs from atan2(hs, hc) replaces that robot's unit
        heading vector. Marks the puck grids for rebuilding. Histories and metrics are left
        as they are (see :meth:`clear`)."""
        cur = self.state()
        if "heading" in st:
            hc = np.asarray(st.get("hc", cur["hc"]), np.float32).copy()
            hs = np.asarray(st.get("hs", cur["hs"]), np.float32).copy()
            h = np.asarray(st["heading"], np.float64)
            changed = h != np.arctan2(hs, hc)
            hc[changed] = np.cos(h[changed])
            hs[changed] = np.sin(h[changed])
            st = dict(st, hc=hc, hs=hs)
        unknown = set(st) - set(cur)
        if unknown:
            raise KeyError(f"unknown state keys: {sorted(unknown)}")
        packs = []
        for keys, dtype in _PACKS:
            packs.append(np.ascontiguousarray(
                np.stack([np.asarray(st.get(k, cur[k]), dtype) for k, _ in keys], axis=-1)))
        tk = np.ascontiguousarray(np.asarray(st.get("tick", cur["tick"]), np.int32))
        self._set_state(*packs, tk)

    def histories(self) -> dict:
        """Ring buffers, heads, lengths and running counts of both histories (NumPy), by
        robot id (see :mod:`lmms.kernels.histories`)."""
        self._to_logical()
        return {k: self.logical(getattr(self, k)) for k in HISTORY_KEYS}

    @ti.kernel
    def _get_state(self, rf: ti.types.ndarray(), ri: ti.types.ndarray(),
                   pf: ti.types.ndarray(), pi: ti.types.ndarray(), tk: ti.types.ndarray()):
        for e in range(self.E):
            tk[e] = self.tick[e]
            for i in range(self.N):
                for k in ti.static(range(len(self._frf))):
                    rf[e, i, k] = self._frf[k][e, i]
                for k in ti.static(range(len(self._fri))):
                    ri[e, i, k] = self._fri[k][e, i]
            for p in range(self.P):
                for k in ti.static(range(len(self._fpf))):
                    pf[e, p, k] = self._fpf[k][e, p]
                for k in ti.static(range(len(self._fpi))):
                    pi[e, p, k] = self._fpi[k][e, p]

    @ti.kernel
    def _set_state(self, rf: ti.types.ndarray(), ri: ti.types.ndarray(),
                   pf: ti.types.ndarray(), pi: ti.types.ndarray(), tk: ti.types.ndarray()):
        for e in range(self.E):
            self.tick[e] = tk[e]
            for i in range(self.N):
                self.rid[e, i] = i
                for k in ti.static(range(len(self._frf))):
                    self._frf[k][e, i] = rf[e, i, k]
                for k in ti.static(range(len(self._fri))):
                    self._fri[k][e, i] = ri[e, i, k]
            for p in range(self.P):
                for k in ti.static(range(len(self._fpf))):
                    self._fpf[k][e, p] = pf[e, p, k]
                for k in ti.static(range(len(self._fpi))):
                    self._fpi[k][e, p] = pi[e, p, k]
                self.pclaim[e, p] = self.N
            self.g_dirty[e] = 1

    @ti.kernel
    def _clear_kernel(self, mask: ti.types.ndarray()):
        for e in range(self.E):
            if mask[e] != 0:
                for i in range(self.N):
                    self.ph_head[e, i] = 0
                    self.ph_len[e, i] = 0
                    self.rh_head[e, i] = 0
                    self.rh_len[e, i] = 0
                    for h in range(self.HPmax):
                        self.ph_buf[e, i, h] = ti.i8(0)
                    for h in range(self.HRmax):
                        self.rh_buf[e, i, h] = ti.i8(0)
                    for k in range(self.K):
                        self.ph_cnt[e, i, k] = 0
                        self.rh_cnt[e, i, k] = 0
                for s in range(self.S):
                    for k in range(self.N_SLOTS):
                        self.m_samp[e, s, k] = 0
                    self.clear_regions(e, s)
                for k in range(self.K):
                    self.acc_collected[e, k] = 0
                for w in range(self.W):
                    self.m_switches[e, w] = 0
                for k in range(sampling.N_TOTALS):
                    self.m_totals[e, k] = ti.i64(0)
                for k in range(sampling.N_INTERVAL_STATS):
                    self.m_intervals[e, k] = ti.i64(0)
                for p in range(self.P):
                    self.pclaim[e, p] = self.N
                self.rebuild_grid(e)
                self.sample(e, self.tick[e] // self.ticks_per_sample)

    # ------------------------------------------------------------------ memory order

    def _to_logical(self) -> None:
        """Put robots back in id order (slot i holds robot i): before reading or writing
        state from Python."""
        if self.driver == "robot":
            self._perm_logical()
            self._permute()
            self._ticks_since_sort = 0

    def _sort_spatially(self) -> None:
        """Robot-parallel driver: store robots in grid-cell order for memory locality."""
        self._perm_spatial()
        self._permute()

    @ti.kernel
    def _perm_logical(self):
        for e, i in ti.ndrange(self.E, self.N):
            self.perm[e, self.rid[e, i]] = i

    @ti.func
    def _history_width(self, q: ti.template()):
        """Width of ``_perm_h[q]``'s ring buffers: the puck (0) or robot (1) history's."""
        w = 0
        if ti.static(q == 0):
            w = self.HPmax
        else:
            w = self.HRmax
        return w

    @ti.kernel
    def _permute(self):
        """Slot k takes what slot perm[e, k] held, for every per-robot field."""
        for q in ti.static(range(len(self._perm_f))):
            for e, k in ti.ndrange(self.E, self.N):
                self.tmp_f[e, k] = self._perm_f[q][e, self.perm[e, k]]
            for e, k in ti.ndrange(self.E, self.N):
                self._perm_f[q][e, k] = self.tmp_f[e, k]
        for q in ti.static(range(len(self._perm_i))):
            for e, k in ti.ndrange(self.E, self.N):
                self.tmp_i[e, k] = self._perm_i[q][e, self.perm[e, k]]
            for e, k in ti.ndrange(self.E, self.N):
                self._perm_i[q][e, k] = self.tmp_i[e, k]
        for q in ti.static(range(len(self._perm_h))):
            for e, k in ti.ndrange(self.E, self.N):
                for h in range(self._history_width(q)):
                    self.tmp_h[e, k, h] = self._perm_h[q][e, self.perm[e, k], h]
            for e, k in ti.ndrange(self.E, self.N):
                for h in range(self._history_width(q)):
                    self._perm_h[q][e, k, h] = self.tmp_h[e, k, h]
        for q in ti.static(range(len(self._perm_k))):
            for e, k in ti.ndrange(self.E, self.N):
                for c in range(self.K):
                    self.tmp_k[e, k, c] = self._perm_k[q][e, self.perm[e, k], c]
            for e, k in ti.ndrange(self.E, self.N):
                for c in range(self.K):
                    self._perm_k[q][e, k, c] = self.tmp_k[e, k, c]

"""Run-time numbers of the kernels: what a kernel reads is data, not code.

Taichi's offline cache keys a compiled kernel by its code, and a Python number that a kernel
reads at trace time (``self.dt``, ``self.R``) is a literal in that code: a new seed, time step,
radius or speed would be a new kernel to compile. So every number of a world that is neither a
size nor a code switch is declared here as a :class:`Param` on the world's class:

- on the host (Python scope) it reads as the plain number (a ``float``, an ``int``, or a list
  of floats), which placement, perturbations and the runner use as before;
- inside a kernel it reads as a load from one of the world's two small parameter fields,
  ``prm_f`` (float32) and ``prm_i`` (int32), filled from the host when the world is built.

Same results, bit for bit: a host number that a kernel used to see as a literal was rounded
once to float32, and so is the field's copy. Where two numbers used to meet at trace time
(``self.R - self.RR``, ``(2.0 * self.RR) ** 2``), Python folded them in double precision
before the one rounding; in a kernel, two float32 loads would be combined in float32 instead.
Such a derived value is therefore a parameter of its own, computed on the host in double
(``r_lim``, ``body_d2``). To keep that rule from being broken by accident, a float parameter
read inside a kernel refuses to be combined with another compile-time number (a Python number
or another parameter): tracing such a kernel raises :class:`ParamFoldError`, naming the
parameter. Combining it with run-time values (``vc * self.dt``) is what it is for.

Integer parameters (the seed, cadences in ticks, the logical sizes of padded fields) combine
freely: integer arithmetic is exact either way.

A *specialised* world (``World(specialize=True)``, which the runner picks for long runs) reads
every parameter as the literal it is, as kernels did before they were shared: its kernels
compile for its own numbers and exact sizes, and step faster (a field load per number costs
the env-parallel driver about a quarter of its speed at the paper's 20 robots;
``benchmarks/README.md``, "Compile cost"). The results are the same, bit for bit.
"""

from __future__ import annotations

import numpy as np
import taichi as ti
from taichi.lang import impl
from taichi.lang.expr import Expr

F32 = "f32"
I32 = "i32"


class ParamFoldError(TypeError):
    """A kernel combines a float parameter with another compile-time number (module
    docstring): give the combination a parameter of its own, computed on the host."""


def _is_compile_time(other) -> bool:
    return isinstance(other, (int, float, np.number, _ParamF32, _ParamI32)) and not isinstance(
        other, bool)


class _ParamF32(Expr):
    """A float parameter as read inside a kernel: a field load that refuses trace-time folds."""

    _param_name = "?"

    def __hash__(self):
        return Expr.__hash__(self)


class _ParamI32(Expr):
    """An integer parameter as read inside a kernel (folds with integers are exact)."""

    def __hash__(self):
        return Expr.__hash__(self)


def _guarded(name: str):
    base = getattr(Expr, name)

    def op(self, *args):
        for o in args:
            if _is_compile_time(o) and (isinstance(self, _ParamF32) or isinstance(
                    o, (float, np.floating, _ParamF32))):
                raise ParamFoldError(
                    f"kernel parameter {getattr(self, '_param_name', '?')!r} is combined "
                    f"({name}) with the compile-time value {getattr(o, '_param_name', o)!r}: "
                    "compute the combination on the host in double and make it a parameter "
                    "of its own (lmms.kernels.params)")
        return base(self, *args)

    op.__name__ = name
    return op


for _name in ("__add__", "__radd__", "__sub__", "__rsub__", "__mul__", "__rmul__",
              "__truediv__", "__rtruediv__", "__floordiv__", "__rfloordiv__", "__mod__",
              "__rmod__", "__pow__", "__rpow__", "__le__", "__lt__", "__ge__", "__gt__",
              "__eq__", "__ne__"):
    setattr(_ParamF32, _name, _guarded(_name))
    setattr(_ParamI32, _name, _guarded(_name))


class Param:
    """A world attribute that kernels read at run time (module docstring).

    ``kind``: :data:`F32` or :data:`I32`; ``length``: None for a scalar, else the attribute is
    a list (its length is code: it sizes ``ti.static`` loops, e.g. the sonar's sectors)."""

    def __init__(self, kind: str = F32, vector: bool = False, doc: str = ""):
        self.kind = kind
        self.vector = vector
        self.__doc__ = doc

    def __set_name__(self, owner, name):
        self.name = name

    def __get__(self, obj, objtype=None):
        if obj is None:
            return self
        try:
            value = obj.__dict__["_prm_host"][self.name]
        except KeyError:
            raise AttributeError(f"parameter {self.name!r} is not set yet") from None
        if not impl.inside_kernel() or obj.__dict__.get("_specialize"):
            return value  # on the host, or compiled in as a literal (a specialised world)
        return obj._param_load(self)

    def __set__(self, obj, value):
        host = obj.__dict__.setdefault("_prm_host", {})
        if self.vector:
            value = [float(v) if self.kind == F32 else int(v) for v in value]
        else:
            value = float(value) if self.kind == F32 else int(value)
        host[self.name] = value
        if obj.__dict__.get("_prm_layout") is not None:
            obj._upload_params()


class Switch(Param):
    """A code switch that kernels read at run time: an integer choice (0/1 for on/off, or an
    enumeration's index) that selects a branch of the code, as a :class:`Param` of kind
    :data:`I32`. Kernels test it with a plain ``if`` (``if self.cam_random:``), not with
    ``ti.static``: in a shared world it is a load and the branch is taken at run time, so
    every choice runs on one compiled kernel (the test suite and a study over sensing options
    compile one engine, not one per combination); in a specialised world it is the literal,
    and Taichi's optimiser removes the branch not taken. A switch off runs exactly the
    arithmetic of the code without the feature: the same results, bit for bit.

    Only switches whose branches guard a feature's extra work are run-time; what changes a
    hot loop's form (the cone test's two shapes, the drivers' candidate searches) stays
    compiled in (``ti.static``)."""

    def __init__(self, doc: str = ""):
        super().__init__(I32, doc=doc)


class ParamsMixin:
    """The parameter fields and their layout. Mixed into :class:`lmms.kernels.world.World`.

    The layout (each parameter's slot) is fixed per world class, by name: scalars first, then
    vectors in name order, so that the loads a kernel's code holds, and with them its cache
    key, depend only on which parameters exist and how long the vectors are."""

    @classmethod
    def _params(cls) -> dict[str, Param]:
        out = {}
        for klass in reversed(cls.__mro__):
            for k, v in vars(klass).items():
                if isinstance(v, Param):
                    out[k] = v
        return out

    def _param_layout(self) -> dict[str, tuple[int, int]]:
        """name -> (first slot, length) in its kind's field."""
        layout = {}
        nxt = {F32: 0, I32: 0}
        params = self._params()
        host = self.__dict__.get("_prm_host", {})
        order = sorted(params, key=lambda n: (params[n].vector, n))
        for name in order:
            p = params[name]
            if name not in host:
                raise AttributeError(f"kernel parameter {name!r} was never set")
            n = len(host[name]) if p.vector else 1
            layout[name] = (nxt[p.kind], n)
            nxt[p.kind] += n
        self._prm_sizes = (max(1, nxt[F32]), max(1, nxt[I32]))
        return layout

    def _alloc_params(self) -> None:
        """The two parameter fields (call inside :meth:`_allocate`)."""
        self._prm_layout_pending = self._param_layout()
        nf, ni = self._prm_sizes
        self.prm_f = self._field(ti.f32, (nf,), counted=False)
        self.prm_i = self._field(ti.i32, (ni,), counted=False)

    def _upload_params(self) -> None:
        """Copy every parameter's host value into the fields (rounded once to float32)."""
        params = self._params()
        layout = self._param_layout()
        if layout != self._prm_layout:
            raise ValueError("a parameter vector changed length after the world was built: "
                             "its length is code")
        f = np.zeros(self._prm_sizes[0], np.float64)
        i = np.zeros(self._prm_sizes[1], np.int64)
        host = self.__dict__["_prm_host"]
        for name, (at, n) in layout.items():
            dst = f if params[name].kind == F32 else i
            dst[at:at + n] = host[name] if params[name].vector else [host[name]]
        # the host class's field writer (StateMixin's shared I/O kernels), or Taichi's own
        write = getattr(self, "_write_field", None) or (lambda fld, a: fld.from_numpy(a))
        write(self.prm_f, f.astype(np.float32))
        write(self.prm_i, i.astype(np.int32))

    def _finish_params(self) -> None:
        """After the tree is finalised: fix the layout and fill the fields."""
        self._prm_layout = self._prm_layout_pending
        del self._prm_layout_pending
        self._upload_params()

    def _param_load(self, p: Param):
        """Inside a kernel: the load(s) of parameter ``p``."""
        at, n = self._prm_layout[p.name]
        field, cls = (self.prm_f, _ParamF32) if p.kind == F32 else (self.prm_i, _ParamI32)

        def one(k):
            x = cls(impl.subscript(None, field, at + k))
            x._param_name = p.name
            return x

        return [one(k) for k in range(n)] if p.vector else one(0)

    def params(self) -> dict:
        """Every run-time parameter of this world by name, as the host holds it."""
        return dict(self.__dict__.get("_prm_host", {}))

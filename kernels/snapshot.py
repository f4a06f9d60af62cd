"""The world's complete state as plain arrays, for checkpoints.

:meth:`SnapshotMixin.snapshot` copies every Taichi field of the world (robots, histories,
pucks, grids, the in-kernel metrics so far, scratch) into NumPy arrays, with robots in id
order; :meth:`SnapshotMixin.restore` writes such a copy back into a world built from the same
scenario, capacities, history lengths and driver. Nothing else is needed to continue exactly:
every random draw is a counter-based hash of (seed, run, entity, tick, purpose), so there is
no generator state, and the robots' order in memory never changes a result.
"""

import numpy as np
import taichi as ti
from taichi.lang.util import to_numpy_type


class SnapshotMixin:
    """Copy out and restore every field. Mixed into :class:`World`."""

    def _named_fields(self) -> list[tuple[str, ti.Field]]:
        """Every Taichi field this world holds, by attribute name, in name order (but the
        run-time parameters', which come from the scenario: :mod:`lmms.kernels.params`)."""
        return sorted((k, v) for k, v in vars(self).items()
                      if isinstance(v, ti.Field) and k not in ("prm_f", "prm_i"))

    def snapshot(self) -> dict[str, np.ndarray]:
        """A copy of every field's logical part (robots in id order; spare slots of the size
        classes left out), keyed by field name."""
        self._to_logical()
        return {name: self.logical(f) for name, f in self._named_fields()}

    def restore(self, snap: dict[str, np.ndarray]) -> None:
        """Write back a :meth:`snapshot` of a world of the same logical shape. Raises
        ValueError, naming the field, when a field is missing or has another shape or type."""
        for name, f in self._named_fields():
            if name not in snap:
                raise ValueError(f"snapshot has no field {name!r}")
            a = np.asarray(snap[name])
            want = np.dtype(to_numpy_type(f.dtype))
            shape = self._logical[id(f)]
            if a.shape != shape or a.dtype != want:
                raise ValueError(f"snapshot field {name!r} is {a.dtype}{list(a.shape)}, the "
                                 f"world's is {want}{list(shape)}")
            self.store(f, a)
        self._ticks_since_sort = 0  # robots are in id order, as after _to_logical

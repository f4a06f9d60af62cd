"""Hand-placed robots and pucks in a world's state arrays (``World.state()`` dicts), for tests
that set a scene up and load it (``World.load_state``)."""

import math

import numpy as np


def put_robot(st: dict, e: int, i: int, x: float, y: float, heading: float = 0.0,
              task: int = 0, odo: float = 0.0) -> None:
    """Robot slot ``i`` of environment ``e`` alive at (x, y) m, facing ``heading`` rad (its
    cos/sin and the float32 angle the kernels keep), on ``task`` with odometer ``odo`` m."""
    st["alive"][e, i] = 1
    st["rx"][e, i], st["ry"][e, i] = x, y
    st["hc"][e, i], st["hs"][e, i] = math.cos(heading), math.sin(heading)
    st["heading"][e, i] = np.arctan2(np.float32(math.sin(heading)),
                                     np.float32(math.cos(heading)))
    st["task"][e, i] = task
    st["odo"][e, i] = odo


def put_puck(st: dict, e: int, p: int, x: float, y: float, kind: int) -> None:
    """Puck slot ``p`` of environment ``e`` at (x, y) m, of type ``kind``."""
    st["px"][e, p], st["py"][e, p], st["ptype"][e, p] = x, y, kind

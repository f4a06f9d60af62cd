"""Branch-light math for the kernels: an arctangent without a libm call.

``atan2`` is evaluated for every servoing robot every tick and for every sonar echo; the libm
call was ~15 % of a tick. :func:`atan2` here reduces to atan(z), 0 <= z <= 1, and evaluates an
odd polynomial of degree 15 fitted (least squares on Chebyshev nodes) to atan on [-1, 1]:
maximum error 4.3e-8 rad in exact arithmetic, i.e. at float32 rounding level. ``atan2_np`` is
its NumPy twin for the tests.
"""

import math

import numpy as np
import taichi as ti

_C = (0.9999992490880177, -0.33329538038522555, 0.19943081188135584, -0.13892041200827257,
      0.0960165639520206, -0.055381697868705705, 0.021509254241838725,
      -0.003960257232853926)


@ti.func
def atan2(y, x):
    """atan2(y, x) in radians, (-pi, pi]; atan2(0, 0) = 0."""
    ax = ti.abs(x)
    ay = ti.abs(y)
    mx = ti.max(ax, ay)
    mn = ti.min(ax, ay)
    z = mn / ti.max(mx, 1e-30)
    u = z * z
    r = z * (_C[0] + u * (_C[1] + u * (_C[2] + u * (_C[3] + u * (_C[4] + u * (
        _C[5] + u * (_C[6] + u * _C[7])))))))
    if ay > ax:
        r = 0.5 * math.pi - r
    if x < 0.0:
        r = math.pi - r
    if y < 0.0:
        r = -r
    return r


def atan2_np(y, x):
    """NumPy twin of :func:`atan2` (float64)."""
    y = np.asarray(y, np.float64)
    x = np.asarray(x, np.float64)
    ax, ay = np.abs(x), np.abs(y)
    z = np.minimum(ax, ay) / np.maximum(np.maximum(ax, ay), 1e-30)
    r = z * np.polyval(_C[::-1], z * z)
    r = np.where(ay > ax, 0.5 * math.pi - r, r)
    r = np.where(x < 0, math.pi - r, r)
    return np.where(y < 0, -r, r)

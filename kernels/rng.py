"""Counter-based random numbers for the kernels.

Every draw is a pure function of (seed, run, entity, tick, purpose): no generator state, so
results do not depend on thread count, launch order or driver. The mixer is the 32-bit
"lowbias32" finaliser (Chris Wellons' hash-prospector), applied once per key word; its output
passes the usual avalanche tests, which is all a simulation RNG keyed by counters needs.

``hash_np`` is a NumPy twin used by the tests to check the Taichi version bit for bit.
"""


import numpy as np
import taichi as ti

# Purposes: one stream per kind of draw, so adding a draw never shifts another.
OBSERVE_SWITCH = 1
WANDER_DURATION = 2
WANDER_RATE = 3
WANDER_SIGN = 4
# 5: behaviours.AVOID_SIGN
# Noisy sensing (draws keyed also by the object seen: :func:`uniform_of`); none of them is
# drawn with the paper's perfect sensors, whose kernels compile without them.
DETECT_PUCK = 6  # is puck `other` in the cone recorded at this observation?
DETECT_ROBOT = 7  # is the beacon of robot `other` recorded?
MISCLASSIFY_PUCK = 8  # is the recorded puck's colour misread (and as which)?
MISCLASSIFY_ROBOT = 9  # is the recorded beacon's colour misread (and as which)?
ODOMETRY_SCALE = 10  # the odometer's scale error over one observation interval (hash5)
OBSERVE_TARGET = 11  # K > 2: which task a robot that leaves its task goes to
RESPAWN_BASE = 16  # RESPAWN_BASE + 2 * attempt (+1 for the second coordinate)
# a failed respawn's fallback (walls only): FALLBACK_BASE + 3 * try (+1, +2: the jitter)
FALLBACK_BASE = 1024

_M1 = 0x7FEB352D
_M2 = 0x846CA68B
_GOLDEN = 0x9E3779B9


@ti.func
def _mix(h: ti.u32) -> ti.u32:
    h ^= h >> ti.u32(16)
    h *= ti.u32(_M1)
    h ^= h >> ti.u32(15)
    h *= ti.u32(_M2)
    h ^= h >> ti.u32(16)
    return h


@ti.func
def hash5(seed: ti.u32, run: ti.i32, entity: ti.i32, tick: ti.i32, purpose: ti.i32) -> ti.u32:
    """32-bit hash of the five key words."""
    h = _mix(seed ^ ti.u32(_GOLDEN))
    h = _mix(h ^ ti.cast(run, ti.u32))
    h = _mix(h ^ ti.cast(entity, ti.u32))
    h = _mix(h ^ ti.cast(tick, ti.u32))
    h = _mix(h ^ ti.cast(purpose, ti.u32))
    return h


@ti.func
def uniform(seed: ti.u32, run: ti.i32, entity: ti.i32, tick: ti.i32, purpose: ti.i32) -> ti.f32:
    """Uniform float in [0, 1) with 24 random bits (exactly representable in f32)."""
    h = hash5(seed, run, entity, tick, purpose)
    return ti.cast(h >> ti.u32(8), ti.f32) * ti.f32(1.0 / 16777216.0)


@ti.func
def uniform_of(seed: ti.u32, run: ti.i32, entity: ti.i32, tick: ti.i32, purpose: ti.i32,
               other: ti.i32) -> ti.f32:
    """Uniform float in [0, 1) keyed by a sixth word ``other``: a draw about a pair of
    entities (robot ``entity`` observing object ``other`` at ``tick``), so each pair gets its
    own stream without packing two indices into one 32-bit word."""
    h = _mix(hash5(seed, run, entity, tick, purpose) ^ ti.cast(other, ti.u32))
    return ti.cast(h >> ti.u32(8), ti.f32) * ti.f32(1.0 / 16777216.0)


def _mix_np(h: np.ndarray) -> np.ndarray:
    h = h.astype(np.uint64) & 0xFFFFFFFF
    h ^= h >> 16
    h = (h * _M1) & 0xFFFFFFFF
    h ^= h >> 15
    h = (h * _M2) & 0xFFFFFFFF
    h ^= h >> 16
    return h


def hash_np(seed, run, entity, tick, purpose) -> np.ndarray:
    """NumPy reference of :func:`hash5` (uint32 results as uint64 array)."""
    m = 0xFFFFFFFF
    h = _mix_np(np.asarray(seed, dtype=np.uint64) ^ _GOLDEN)
    for word in (run, entity, tick, purpose):
        h = _mix_np(h ^ (np.asarray(word, dtype=np.int64).astype(np.uint64) & m))
    return h


def uniform_np(seed, run, entity, tick, purpose) -> np.ndarray:
    """NumPy reference of :func:`uniform` (float64 holding the same f32 value)."""
    return (hash_np(seed, run, entity, tick, purpose) >> 8).astype(np.float64) / 16777216.0


def uniform_of_np(seed, run, entity, tick, purpose, other) -> np.ndarray:
    """NumPy reference of :func:`uniform_of` (float64 holding the same f32 value)."""
    h = _mix_np(hash_np(seed, run, entity, tick, purpose)
                ^ (np.asarray(other, dtype=np.int64).astype(np.uint64) & 0xFFFFFFFF))
    return (h >> 8).astype(np.float64) / 16777216.0

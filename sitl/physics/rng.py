"""Counter-based random numbers: a pure function of (seed, vehicle_id, step, k).

There is no generator state. Every draw hashes its four integer coordinates with a
splitmix64-style chain (one full 64-bit avalanche per coordinate), so

* the same arguments give the same number, always, compiled or interpreted;
* different seeds, vehicles, steps or draw indices ``k`` give independent streams;
* a simulation can be replayed or resumed at any step without stored RNG state.

Arguments are integers; they may arrive as float64 holding integer values (taken
from a state array) and are cast with ``int()``; valid range ``-2**63 .. 2**63 - 1``
(floats: exact integers, ``|x| <= 2**53``). They are reduced to 64 bits in two's
complement, so negative values are allowed too.

Exactness: the 64-bit wrap-around arithmetic is done on ``np.uint64`` values split
into 32-bit halves, so no operation ever overflows. The one code path is therefore
exact both under numba (where uint64 would wrap anyway) and interpreted (where NumPy
scalars would warn on overflow); the results are bit-identical.

Convention for callers: the draw index ``k`` names a purpose inside one step
(e.g. turbulence uses ``k = 1000 .. 1009``, see :mod:`sitl.physics.environment.wind`); ``uniform``
and ``normal`` with the same ``k`` are independent of each other.
"""

import math

import numpy as np

from sitl.physics.jit import kernel

_ZERO = np.uint64(0)
_M32 = np.uint64(0xFFFFFFFF)
_S12 = np.uint64(12)
_S27 = np.uint64(27)
_S30 = np.uint64(30)
_S31 = np.uint64(31)
_S32 = np.uint64(32)

# splitmix64 finaliser multipliers and per-stage additive constants (odd, well mixed).
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_GAMMA_SEED = np.uint64(0x9E3779B97F4A7C15)
_GAMMA_VEHICLE = np.uint64(0xD1B54A32D192ED03)
_GAMMA_STEP = np.uint64(0x8CB92BA72F3D8DD7)
_GAMMA_K = np.uint64(0xAEF17502108EF2D9)

# Domain separation: the kind of draw is mixed into the last stage.
_DOM_UNIFORM = np.uint64(0x0123456789ABCDEF)
_DOM_NORMAL_A = np.uint64(0x5851F42D4C957F2D)
_DOM_NORMAL_B = np.uint64(0x14057B7EF767814F)

_TWO_POW_M52 = 2.0**-52
_TWO_PI = 2.0 * math.pi


@kernel
def _unit(seed, vehicle_id, step, k, domain):
    """Hash of the four coordinates and a domain constant -> float in (0, 1).

    Each coordinate is reduced to 64 bits (two's complement) and absorbed in turn:
    ``h = mix((h ^ word) + gamma_i)`` (the first stage without ``h``, the last with the
    domain XORed in), ``mix`` being the splitmix64 finaliser and all arithmetic mod
    2**64. The top 52 bits ``m`` of the final ``h`` give ``(m + 0.5) / 2**52``.
    Written as one function without calls so that no uint64 crosses a function
    boundary (interpreted callers of compiled kernels would box it as a Python int).
    """
    v = int(seed)
    w0 = (np.uint64((v >> 32) & 0xFFFFFFFF) << _S32) | np.uint64(v & 0xFFFFFFFF)
    v = int(vehicle_id)
    w1 = (np.uint64((v >> 32) & 0xFFFFFFFF) << _S32) | np.uint64(v & 0xFFFFFFFF)
    v = int(step)
    w2 = (np.uint64((v >> 32) & 0xFFFFFFFF) << _S32) | np.uint64(v & 0xFFFFFFFF)
    v = int(k)
    w3 = (np.uint64((v >> 32) & 0xFFFFFFFF) << _S32) | np.uint64(v & 0xFFFFFFFF)
    h = _ZERO
    for stage in range(4):
        if stage == 0:
            z = w0
            g = _GAMMA_SEED
        elif stage == 1:
            z = h ^ w1
            g = _GAMMA_VEHICLE
        elif stage == 2:
            z = h ^ w2
            g = _GAMMA_STEP
        else:
            z = h ^ w3 ^ domain
            g = _GAMMA_K
        # z = (z + g) mod 2**64, from 32-bit halves (no intermediate overflow)
        lo = (z & _M32) + (g & _M32)
        hi = (z >> _S32) + (g >> _S32) + (lo >> _S32)
        z = ((hi & _M32) << _S32) | (lo & _M32)
        for j in range(2):
            if j == 0:
                z = z ^ (z >> _S30)
                m = _MIX1
            else:
                z = z ^ (z >> _S27)
                m = _MIX2
            # z = (z * m) mod 2**64, from 32-bit halves (each partial product < 2**64)
            z_lo = z & _M32
            z_hi = z >> _S32
            m_lo = m & _M32
            m_hi = m >> _S32
            lo = z_lo * m_lo
            mid = ((z_hi * m_lo) & _M32) + ((z_lo * m_hi) & _M32) + (lo >> _S32)
            z = ((mid & _M32) << _S32) | (lo & _M32)
        h = z ^ (z >> _S31)
    return (float(h >> _S12) + 0.5) * _TWO_POW_M52


@kernel
def uniform(seed, vehicle_id, step, k):
    """Uniform float in the open interval (0, 1), a pure function of its four integers.

    Resolution 2**-52; the smallest value is 2**-53 and the largest 1 - 2**-53.
    """
    return _unit(seed, vehicle_id, step, k, _DOM_UNIFORM)


@kernel
def normal(seed, vehicle_id, step, k):
    """Standard normal float (mean 0, std 1), a pure function of its four integers.

    Box-Muller (cosine branch) from two open-interval uniforms drawn in two separate
    hash domains, so ``normal(..., k)`` never shares bits with ``uniform(..., k')``.
    """
    u1 = _unit(seed, vehicle_id, step, k, _DOM_NORMAL_A)
    u2 = _unit(seed, vehicle_id, step, k, _DOM_NORMAL_B)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(_TWO_PI * u2)

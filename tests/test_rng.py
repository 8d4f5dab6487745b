"""Tests of the counter-based generator ``sitl.physics.rng``."""

import json

import numba
import numpy as np
import pytest
from conftest import run_interpreted

from sitl.physics import rng

N = 200_000

# (seed, vehicle_id, step, k) tuples covering ints, integer-valued floats, negatives and
# large values (up to 2**62) - the interesting cases for the 64-bit arithmetic.
CASES = [
    (0, 0, 0, 0),
    (1, 2, 3, 4),
    (1.0, 2.0, 3.0, 4),
    (-1, 0, 0, 0),
    (12345, -7, 2**40 + 3, 9),
    (2**62, 2**53, 2**31, 2**33),
    (float(2**52), 3.0, 1e6, 1000),
] + [(s, v, t, k) for s in (7, 99) for v in range(3) for t in range(0, 500, 37) for k in (0, 5)]


@numba.njit
def _fill_normal(seed, vid0, dvid, step0, dstep, k0, dk, n):
    out = np.empty(n)
    for i in range(n):
        out[i] = rng.normal(seed, vid0 + dvid * i, step0 + dstep * i, k0 + dk * i)
    return out


@numba.njit
def _fill_uniform(seed, vid0, dvid, step0, dstep, k0, dk, n):
    out = np.empty(n)
    for i in range(n):
        out[i] = rng.uniform(seed, vid0 + dvid * i, step0 + dstep * i, k0 + dk * i)
    return out


def _bits(x):
    return float(x).hex()


def test_same_arguments_same_numbers():
    a = _fill_normal(42, 3, 0, 0, 1, 0, 0, 1000)
    b = _fill_normal(42, 3, 0, 0, 1, 0, 0, 1000)
    assert a.tobytes() == b.tobytes()
    for case in CASES[:7]:
        assert _bits(rng.normal(*case)) == _bits(rng.normal(*case))
        assert _bits(rng.uniform(*case)) == _bits(rng.uniform(*case))
    # integer-valued floats (from a state array) are the same integers
    assert rng.normal(5.0, 2.0, 17.0, 3.0) == rng.normal(5, 2, 17, 3)
    assert rng.uniform(np.float64(5.0), 2, np.int64(17), 3) == rng.uniform(5, 2, 17, 3)
    # ... and every coordinate matters
    base = rng.normal(5, 2, 17, 3)
    for other in ((6, 2, 17, 3), (5, 3, 17, 3), (5, 2, 18, 3), (5, 2, 17, 4)):
        assert rng.normal(*other) != base


_MASK = 0xFFFFFFFFFFFFFFFF


def _reference_unit(seed, vehicle_id, step, k, domain):
    """The documented hash, in plain Python big-int arithmetic (independent code)."""

    def mix(z):
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK
        return z ^ (z >> 31)

    words = [int(x) & _MASK for x in (seed, vehicle_id, step, k)]
    gammas = [0x9E3779B97F4A7C15, 0xD1B54A32D192ED03, 0x8CB92BA72F3D8DD7, 0xAEF17502108EF2D9]
    h = mix((words[0] + gammas[0]) & _MASK)
    h = mix(((h ^ words[1]) + gammas[1]) & _MASK)
    h = mix(((h ^ words[2]) + gammas[2]) & _MASK)
    h = mix(((h ^ words[3] ^ domain) + gammas[3]) & _MASK)
    return ((h >> 12) + 0.5) * 2.0**-52


def test_hash_matches_big_integer_reference():
    """The 32-bit-halves arithmetic is exactly splitmix64 mod 2**64 (catches wrap bugs)."""
    for case in CASES:
        ref = _reference_unit(*case, int(rng._DOM_UNIFORM))
        assert _bits(rng.uniform(*case)) == _bits(ref), case
        assert _bits(rng._unit.py_func(*case, rng._DOM_UNIFORM)) == _bits(ref), case


def test_compiled_equals_interpreted_bit_for_bit():
    for case in CASES:
        assert _bits(rng._unit(*case, rng._DOM_NORMAL_A)) == _bits(
            rng._unit.py_func(*case, rng._DOM_NORMAL_A)
        ), case
        assert _bits(rng.uniform(*case)) == _bits(rng.uniform.py_func(*case)), case
        assert _bits(rng.normal(*case)) == _bits(rng.normal.py_func(*case)), case


_INTERPRETED_SCRIPT = """
import json, sys
from sitl.physics import rng
cases = json.loads(sys.argv[1])
print(json.dumps([[float(rng.uniform(*c)).hex(), float(rng.normal(*c)).hex()] for c in cases]))
"""


def test_fully_interpreted_equals_compiled():
    """With NUMBA_DISABLE_JIT=1 every helper runs in Python: must match, with no warnings."""
    cases = CASES[:60]
    out = run_interpreted("-W", "error", "-c", _INTERPRETED_SCRIPT, json.dumps(cases), timeout=120)
    interpreted = json.loads(out.stdout)
    compiled = [[_bits(rng.uniform(*c)), _bits(rng.normal(*c))] for c in cases]
    assert interpreted == compiled


def test_uniform_range_and_moments():
    u = _fill_uniform(3, 0, 0, 0, 1, 0, 0, N)
    assert np.all(u > 0.0) and np.all(u < 1.0)
    assert abs(u.mean() - 0.5) < 0.005
    assert abs(u.var() - 1.0 / 12.0) < 0.002
    counts = np.histogram(u, bins=20, range=(0.0, 1.0))[0]
    assert np.all(np.abs(counts / (N / 20) - 1.0) < 0.05)


def test_normal_mean_and_std():
    z = _fill_normal(11, 4, 0, 0, 1, 2, 0, N)
    assert abs(z.mean()) < 0.01
    assert abs(z.std() - 1.0) < 0.01
    # tails of a standard normal
    assert abs(np.mean(np.abs(z) > 1.96) - 0.05) < 0.003
    assert abs(np.mean(z**4) - 3.0) < 0.1


@pytest.mark.parametrize(
    "a, b",
    [
        # (seed, vid0, dvid, step0, dstep, k0, dk) of two streams indexed by i
        ((1, 0, 0, 0, 1, 0, 0), (1, 1, 0, 0, 1, 0, 0)),  # vehicle 0 vs 1, same steps
        ((1, 0, 1, 5, 0, 0, 0), (1, 1, 1, 5, 0, 0, 0)),  # neighbouring vehicles
        ((1, 0, 0, 0, 1, 0, 0), (1, 0, 0, 1, 1, 0, 0)),  # step i vs i + 1 (lag 1)
        ((1, 0, 0, 0, 2, 0, 0), (1, 0, 0, 1, 2, 0, 0)),  # even vs odd steps
        ((1, 0, 0, 0, 1, 0, 0), (1, 0, 0, 0, 1, 1, 0)),  # draw k = 0 vs 1
        ((1, 0, 0, 0, 1, 0, 0), (2, 0, 0, 0, 1, 0, 0)),  # seed 1 vs 2
        ((1, 0, 0, 7, 0, 0, 1), (1, 0, 0, 7, 0, 1, 1)),  # k and k + 1 within one step
    ],
)
def test_streams_uncorrelated(a, b):
    za = _fill_normal(*a, N)
    zb = _fill_normal(*b, N)
    assert abs(np.corrcoef(za, zb)[0, 1]) < 0.01
    # also in rank/uniform space
    ua = _fill_uniform(*a, N)
    ub = _fill_uniform(*b, N)
    assert abs(np.corrcoef(ua, ub)[0, 1]) < 0.01


def test_uniform_and_normal_with_same_k_are_independent():
    u = _fill_uniform(1, 0, 0, 0, 1, 0, 0, N)
    z = _fill_normal(1, 0, 0, 0, 1, 0, 0, N)
    assert abs(np.corrcoef(u, z)[0, 1]) < 0.01
    assert abs(np.corrcoef(u, np.abs(z))[0, 1]) < 0.01

"""Fleets: 1000 C172s in one parallel step give each vehicle bit for bit what it gives
alone; the compiled C172 agrees with the same functions run interpreted."""

import json
import os
import subprocess
import sys

import numpy as np

from sitl.physics import environment, integrators, units
from sitl.physics import state as S
from sitl.runtime import trim, vehicle_file

DT = 1.0 / 120.0


def _trimmed():
    v = vehicle_file.load("c172")
    env = environment.standard_env()
    h = 4000 * units.FT_M
    _T, p_pa, rho, *_ = environment.air(h, env.params)
    t = trim.trim(v.model, env, trim.tas_from_cas(100 * units.KT_MPS, p_pa, rho), h)
    return v.model, env, t


def test_vehicle_alone_equals_vehicle_in_a_parallel_batch_of_1000():
    model, env, t = _trimmed()
    rng = np.random.default_rng(7)
    n = 1000
    xs = np.tile(t.x, (n, 1))
    us = np.tile(t.u, (n, 1))
    xs[:, S.OMEGA : S.OMEGA + 3] += rng.normal(0.0, 0.05, (n, 3))  # each one disturbed
    us[:, 0:3] += rng.normal(0.0, 0.05, (n, 3))
    xs[:, S.VEHICLE_ID] = np.arange(n)
    alone = [3, 500, 999]
    singles = {k: (xs[k : k + 1].copy(), us[k : k + 1].copy()) for k in alone}
    dx_prev = np.zeros_like(xs)
    assert n >= integrators.PARALLEL_MIN_VEHICLES
    integrators.advance_parallel(xs, us, dx_prev, model, env, DT, 240, integrators.AB2, 1)
    for k, (x1, u1) in singles.items():
        integrators.advance(x1, u1, np.zeros_like(x1), model, env, DT, 240, integrators.AB2, 1)
        assert np.array_equal(x1[0], xs[k]), k
    assert np.ptp(xs[:, S.POS + 2]) > 0.1  # the disturbances did make them differ


_INTERPRETED = """
import json, sys
import numpy as np
from sitl.physics import environment, integrators
from sitl.runtime import trim
from sitl.runtime import vehicle_file
x = np.array(json.loads(sys.argv[1]))[None, :]
u = np.array(json.loads(sys.argv[2]))[None, :]
v = vehicle_file.load("c172")
env = environment.standard_env()
integrators.advance(x, u, np.zeros_like(x), v.model, env, 1 / 120, 20, integrators.AB2, 1)
print(json.dumps(x[0].tolist()))
"""


def test_compiled_c172_equals_interpreted():
    model, env, t = _trimmed()
    x0, u0 = t.x.copy(), t.u.copy()
    u0[0] += 0.1  # a pitch input, so the elevator, aero and engine all move
    x = x0[None, :].copy()
    u = u0[None, :].copy()
    integrators.advance(x, u, np.zeros_like(x), model, env, DT, 20, integrators.AB2, 1)
    env_vars = dict(os.environ, NUMBA_DISABLE_JIT="1")
    proc = subprocess.run(
        [sys.executable, "-c", _INTERPRETED, json.dumps(x0.tolist()), json.dumps(u0.tolist())],
        env=env_vars,
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    ref = np.array(json.loads(proc.stdout))
    scale = np.maximum(1.0, np.abs(ref))
    assert np.max(np.abs(x[0] - ref) / scale) < 1e-12

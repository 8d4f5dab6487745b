"""Stick-free flight (seed 1.2.4): the C172's elevator as a state driven by hinge moments."""

import numpy as np

from sitl.physics import controls as C
from sitl.physics import dynamics as D
from sitl.physics import environment, units
from sitl.physics import state as S
from sitl.runtime import trim, vehicle_file

KT = 1852.0 / 3600.0


def _trimmed(env):
    v = vehicle_file.load("c172_stickfree")
    h = 4000 * units.FT_M
    _T, p_pa, rho, *_ = environment.air(h, env.params)
    return v, trim.trim(v.model, env, trim.tas_from_cas(100 * KT, p_pa, rho), h)


def _fly(model, env, x, u, seconds):
    from sitl.physics import integrators

    xs, us = x[None, :].copy(), u[None, :].copy()
    dx_prev = np.zeros_like(xs)
    rows = []
    for _ in range(round(seconds * 120)):
        integrators.advance(xs, us, dx_prev, model, env, 1 / 120, 1, integrators.AB2, 1)
        out = np.zeros((1, D.N_OUT))
        integrators.outputs(xs, us, model, env, out)
        rows.append((out[0, D.O_H_MSL_M], out[0, D.O_Q_RADPS], xs[0, S.ELEVATOR_FREE]))
    return np.array(rows)


def test_stick_free_trim_holds_and_a_pull_raises_the_nose():
    env = environment.standard_env()
    v, t = _trimmed(env)
    assert t.residual < 1e-9
    delta = t.x[S.ELEVATOR_FREE]
    # The stick force that holds the elevator where the stick-fixed trim puts it.
    fixed = trim.trim(vehicle_file.load("c172").model, env, t.v_tas_mps, 4000 * units.FT_M)
    _, out = trim._evaluate(fixed.x, fixed.u, vehicle_file.load("c172").model, env)
    assert abs(np.degrees(delta) - out[D.O_ELEVATOR_DEG]) < 0.01
    hands_off = _fly(v.model, env, t.x, t.u, 20.0)
    assert np.ptp(hands_off[:, 0]) < 0.5  # the trimmed stick force holds the trim
    pull = t.u.copy()
    pull[C.U_PITCH] += 0.2
    pulled = _fly(v.model, env, t.x, pull, 1.0)
    assert pulled[-1, 2] < delta - np.radians(1.0)  # trailing edge up
    assert pulled[60, 1] > 0.02  # nose up within half a second
    assert np.all(np.isfinite(pulled))

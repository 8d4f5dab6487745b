"""Trim beyond straight and level: a steady climb and a steady coordinated turn; and the
C172's mass properties as JSBSim's c172p loads them."""

import math

import numpy as np
import pytest
from conftest import jsbsim_model

from sitl.physics import controls as C
from sitl.physics import dynamics as D
from sitl.physics import environment, mass, units
from sitl.runtime import trim, vehicle_file

FT = 0.3048
SLUG_FT2 = 1.3558179483314003


@pytest.fixture(scope="module")
def c172():
    return vehicle_file.load("c172")


def _tas(env, kcas, h_m):
    _T, p_pa, rho, *_ = environment.air(h_m, env.params)
    return trim.tas_from_cas(kcas * units.KT_MPS, p_pa, rho)


def test_steady_climb(c172):
    env = environment.standard_env()
    h = 4000 * FT
    v = _tas(env, 80.0, h)
    level = trim.trim(c172.model, env, v, h)
    climb = trim.trim(c172.model, env, v, h, gamma_rad=math.radians(3.0))
    _, out = trim._evaluate(climb.x, climb.u, c172.model, env)
    assert climb.residual < 1e-9
    assert -out[D.O_VD_MPS] == pytest.approx(v * math.sin(math.radians(3.0)), rel=1e-6)
    assert climb.u[C.U_THROTTLE] > level.u[C.U_THROTTLE] + 0.05  # climbing needs power
    assert climb.theta_rad - climb.alpha_rad == pytest.approx(math.radians(3.0), abs=1e-4)


def test_coordinated_turn(c172):
    env = environment.standard_env()
    h = 4000 * FT
    v = _tas(env, 100.0, h)
    rate = math.radians(3.0)  # a standard-rate turn
    t = trim.trim(c172.model, env, v, h, turn_rate_radps=rate)
    _, out = trim._evaluate(t.x, t.u, c172.model, env)
    assert t.residual < 1e-9
    assert abs(out[D.O_AY_B_MPS2]) < 1e-6  # coordinated: no side force felt
    bank = math.atan(v * rate / 9.80665)
    assert t.phi_rad == pytest.approx(bank, abs=math.radians(0.5))
    assert out[D.O_R_RADPS] > 0.0  # turning right
    assert abs(out[D.O_VD_MPS]) < 1e-6  # level


def test_c172_mass_properties_match_jsbsim(c172):
    fdm = jsbsim_model("c172p")
    fdm.run_ic()
    m = c172.model
    total = mass.mass_properties(
        m.params[D.VP_MASS_KG : D.VP_MASS_KG + 10], m.tanks, m.tanks[:, mass.T_INITIAL_KG], 0.0
    )
    assert total[0] == pytest.approx(fdm["inertia/weight-lbs"] * 0.45359237, rel=1e-6)
    # The body reference point is JSBSim's loaded CG: the total CG is at the origin.
    assert np.allclose(total[1:4], 0.0, atol=1e-6)
    j = {
        "ixx": fdm["inertia/ixx-slugs_ft2"],
        "iyy": fdm["inertia/iyy-slugs_ft2"],
        "izz": fdm["inertia/izz-slugs_ft2"],
        "ixz": -fdm["inertia/ixz-slugs_ft2"],  # JSBSim's sign convention, see c172.toml
    }
    ours = dict(zip(("ixx", "iyy", "izz", "ixy", "ixz", "iyz"), total[4:], strict=True))
    for k, v in j.items():
        assert ours[k] == pytest.approx(v * SLUG_FT2, rel=1e-5, abs=1e-3), k

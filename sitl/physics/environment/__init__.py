"""The world a vehicle flies in: Earth model, gravity, atmosphere and wind (seed 1.1).

Kernel side, the environment is an :class:`Env` of arrays:
- ``params`` float64 (N_ENV,), laid out by the ``E_*`` offsets below;
- ``wind`` float64, the mean-wind parameters laid out by ``sitl.physics.environment.wind``;
- ``thermals`` float64 (K, n_fields), one row per thermal, laid out
  by ``sitl.physics.environment.wind``;
- ``ground`` float64 (MAX_CONTACTS, N_GROUND_FIELDS): the ground plane under each
  contact point (``sitl.physics.gear``), here one plane for all: the ground height at the origin
  and the slope of the scenario.
"""

from collections import namedtuple

import numpy as np

from sitl.physics import gear, state
from sitl.physics.environment import atmosphere, geodesy, wind
from sitl.physics.jit import inline_kernel, kernel
from sitl.physics.units import G0_MPS2

Env = namedtuple("Env", ["params", "wind", "thermals", "ground"])

EARTH_FLAT = 0
EARTH_ROUND = 1
EARTH_MODELS = {"flat": EARTH_FLAT, "wgs84": EARTH_ROUND}

POSITION_CARTESIAN = 0
POSITION_SPHERICAL = 1
POSITION_MODELS = {"cartesian": POSITION_CARTESIAN, "spherical": POSITION_SPHERICAL}

ATTITUDE_QUATERNION = 0
ATTITUDE_EULER = 1
ATTITUDE_MODELS = {"quaternion": ATTITUDE_QUATERNION, "euler": ATTITUDE_EULER}

E_EARTH = 0
"""Earth model id: EARTH_FLAT or EARTH_ROUND."""
E_A_M = 1
"""Semi-major axis, m."""
E_F = 2
"""Flattening (0 for a sphere)."""
E_OMEGA_RADPS = 3
"""Rotation rate about ECEF z, rad/s (0 for a non-rotating Earth)."""
E_MU_M3PS2 = 4
"""Gravitational parameter, m^3/s^2."""
E_J2 = 5
"""Second zonal harmonic (0 for a point mass)."""
E_G_FLAT_MPS2 = 6
"""Gravity on a flat Earth, m/s^2, along local down."""
E_LAT0_RAD = 7
E_LON0_RAD = 8
E_H0_M = 9
"""Geodetic position of the flat-Earth origin (rad, rad, m above the ellipsoid)."""
E_THETA0_RAD = 10
"""Earth rotation angle at t = 0 (ECI -> ECEF), rad."""
E_ATMOSPHERE = 11
"""Atmosphere model id, see ``atmosphere.ATMOSPHERE_MODELS``."""
E_DT_K = 12
"""Temperature offset at every altitude, K."""
E_P_RATIO = 13
"""Sea-level pressure / 101325 Pa."""
E_SEED = 14
"""Scenario random seed (an integer held in a float)."""
E_POSITION = 15
"""Position coordinates: POSITION_CARTESIAN or POSITION_SPHERICAL (round Earth only)."""
E_ATTITUDE = 16
"""Attitude kinematics: ATTITUDE_QUATERNION or ATTITUDE_EULER (flat Earth only)."""
E_GROUND_H_M = 17
"""Height of the ground above mean sea level at the origin, m."""
E_R_STAR_JPMOLK = 18
"""Gas constant of the atmosphere's hydrostatic exponent, J/(mol K)."""
E_AERO_DOMAIN_POLICY = 19
"""What the aerodynamic model does outside its domain: one of ``DOMAIN_POLICIES``."""
N_ENV = 20

DOMAIN_CLAMP = 0
DOMAIN_HOLD = 1
DOMAIN_ZERO = 2
DOMAIN_STOP = 3
DOMAIN_POLICIES = {
    "clamp": DOMAIN_CLAMP,
    "hold": DOMAIN_HOLD,
    "zero": DOMAIN_ZERO,
    "stop": DOMAIN_STOP,
}
"""Seed 3.1.6's choices: clamp the inputs to the domain (the default); hold the
coefficients at their last in-domain values; zero the aerodynamic coefficients; or
request a stop (the physics clamps meanwhile and raises ``STATUS_AERO_STOP``)."""


def make_env(params, wind_params, thermals, ground_normal_up_n=(0.0, 0.0, -1.0)):
    """Env from arrays; copies them to contiguous float64 arrays of the right shapes.

    The ground is the plane through the origin's ground height (``E_GROUND_H_M``) with
    the upward normal ``ground_normal_up_n`` (NED)."""
    ground = gear.plane_ground(
        state.MAX_CONTACTS, float(params[E_GROUND_H_M]), tuple(ground_normal_up_n)
    )
    return Env(
        np.ascontiguousarray(params, dtype=np.float64),
        np.ascontiguousarray(wind_params, dtype=np.float64),
        np.ascontiguousarray(np.reshape(thermals, (-1, wind.N_THERMAL_FIELDS)), dtype=np.float64),
        np.ascontiguousarray(ground, dtype=np.float64),
    )


@kernel
def flat_to_ecef(n_m, e_m, d_m, p):
    """ECEF position (m) of a flat-Earth local NED point about the origin in ``p``."""
    lat0, lon0 = p[E_LAT0_RAD], p[E_LON0_RAD]
    x0, y0, z0 = geodesy.geodetic_to_ecef(lat0, lon0, p[E_H0_M], p[E_A_M], p[E_F])
    dx, dy, dz = geodesy.ned_to_ecef_vec(n_m, e_m, d_m, lat0, lon0)
    return x0 + dx, y0 + dy, z0 + dz


@kernel
def air(h_m, p):
    """(T_K, p_pa, rho_kgpm3, a_mps, mu_pas, in_range) at geometric altitude h_m."""
    return atmosphere.atmosphere(
        int(p[E_ATMOSPHERE]), h_m, p[E_DT_K], p[E_P_RATIO], p[E_R_STAR_JPMOLK]
    )


@inline_kernel
def mean_wind_ned(n_m, e_m, h_m, t_s, env):
    """Mean wind (NED, m/s) at local position (n, e) m, altitude h_m MSL, time t_s.

    The wind model's heights (shear reference, thermal base and top) are above ground.
    """
    h_agl_m = h_m - env.params[E_GROUND_H_M]
    return wind.mean_wind_ned(n_m, e_m, h_agl_m, t_s, env.wind, env.thermals)


def standard_env():
    """A still, standard day on a flat Earth with its origin at sea level (0 N, 0 E)."""
    from sitl.physics.environment import geodesy

    params = np.zeros(N_ENV)
    params[E_EARTH] = EARTH_FLAT
    params[E_A_M] = geodesy.WGS84_A_M
    params[E_F] = geodesy.WGS84_F
    params[E_MU_M3PS2] = geodesy.WGS84_MU_M3PS2
    params[E_G_FLAT_MPS2] = G0_MPS2
    params[E_P_RATIO] = 1.0
    params[E_R_STAR_JPMOLK] = atmosphere.R_STAR_JPMOLK
    params[E_SEED] = 1.0
    return make_env(params, wind.make_wind_params(), wind.make_thermals())

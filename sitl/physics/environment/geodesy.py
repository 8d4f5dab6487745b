"""Geodesy kernels: geodetic/ECEF/ECI/NED conversions and J2 gravitation.

Frames
------
* ECEF: x through latitude 0 / longitude 0, z through the north pole, rotating with
  the planet.
* NED: local geodetic north-east-down at (lat_rad, lon_rad); "down" is along the
  ellipsoid normal, not towards the centre.
* ECI: inertial, coincides with ECEF rotated by the initial angle ``theta0_rad`` at
  t = 0; ``ECEF = Rz(theta) ECI`` with ``theta = theta0_rad + omega_radps * t_s``.

Conventions
-----------
All angles in rad, lengths in m, times in s. Planet constants are always arguments
(``a_m`` semi-major axis, ``f`` flattening, ``omega_radps``, ``mu_m3ps2``, ``j2``);
the module-level ``WGS84_*`` values and :data:`EARTH_DEFAULTS` are defaults for
callers only. Vectors are passed as scalar components and returned as tuples of
floats. A 3x3 matrix is a flat row-major 9-tuple ``(c11, c12, c13, c21, ..., c33)``;
``v_ned = C v_ecef`` with ``C = dcm_ecef_to_ned(...)`` and the inverse is
``v_ecef = C^T v_ned`` (see ``sitl.physics.frames.mat_t_vec`` /
``sitl.physics.frames.mat_transpose``).
"""

import math

from sitl.physics import frames
from sitl.physics.jit import kernel

WGS84_A_M = 6378137.0
"""WGS-84 semi-major axis [m]."""
WGS84_F = 1.0 / 298.257223563
"""WGS-84 flattening [-]."""
WGS84_OMEGA_RADPS = 7.292115e-5
"""WGS-84 rotation rate [rad/s]."""
WGS84_MU_M3PS2 = 3.986004418e14
"""WGS-84 gravitational parameter GM [m^3/s^2]."""
WGS84_J2 = 1.08262982e-3
"""Second zonal harmonic (value used by the NASA NESC check cases) [-]."""

EARTH_DEFAULTS = {
    "a_m": WGS84_A_M,
    "f": WGS84_F,
    "omega_radps": WGS84_OMEGA_RADPS,
    "mu_m3ps2": WGS84_MU_M3PS2,
    "j2": WGS84_J2,
}
"""WGS-84 planet constants by argument name, for the scenario loader."""


@kernel
def radii_of_curvature(lat_rad, a_m, f):
    """Meridian and prime-vertical radii of curvature at geodetic latitude; (M_m, N_m).

    ``lat_dot = v_north / (M + h)``, ``lon_dot = v_east / ((N + h) cos(lat))``.
    """
    e2 = f * (2.0 - f)
    s = math.sin(lat_rad)
    w2 = 1.0 - e2 * s * s
    w = math.sqrt(w2)
    n_m = a_m / w
    m_m = a_m * (1.0 - e2) / (w2 * w)
    return m_m, n_m


@kernel
def geodetic_to_ecef(lat_rad, lon_rad, h_m, a_m, f):
    """Geodetic (lat_rad, lon_rad, h_m above the ellipsoid) to ECEF; (x_m, y_m, z_m)."""
    e2 = f * (2.0 - f)
    sin_lat = math.sin(lat_rad)
    cos_lat = math.cos(lat_rad)
    n_m = a_m / math.sqrt(1.0 - e2 * sin_lat * sin_lat)
    rp_m = (n_m + h_m) * cos_lat
    return (
        rp_m * math.cos(lon_rad),
        rp_m * math.sin(lon_rad),
        (n_m * (1.0 - e2) + h_m) * sin_lat,
    )


@kernel
def ecef_to_geodetic(x_ecef_m, y_ecef_m, z_ecef_m, a_m, f):
    """ECEF (m) to geodetic; (lat_rad, lon_rad, h_m).

    Closed form of Vermeille (2011, J. Geodesy 85:105-117), no iteration, exact to
    round-off outside the evolute of the meridian ellipse (everywhere farther than about
    a*e^2 ~ 43 km from the centre for the Earth), including exactly on the polar axis
    and for a sphere (f = 0). Inside the evolute (not a physical region) it returns a
    finite approximation (geocentric latitude and radial height). Longitude is in
    (-pi, pi]; on the polar axis it is atan2(y, x), i.e. 0 for x = y = 0.
    """
    e2 = f * (2.0 - f)
    e4 = e2 * e2
    rho2 = x_ecef_m * x_ecef_m + y_ecef_m * y_ecef_m
    rho_m = math.sqrt(rho2)
    lon_rad = math.atan2(y_ecef_m, x_ecef_m)

    inv_a2 = 1.0 / (a_m * a_m)
    p = rho2 * inv_a2
    q = (1.0 - e2) * z_ecef_m * z_ecef_m * inv_a2
    r = (p + q - e4) / 6.0
    e4pq = e4 * p * q
    r3_8 = 8.0 * r * r * r
    ev = r3_8 + e4pq  # > 0 outside the evolute

    if ev > 0.0:
        sqrt_ev = math.sqrt(ev)
        sqrt_e4pq = math.sqrt(e4pq)
        # u = r + 1/2 (sqrt(ev) + sqrt(e4pq))^(2/3) + 1/2 (sqrt(ev) - sqrt(e4pq))^(2/3)
        # (sqrt(ev) - sqrt(e4pq)) written as 8 r^3 / (sqrt(ev) + sqrt(e4pq)): no cancellation
        s_plus = sqrt_ev + sqrt_e4pq
        s_minus = r3_8 / s_plus
        u = r + 0.5 * (s_plus * s_plus) ** (1.0 / 3.0) + 0.5 * (s_minus * s_minus) ** (1.0 / 3.0)
        v = math.sqrt(u * u + e4 * q)
        uv = u + v
        if uv > 0.0 and v > 0.0:
            w = e2 * (uv - q) / (2.0 * v)
            k = uv / (math.sqrt(w * w + uv) + w)
            d = k * rho_m / (k + e2)
            dz = math.sqrt(d * d + z_ecef_m * z_ecef_m)
            lat_rad = 2.0 * math.atan2(z_ecef_m, dz + d)
            h_m = (k + e2 - 1.0) / k * dz
            return lat_rad, lon_rad, h_m

    # Inside the evolute / at the centre: finite, approximate answer.
    lat_rad = math.atan2(z_ecef_m, rho_m)
    r_m = math.sqrt(rho2 + z_ecef_m * z_ecef_m)
    sin_lat = math.sin(lat_rad)
    cos_lat = math.cos(lat_rad)
    b_m = a_m * (1.0 - f)
    # geocentric radius of the ellipse in that direction
    den = math.sqrt((b_m * cos_lat) ** 2 + (a_m * sin_lat) ** 2)
    r_surf_m = a_m * b_m / den if den > 0.0 else a_m
    return lat_rad, lon_rad, r_m - r_surf_m


@kernel
def geocentric_latitude(lat_rad, h_m, a_m, f):
    """Geocentric latitude (rad) of the point at geodetic (lat_rad, h_m); valid at poles.

    For h_m = 0 this is atan((1 - f)^2 tan(lat_rad)).
    """
    e2 = f * (2.0 - f)
    sin_lat = math.sin(lat_rad)
    cos_lat = math.cos(lat_rad)
    n_m = a_m / math.sqrt(1.0 - e2 * sin_lat * sin_lat)
    return math.atan2((n_m * (1.0 - e2) + h_m) * sin_lat, (n_m + h_m) * cos_lat)


# --------------------------------------------------------------------------- spherical


@kernel
def ecef_to_spherical(x_ecef_m, y_ecef_m, z_ecef_m):
    """ECEF to spherical; (r_m, lon_rad, lat_gc_rad) with geocentric LATITUDE.

    Corrected form of the seed's eq. 1: the paper writes x = r sin(theta) cos(lon),
    y = r sin(theta) sin(lon), z = r cos(theta) with theta the COLATITUDE; here
    lat_gc = pi/2 - theta, so x = r cos(lat_gc) cos(lon), ..., z = r sin(lat_gc).
    """
    rho_m = math.sqrt(x_ecef_m * x_ecef_m + y_ecef_m * y_ecef_m)
    r_m = math.sqrt(rho_m * rho_m + z_ecef_m * z_ecef_m)
    return r_m, math.atan2(y_ecef_m, x_ecef_m), math.atan2(z_ecef_m, rho_m)


@kernel
def spherical_to_ecef(r_m, lon_rad, lat_gc_rad):
    """Spherical (r_m, lon_rad, geocentric latitude lat_gc_rad) to ECEF; (x_m, y_m, z_m).

    The paper's eq. 1 uses sin/cos of the colatitude theta = pi/2 - lat_gc instead.
    """
    cos_lat = math.cos(lat_gc_rad)
    return (
        r_m * cos_lat * math.cos(lon_rad),
        r_m * cos_lat * math.sin(lon_rad),
        r_m * math.sin(lat_gc_rad),
    )


# --------------------------------------------------------------------------- NED


@kernel
def dcm_ecef_to_ned(lat_rad, lon_rad):
    """Direction cosine matrix C with v_ned = C v_ecef, row-major 9-tuple.

    Rows are the north, east and down unit vectors expressed in ECEF, at geodetic
    latitude/longitude. The inverse (NED to ECEF) is the transpose, C^T.
    """
    sin_lat = math.sin(lat_rad)
    cos_lat = math.cos(lat_rad)
    sin_lon = math.sin(lon_rad)
    cos_lon = math.cos(lon_rad)
    return (
        -sin_lat * cos_lon,
        -sin_lat * sin_lon,
        cos_lat,
        -sin_lon,
        cos_lon,
        0.0,
        -cos_lat * cos_lon,
        -cos_lat * sin_lon,
        -sin_lat,
    )


@kernel
def ecef_to_ned_vec(vx_ecef, vy_ecef, vz_ecef, lat_rad, lon_rad):
    """Rotate an ECEF vector into local NED at (lat_rad, lon_rad); (v_n, v_e, v_d)."""
    return frames.mat_vec(dcm_ecef_to_ned(lat_rad, lon_rad), vx_ecef, vy_ecef, vz_ecef)


@kernel
def ned_to_ecef_vec(v_n, v_e, v_d, lat_rad, lon_rad):
    """Rotate a local NED vector at (lat_rad, lon_rad) into ECEF; (vx, vy, vz)."""
    return frames.mat_t_vec(dcm_ecef_to_ned(lat_rad, lon_rad), v_n, v_e, v_d)


# --------------------------------------------------------------------------- ECI


@kernel
def earth_rotation_angle(t_s, omega_radps, theta0_rad):
    """Rotation angle theta (rad) of ECEF relative to ECI: theta0 + omega t (unwrapped)."""
    return theta0_rad + omega_radps * t_s


@kernel
def dcm_eci_to_ecef(t_s, omega_radps, theta0_rad):
    """Row-major 9-tuple Rz(theta) with r_ecef = Rz r_eci; transpose for ECEF to ECI."""
    theta = theta0_rad + omega_radps * t_s
    c = math.cos(theta)
    s = math.sin(theta)
    return (c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0)


@kernel
def eci_to_ecef(x_eci_m, y_eci_m, z_eci_m, t_s, omega_radps, theta0_rad):
    """ECI position (m) to ECEF position at time t_s; (x_ecef_m, y_ecef_m, z_ecef_m)."""
    theta = theta0_rad + omega_radps * t_s
    c = math.cos(theta)
    s = math.sin(theta)
    return c * x_eci_m + s * y_eci_m, -s * x_eci_m + c * y_eci_m, z_eci_m


@kernel
def ecef_to_eci(x_ecef_m, y_ecef_m, z_ecef_m, t_s, omega_radps, theta0_rad):
    """ECEF position (m) to ECI position at time t_s; (x_eci_m, y_eci_m, z_eci_m)."""
    theta = theta0_rad + omega_radps * t_s
    c = math.cos(theta)
    s = math.sin(theta)
    return c * x_ecef_m - s * y_ecef_m, s * x_ecef_m + c * y_ecef_m, z_ecef_m


@kernel
def ecef_to_eci_velocity(
    x_ecef_m, y_ecef_m, z_ecef_m, vx_rel_mps, vy_rel_mps, vz_rel_mps, t_s, omega_radps, theta0_rad
):
    """Inertial velocity in ECI from ECEF position and Earth-relative ECEF velocity.

    v_eci = Rz(theta)^T (v_rel + omega x r_ecef), omega = (0, 0, omega_radps).
    Returns (vx_eci_mps, vy_eci_mps, vz_eci_mps).
    """
    vx = vx_rel_mps - omega_radps * y_ecef_m
    vy = vy_rel_mps + omega_radps * x_ecef_m
    return ecef_to_eci(vx, vy, vz_rel_mps, t_s, omega_radps, theta0_rad)


@kernel
def eci_to_ecef_velocity(
    x_eci_m, y_eci_m, z_eci_m, vx_eci_mps, vy_eci_mps, vz_eci_mps, t_s, omega_radps, theta0_rad
):
    """Earth-relative velocity in ECEF from ECI position and inertial ECI velocity.

    v_rel = Rz(theta) v_eci - omega x r_ecef, omega = (0, 0, omega_radps).
    Returns (vx_rel_mps, vy_rel_mps, vz_rel_mps) in ECEF axes.
    """
    x, y, _ = eci_to_ecef(x_eci_m, y_eci_m, z_eci_m, t_s, omega_radps, theta0_rad)
    vx, vy, vz = eci_to_ecef(vx_eci_mps, vy_eci_mps, vz_eci_mps, t_s, omega_radps, theta0_rad)
    return vx + omega_radps * y, vy - omega_radps * x, vz


# --------------------------------------------------------------------------- gravitation


@kernel
def gravitation_ecef(x_ecef_m, y_ecef_m, z_ecef_m, mu_m3ps2, a_m, j2):
    """J2 gravitational acceleration (no centrifugal term) in ECEF axes; (gx, gy, gz) m/s^2.

    g = -mu/r^3 r_vec [1 + 1.5 J2 (a/r)^2 (1 - 5 z^2/r^2)] for x, y and
    [1 + 1.5 J2 (a/r)^2 (3 - 5 z^2/r^2)] for z; j2 = 0 is the point mass. The same
    formula holds in ECI axes (it only needs z along the rotation axis).
    """
    r2 = x_ecef_m * x_ecef_m + y_ecef_m * y_ecef_m + z_ecef_m * z_ecef_m
    r_m = math.sqrt(r2)
    k = -mu_m3ps2 / (r2 * r_m)
    c = 1.5 * j2 * a_m * a_m / r2
    zz = 5.0 * z_ecef_m * z_ecef_m / r2
    kxy = k * (1.0 + c * (1.0 - zz))
    kz = k * (1.0 + c * (3.0 - zz))
    return kxy * x_ecef_m, kxy * y_ecef_m, kz * z_ecef_m


@kernel
def gravitational_potential(x_ecef_m, y_ecef_m, z_ecef_m, mu_m3ps2, a_m, j2):
    """J2 gravitational potential U (m^2/s^2, positive, g = grad U).

    U = mu/r [1 - J2/2 (a/r)^2 (3 sin^2(lat_gc) - 1)], sin(lat_gc) = z/r.
    """
    r2 = x_ecef_m * x_ecef_m + y_ecef_m * y_ecef_m + z_ecef_m * z_ecef_m
    r_m = math.sqrt(r2)
    s2 = z_ecef_m * z_ecef_m / r2
    return mu_m3ps2 / r_m * (1.0 - 0.5 * j2 * a_m * a_m / r2 * (3.0 * s2 - 1.0))
